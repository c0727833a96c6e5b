"""Builders for the model registry tests (their fixtures, `bundles`, `redis_prefix` and
`make_registry`, are in conftest.py).

Two tiny models are exported once per session (with and without a decoder); every other
bundle is a copy of their graphs under a rewritten manifest, which keeps the suite fast:
the graphs, hence the sha256s, are unchanged.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tarfile
import uuid
from collections.abc import Callable
from pathlib import Path

from strm.bundle.manifest import MANIFEST_NAME, sha256_file

NORM = (48.0, 11.0, 48.5, 11.8)
COUNTRY = (47.27, 5.87, 55.06, 15.04)  # Germany-ish
CITY = (48.06, 11.36, 48.25, 11.72)  # Munich-ish
CAMPUS = (48.145, 11.565, 48.152, 11.575)  # a campus inside the city
CAMPUS_POINT = (48.148, 11.570)
CITY_POINT = (48.10, 11.45)
COUNTRY_POINT = (52.52, 13.40)
REDIS_URL = "redis://127.0.0.1:6379/0"


class Bundles:
    """Makes bundle directories from the session's two exported bases."""

    def __init__(self, base: Path, base_norecon: Path, workdir: Path):
        self.base, self.base_norecon, self.workdir = base, base_norecon, workdir

    def make(self, name: str = "region", version: int = 1, region_bbox=NORM, recon: bool = True,
             edit: Callable[[dict], None] | None = None, dest: Path | None = None) -> Path:
        src = self.base if recon else self.base_norecon
        dest = dest or self.workdir / f"{name}-{version}-{uuid.uuid4().hex[:6]}"
        shutil.copytree(src, dest)
        manifest = json.loads((dest / MANIFEST_NAME).read_text())
        manifest.update(name=name, version=version)
        manifest["region_bbox"] = dict(zip(("min_lat", "min_lon", "max_lat", "max_lon"), region_bbox))
        if edit is not None:
            edit(manifest)
        (dest / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2))
        return dest

    def rehash(self, bundle: Path) -> None:
        """Make the manifest's sha256s match the files again (after replacing a graph)."""
        manifest = json.loads((bundle / MANIFEST_NAME).read_text())
        manifest["files"] = {f: sha256_file(bundle / f) for f in manifest["files"]}
        (bundle / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2))


def make_bundles(root: Path) -> Bundles:
    """The two bases under `root` (conftest.py's session fixture `bundles` makes them once)."""
    from strm.export.testing import make_tiny_bundle

    base = make_tiny_bundle(root / "base", name="base", norm_bbox=NORM, seed=1)
    norecon = make_tiny_bundle(root / "base-norecon", name="base", norm_bbox=NORM, seed=2, with_recon=False)
    return Bundles(base, norecon, root)


def pack(bundle: Path, out: Path, top: str | None = "bundle") -> Path:
    """A .tar.gz of a bundle directory, its files under `top/` (or at the top level)."""
    with tarfile.open(out, "w:gz") as tf:
        for f in sorted(bundle.iterdir()):
            tf.add(f, arcname=f"{top}/{f.name}" if top else f.name)
    return out


def add_member(tf: tarfile.TarFile, name: str, data: bytes = b"", **attrs) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    for key, value in attrs.items():
        setattr(info, key, value)
    tf.addfile(info, io.BytesIO(data) if data else None)


def tree_digest(root: Path) -> str:
    """Every path under root with its type, link target and content: equal digests mean
    the tree is exactly as it was. SQLite's WAL index (-shm) is left out: it is shared
    memory that every read rewrites, not data."""
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(dirnames + filenames):
            if name.endswith(".sqlite-shm"):
                continue
            p = Path(dirpath) / name
            rel = p.relative_to(root).as_posix()
            if p.is_symlink():
                h.update(f"L {rel} {os.readlink(p)}\n".encode())
            elif p.is_dir():
                h.update(f"D {rel}\n".encode())
            else:
                h.update(f"F {rel} {sha256_file(p)}\n".encode())
    return h.hexdigest()


def catalog_snapshot(reg) -> list:
    return [(r.ref, r.aliases, r.retired, r.manifest_sha256) for r in reg.list(include_retired=True)]
