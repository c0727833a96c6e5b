"""Model bundles for upload: a bundle directory is packed as .tar.gz; a .tar.gz is sent as is."""

from __future__ import annotations

import io
import tarfile
from collections.abc import Iterator
from pathlib import Path


def bundle_bytes(bundle: str | Path | bytes) -> bytes:
    """The .tar.gz of a bundle directory (its plain files under one folder), or the archive's bytes."""
    if isinstance(bundle, (bytes, bytearray)):
        return bytes(bundle)
    path = Path(bundle)
    if path.is_file():
        return path.read_bytes()
    if not (path / "manifest.json").is_file():
        raise FileNotFoundError(f"{path} is neither a bundle directory (manifest.json) nor a .tar.gz")
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for f in sorted(path.iterdir()):
            if f.is_file() and not f.name.startswith("."):
                tf.add(f, arcname=f"bundle/{f.name}", recursive=False)
    return buf.getvalue()


def chunks(blob: bytes, size: int = 1 << 20) -> Iterator[bytes]:
    for i in range(0, len(blob), size):
        yield blob[i: i + size]
