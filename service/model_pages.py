"""ListModels in pages, the same for REST and gRPC.

A page holds at most `page_size` models (0: the configured default; above the configured maximum: cut
to it) and ends before the manifests it carries pass a byte budget, so a listing fits any client's
message limit however large the catalog grows (each manifest is itself bounded at upload). A page
always holds at least one model, so listing always makes progress.

The page token is an opaque cursor: the last (name, version) of the page before. The models are
ordered by name, then version, so a model uploaded or deleted between two pages shifts nothing:
each model present throughout is listed exactly once.
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Iterable, Sequence
from typing import NamedTuple

from model_registry.errors import ValidationFailed
from service.registry_port import ModelRecordLike

_TOKEN_VERSION = 1


class PageRequest(NamedTuple):
    page_size: int = 0  # 0: the service's default
    page_token: str = ""  # "" or a next_page_token from the page before


class ModelPage(NamedTuple):
    models: list[ModelRecordLike]
    next_page_token: str  # "" on the last page


def encode_token(name: str, version: int) -> str:
    raw = json.dumps({"v": _TOKEN_VERSION, "after": [name, version]}, separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_token(token: str) -> tuple[str, int]:
    """(name, version) the page starts after; ValidationFailed for anything this service did not issue."""
    bad = ValidationFailed([f"page_token: {token[:64]!r} is not a page token from a listing of this service"],
                           subject="request")
    if len(token) > 512:
        raise bad
    try:
        data = json.loads(base64.urlsafe_b64decode(token + "=" * (-len(token) % 4)))
        name, version = data["after"]
        if data.get("v") != _TOKEN_VERSION or not isinstance(name, str) or type(version) is not int:
            raise bad
    except (binascii.Error, ValueError, TypeError, KeyError, AttributeError):
        raise bad from None
    return name, version


def _manifest_bytes(rec: ModelRecordLike) -> int:
    return len(rec.manifest.model_dump_json())


def page_of(records: Iterable[ModelRecordLike], request: PageRequest, *, default_size: int, max_size: int,
            max_bytes: int) -> ModelPage:
    """One page of `records` (any order; they are sorted here) after the request's token."""
    if request.page_size < 0:
        raise ValidationFailed([f"page_size: {request.page_size} is negative"], subject="request")
    size = min(request.page_size or default_size, max_size)
    ordered: Sequence[ModelRecordLike] = sorted(records, key=lambda r: (r.name, r.version))
    if request.page_token:
        after = decode_token(request.page_token)
        ordered = [r for r in ordered if (r.name, r.version) > after]
    page: list[ModelRecordLike] = []
    used = 0
    for rec in ordered:
        if len(page) == size:
            break
        cost = _manifest_bytes(rec)
        if page and used + cost > max_bytes:
            break
        page.append(rec)
        used += cost
    more = len(page) < len(ordered)
    return ModelPage(page, encode_token(page[-1].name, page[-1].version) if more else "")


__all__ = ["ModelPage", "PageRequest", "decode_token", "encode_token", "page_of"]
