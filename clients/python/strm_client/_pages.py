"""ListModels page by page, shared by the sync and asyncio clients (no I/O here)."""

from __future__ import annotations

from strm_client.types import Model
from strm_protos import model_registry_pb2 as rpb


class ModelPages:
    """The requests for every page of a listing, and the models they gathered:

        pages = ModelPages(name, include_retired, page_size)
        while not pages.take(call(pages.request())):
            pass
        return pages.models
    """

    def __init__(self, name: str | None, include_retired: bool, page_size: int):
        self.name, self.include_retired, self.page_size = name or "", include_retired, page_size
        self.models: list[Model] = []
        self._token = ""

    def request(self) -> rpb.ListModelsRequest:
        return rpb.ListModelsRequest(name=self.name, include_retired=self.include_retired, page_size=self.page_size,
                                     page_token=self._token)

    def take(self, resp: rpb.ListModelsResponse) -> bool:
        """Add a page's models; True when it was the last page."""
        self.models += [Model.from_pb(m) for m in resp.models]
        self._token = resp.next_page_token
        return not self._token
