"""REST clients (httpx), sync and asyncio, over the service's /v1 JSON API.

    from strm_client.rest import RestClient

    with RestClient("http://127.0.0.1:8080", api_key="...") as rest:
        results = rest.localize(["a.jpg", "b.jpg"], timestamps=[0.0, 1.0])

Each method is described once (`_Calls`: the request and how to read the answer) and run by
either transport. Errors come back as `RestError` with the server's JSON error body.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple
from urllib.parse import quote

import httpx

from strm_client import bundle as _bundle
from strm_client._core import api_key_from_env
from strm_client.frames import JPEG, to_frame
from strm_client.types import RPC_NAMES, FrameResult, Model, rpc_code_of


class RestError(RuntimeError):
    """An error answer: `status` (HTTP), `body` (the server's JSON error body, or its text), and
    `code` / `rpc`: the google.rpc code (number / name) gRPC gives the same error, as the server
    said it (the body's `rpc_code` / `rpc`), guessed from the HTTP status only where it said none."""

    def __init__(self, status: int, body: Any):
        self.status = status
        self.body = body
        self.code = rpc_code_of(body, status)
        self.rpc = RPC_NAMES.get(self.code, "UNKNOWN")
        msg = body.get("message") if isinstance(body, dict) else str(body)
        super().__init__(f"HTTP {status} ({self.rpc}): {msg}")


class _Call(NamedTuple):
    method: str
    path: str
    kwargs: dict
    parse: Callable[[httpx.Response], Any]


def _json(resp: httpx.Response) -> Any:
    return resp.json()


def _model(resp: httpx.Response) -> Model:
    return Model.from_json(resp.json())


def _models(resp: httpx.Response) -> list[Model]:
    return [Model.from_json(m) for m in resp.json()["models"]]


def _model_page(resp: httpx.Response) -> tuple[list[Model], str]:
    body = resp.json()
    return [Model.from_json(m) for m in body["models"]], body.get("next_page_token") or ""


def _none(resp: httpx.Response) -> None:
    return None


def _seg(part: str) -> str:
    """One path segment (a name, alias or NAME[@VERSION|ALIAS] ref), percent-encoded but for '@'."""
    return quote(str(part), safe="@")


def _results(resp: httpx.Response) -> list[FrameResult]:
    return [FrameResult.from_json(r) for r in resp.json()["results"]]


def _image_bytes(item: Any, encoding: str) -> tuple[bytes, str]:
    if isinstance(item, (str, Path)):
        data = Path(item).read_bytes()
    else:
        f = to_frame((0.0, item), encoding)
        if f.encoding not in ("jpeg", "png"):
            raise ValueError("REST takes JPEG or PNG images")
        data = f.data
    return data, ("image/png" if data[:4] == b"\x89PNG" else "image/jpeg")


def _prior_fields(prior) -> dict:
    if prior is None:
        return {}
    lat, lon, *rest = prior
    return {"lat": str(lat), "lon": str(lon), "accuracy_m": str(rest[0] if rest else 0.0)}


class _Calls:
    """The request of each endpoint and the parser of its answer."""

    @staticmethod
    def localize(images: Sequence[Any], timestamps: Sequence[float] | None, prior, model, gmp, gmp_every_n,
                 encoding) -> _Call:
        ts = list(timestamps) if timestamps is not None else [float(i) for i in range(len(images))]
        files = []
        for i, item in enumerate(images):
            data, ctype = _image_bytes(item, encoding)
            files.append(("images", (f"frame{i}", data, ctype)))
        fields = {"timestamps": ",".join(repr(float(t)) for t in ts), "gmp": gmp, "gmp_every_n": str(gmp_every_n),
                  **_prior_fields(prior)}
        if model:
            fields["model"] = model
        return _Call("POST", "/v1/localize", {"files": files, "data": fields}, _results)

    @staticmethod
    def localize_video(video, interval_s, prior, model, gmp, gmp_every_n) -> _Call:
        blob = Path(video).read_bytes() if isinstance(video, (str, Path)) else bytes(video)
        data = {"interval_s": str(interval_s), "gmp": gmp, "gmp_every_n": str(gmp_every_n), **_prior_fields(prior)}
        if model:
            data["model"] = model
        return _Call("POST", "/v1/localize:video", {"files": [("video", ("video", blob, "video/mp4"))], "data": data},
                     _results)

    @staticmethod
    def create_session(prior, model, gmp, gmp_every_n) -> _Call:
        body: dict = {"gmp_policy": {"mode": gmp, "every_n": gmp_every_n}}
        if prior is not None:
            lat, lon, *rest = prior
            body["prior"] = {"lat": lat, "lon": lon, "accuracy_m": rest[0] if rest else 0.0}
        if model:
            body["model"] = model
        return _Call("POST", "/v1/sessions", {"json": body}, _json)

    @staticmethod
    def push_frames(session_id: str, images, timestamps, want_gmp: bool, encoding) -> _Call:
        files = [("images", (f"frame{i}", *_image_bytes(item, encoding))) for i, item in enumerate(images)]
        data = {"timestamps": ",".join(repr(float(t)) for t in timestamps), "want_gmp": str(want_gmp).lower()}
        return _Call("POST", f"/v1/sessions/{_seg(session_id)}/frames", {"files": files, "data": data}, _results)

    @staticmethod
    def get_session(session_id: str) -> _Call:
        return _Call("GET", f"/v1/sessions/{_seg(session_id)}", {}, _json)

    @staticmethod
    def delete_session(session_id: str) -> _Call:
        return _Call("DELETE", f"/v1/sessions/{_seg(session_id)}", {}, _none)

    @staticmethod
    def tracks() -> _Call:
        return _Call("GET", "/v1/tracks", {}, _json)

    @staticmethod
    def upload_model(bundle, aliases: Sequence[str]) -> _Call:
        blob = _bundle.bundle_bytes(bundle)
        return _Call("POST", "/v1/models", {"files": [("bundle", ("bundle.tar.gz", blob, "application/gzip"))],
                                            "data": {"aliases": ",".join(aliases)}}, _model)

    @staticmethod
    def list_models(name: str | None, include_retired: bool, page_size: int = 0, page_token: str = "") -> _Call:
        """One page: (models, next_page_token); the clients fetch every page."""
        params = {"include_retired": str(bool(include_retired)).lower(), **({"name": name} if name else {}),
                  **({"page_size": page_size} if page_size else {}), **({"page_token": page_token} if page_token else {})}
        return _Call("GET", "/v1/models", {"params": params}, _model_page)

    @staticmethod
    def get_model(ref: str) -> _Call:
        return _Call("GET", f"/v1/models/{_seg(ref)}", {}, _model)

    @staticmethod
    def resolve(lat: float, lon: float) -> _Call:
        return _Call("GET", "/v1/regions:resolve", {"params": {"lat": lat, "lon": lon}}, _models)

    @staticmethod
    def set_alias(name: str, alias: str, version: int) -> _Call:
        """Point NAME@ALIAS at NAME@VERSION (admin scope); the answer is the version it now names."""
        return _Call("PUT", f"/v1/models/{_seg(name)}/aliases/{_seg(alias)}", {"json": {"version": int(version)}},
                     _model)

    @staticmethod
    def delete_model(ref: str) -> _Call:
        """Remove a version and its artifacts (admin scope)."""
        return _Call("DELETE", f"/v1/models/{_seg(ref)}", {}, _none)


class _Base:
    def __init__(self, base_url: str, api_key: str | None, timeout_s: float):
        self.base_url = base_url.rstrip("/")
        if "://" not in self.base_url:
            self.base_url = "http://" + self.base_url
        self.api_key = api_key_from_env(api_key)
        self.headers = {"authorization": f"Bearer {self.api_key}"} if self.api_key else {}
        self.timeout_s = timeout_s

    @staticmethod
    def _check(resp: httpx.Response) -> httpx.Response:
        if resp.status_code >= 400:
            try:
                body = resp.json()
            except ValueError:
                body = resp.text
            raise RestError(resp.status_code, body)
        return resp


class RestClient(_Base):
    """Synchronous REST client."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout_s: float = 120.0):
        super().__init__(base_url, api_key, timeout_s)
        self._http = httpx.Client(base_url=self.base_url, headers=self.headers, timeout=timeout_s)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> RestClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _do(self, call: _Call):
        return call.parse(self._check(self._http.request(call.method, call.path, **call.kwargs)))

    def localize(self, images: Sequence[Any], timestamps: Sequence[float] | None = None, *, prior=None,
                 model: str | None = None, gmp: str = "never", gmp_every_n: int = 1,
                 encoding: str = JPEG) -> list[FrameResult]:
        """Images (paths, JPEG/PNG bytes or RGB arrays) with capture times (default 0, 1, 2, ... s)."""
        return self._do(_Calls.localize(images, timestamps, prior, model, gmp, gmp_every_n, encoding))

    def localize_video(self, video, interval_s: float = 1.0, *, prior=None, model: str | None = None,
                       gmp: str = "never", gmp_every_n: int = 1) -> list[FrameResult]:
        """A whole video file: the server samples one frame per `interval_s` and localises the sequence."""
        return self._do(_Calls.localize_video(video, interval_s, prior, model, gmp, gmp_every_n))

    def create_session(self, *, prior=None, model: str | None = None, gmp: str = "never", gmp_every_n: int = 1) -> dict:
        return self._do(_Calls.create_session(prior, model, gmp, gmp_every_n))

    def push_frames(self, session_id: str, images: Sequence[Any], timestamps: Sequence[float], want_gmp: bool = False,
                    encoding: str = JPEG) -> list[FrameResult]:
        return self._do(_Calls.push_frames(session_id, images, timestamps, want_gmp, encoding))

    def get_session(self, session_id: str) -> dict:
        return self._do(_Calls.get_session(session_id))

    def delete_session(self, session_id: str) -> None:
        self._do(_Calls.delete_session(session_id))

    def upload_model(self, bundle, aliases: Sequence[str] = ()) -> Model:
        return self._do(_Calls.upload_model(bundle, aliases))

    def list_models(self, name: str | None = None, include_retired: bool = False, page_size: int = 0) -> list[Model]:
        """Every matching model, fetched page by page (page_size each, 0 = the service's default)."""
        models: list[Model] = []
        token = ""
        while True:
            page, token = self._do(_Calls.list_models(name, include_retired, page_size, token))
            models += page
            if not token:
                return models

    def get_model(self, ref: str) -> Model:
        return self._do(_Calls.get_model(ref))

    def resolve(self, lat: float, lon: float) -> list[Model]:
        return self._do(_Calls.resolve(lat, lon))

    def set_alias(self, name: str, alias: str, version: int) -> Model:
        return self._do(_Calls.set_alias(name, alias, version))

    def delete_model(self, ref: str) -> None:
        self._do(_Calls.delete_model(ref))

    def tracks(self) -> dict:
        """The replica's recently active sessions with their recent fixes (what the operator page shows)."""
        return self._do(_Calls.tracks())

    def ready(self) -> bool:
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.HTTPError:
            return False


class AsyncRestClient(_Base):
    """asyncio REST client (httpx.AsyncClient); the same methods as RestClient, awaited."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout_s: float = 120.0):
        super().__init__(base_url, api_key, timeout_s)
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=self.headers, timeout=timeout_s)

    async def close(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncRestClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _do(self, call: _Call):
        return call.parse(self._check(await self._http.request(call.method, call.path, **call.kwargs)))

    async def localize(self, images: Sequence[Any], timestamps: Sequence[float] | None = None, *, prior=None,
                       model: str | None = None, gmp: str = "never", gmp_every_n: int = 1,
                       encoding: str = JPEG) -> list[FrameResult]:
        return await self._do(_Calls.localize(images, timestamps, prior, model, gmp, gmp_every_n, encoding))

    async def localize_video(self, video, interval_s: float = 1.0, *, prior=None, model: str | None = None,
                             gmp: str = "never", gmp_every_n: int = 1) -> list[FrameResult]:
        return await self._do(_Calls.localize_video(video, interval_s, prior, model, gmp, gmp_every_n))

    async def create_session(self, *, prior=None, model: str | None = None, gmp: str = "never",
                             gmp_every_n: int = 1) -> dict:
        return await self._do(_Calls.create_session(prior, model, gmp, gmp_every_n))

    async def push_frames(self, session_id: str, images: Sequence[Any], timestamps: Sequence[float],
                          want_gmp: bool = False, encoding: str = JPEG) -> list[FrameResult]:
        return await self._do(_Calls.push_frames(session_id, images, timestamps, want_gmp, encoding))

    async def get_session(self, session_id: str) -> dict:
        return await self._do(_Calls.get_session(session_id))

    async def delete_session(self, session_id: str) -> None:
        await self._do(_Calls.delete_session(session_id))

    async def upload_model(self, bundle, aliases: Sequence[str] = ()) -> Model:
        return await self._do(_Calls.upload_model(bundle, aliases))

    async def list_models(self, name: str | None = None, include_retired: bool = False,
                          page_size: int = 0) -> list[Model]:
        models: list[Model] = []
        token = ""
        while True:
            page, token = await self._do(_Calls.list_models(name, include_retired, page_size, token))
            models += page
            if not token:
                return models

    async def get_model(self, ref: str) -> Model:
        return await self._do(_Calls.get_model(ref))

    async def resolve(self, lat: float, lon: float) -> list[Model]:
        return await self._do(_Calls.resolve(lat, lon))

    async def set_alias(self, name: str, alias: str, version: int) -> Model:
        return await self._do(_Calls.set_alias(name, alias, version))

    async def delete_model(self, ref: str) -> None:
        await self._do(_Calls.delete_model(ref))

    async def tracks(self) -> dict:
        return await self._do(_Calls.tracks())

    async def ready(self) -> bool:
        try:
            return (await self._http.get("/readyz")).status_code == 200
        except httpx.HTTPError:
            return False
