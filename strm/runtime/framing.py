"""One binary framing for the state a session stores: magic, header length, JSON header, arrays.

    pack(MAGIC, {"n": 3, ...}, body)  ->  MAGIC + uint32 little-endian header length + header + body
    unpack(MAGIC, blob, "what")       ->  (header dict, offset of the body)
"""

from __future__ import annotations

import json
import struct


def pack(magic: bytes, meta: dict, body: bytes) -> bytes:
    header = json.dumps(meta).encode()
    return magic + struct.pack("<I", len(header)) + header + body


def unpack(magic: bytes, blob: bytes, what: str) -> tuple[dict, int]:
    """The header and where the body starts; ValueError naming `what` when the blob is not one."""
    if not blob.startswith(magic) or len(blob) < len(magic) + 4:
        raise ValueError(f"not a serialised {what}")
    off = len(magic)
    (hlen,) = struct.unpack_from("<I", blob, off)
    off += 4
    try:
        meta = json.loads(blob[off:off + hlen])
    except ValueError as exc:
        raise ValueError(f"serialised {what} has an unreadable header: {exc}") from None
    return meta, off + hlen
