"""The content-addressed artifact store: a directory tree, shareable between nodes.

    ROOT/objects/sha256/ab/abcdef...     every file of every bundle, named by its sha256
    ROOT/bundles/<manifest sha256>/      one materialised bundle: manifest.json + hard links
                                         to its objects, ready for strm.runtime.Runtime
    ROOT/tmp/                            staging; nothing here is ever visible as a model

Nothing is written in place. An object appears by `link` (or copy + `rename`) of a
complete, fsynced file; a bundle directory appears by `rename` of a complete staging
directory. So a reader (or a process restarted after `kill -9`) sees each object and each
bundle either whole or not at all. A bundle directory is named by the sha256 of its
manifest, which holds the name, version and every file's sha256: two different uploads
can never collide on a path, and the same upload twice lands on the same path.

A bundle is not a model until the catalog records it; a bundle left behind by a crash
between the rename and the catalog commit is invisible, reused by a retry, and removed by
`gc`. A bundle's hard links are its objects' reference counts: an object whose link count
drops to 1 is referenced by no bundle and may go. Where the filesystem has no hard links
the store copies instead, and objects then only serve deduplication of uploads in flight.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

from model_registry import _faults
from strm.bundle.manifest import MANIFEST_NAME

_NO_LINK = {errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS}


class GCReport(NamedTuple):
    tmp_removed: int
    bundles_removed: int
    objects_removed: int


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ContentStore:
    def __init__(self, root: str | os.PathLike, durable: bool = True):
        self.root = Path(root)
        self.objects = self.root / "objects" / "sha256"
        self.bundles = self.root / "bundles"
        self.tmp = self.root / "tmp"
        self.durable = durable
        for d in (self.objects, self.bundles, self.tmp):
            d.mkdir(parents=True, exist_ok=True)

    # -- paths

    def object_path(self, sha256: str) -> Path:
        return self.objects / sha256[:2] / sha256

    def bundle_path(self, manifest_sha256: str) -> Path:
        return self.bundles / manifest_sha256

    def staging(self, kind: str) -> Path:
        """A fresh private directory on the store's filesystem, so renames out of it are atomic."""
        return Path(tempfile.mkdtemp(prefix=f"{kind}-{os.getpid()}-", dir=self.tmp))

    # -- writes

    def _sync(self, path: Path) -> None:
        if self.durable:
            fsync_dir(path)

    def _put_object(self, src: Path, sha256: str) -> None:
        """Make the object exist; `src` is complete and fsynced, on this filesystem."""
        dst = self.object_path(sha256)
        if dst.exists():
            return
        dst.parent.mkdir(exist_ok=True)
        try:
            os.link(src, dst)
        except FileExistsError:
            return  # another upload of the same content won the race
        except OSError as exc:
            if exc.errno not in _NO_LINK:
                raise
            tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)  # same content whoever wins
        self._sync(dst.parent)

    def _link_object(self, sha256: str, src: Path, dst: Path) -> None:
        """dst = the object, by hard link (copy where there are none). If a concurrent
        delete removed the object after `_put_object`, put it back from `src` and retry."""
        for _ in range(3):
            self._put_object(src, sha256)
            try:
                os.link(self.object_path(sha256), dst)
                return
            except FileNotFoundError:
                continue
            except OSError as exc:
                if exc.errno not in _NO_LINK:
                    raise
                shutil.copyfile(src, dst)
                return
        raise OSError(f"object {sha256} keeps disappearing while being linked")

    def commit_bundle(self, staged: Path, manifest_sha256: str, files: dict[str, str]) -> tuple[Path, bool]:
        """Store a validated staging directory as bundles/<manifest_sha256>.

        Returns (bundle path, created). created is False when an identical bundle was
        there already (a retry, or the same upload twice)."""
        final = self.bundle_path(manifest_sha256)
        if final.is_dir():
            return final, False
        for fname, sha in files.items():
            self._put_object(staged / fname, sha)
        _faults.point("objects")
        build = self.staging("bundle")
        try:
            for fname, sha in files.items():
                self._link_object(sha, staged / fname, build / fname)
            # the manifest is stored as uploaded, byte for byte; its sha256 names the bundle
            self._link_object(manifest_sha256, staged / MANIFEST_NAME, build / MANIFEST_NAME)
            self._sync(build)
            try:
                os.rename(build, final)
            except OSError as exc:
                if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                    raise
                shutil.rmtree(build, ignore_errors=True)  # identical content won the race
                return final, False
            self._sync(self.bundles)
        except BaseException:
            shutil.rmtree(build, ignore_errors=True)
            raise
        _faults.point("bundle")
        return final, True

    def remove_bundle(self, manifest_sha256: str) -> int:
        """Remove a bundle and the objects no other bundle links; returns objects removed."""
        path = self.bundle_path(manifest_sha256)
        if not path.is_dir():
            return 0
        shas = self._bundle_object_shas(path, manifest_sha256)
        grave = self.staging("deleted")
        os.rename(path, grave / "bundle")  # disappears atomically, then is taken apart
        shutil.rmtree(grave, ignore_errors=True)
        return self._drop_unlinked(shas)

    def _bundle_object_shas(self, path: Path, manifest_sha256: str) -> list[str]:
        import json

        try:
            files = json.loads((path / MANIFEST_NAME).read_bytes()).get("files", {})
        except (OSError, ValueError):
            files = {}
        return [manifest_sha256, *files.values()]

    def _drop_unlinked(self, shas: Iterable[str], min_age_s: float = 0.0) -> int:
        removed = 0
        now = time.time()
        for sha in shas:
            obj = self.object_path(sha)
            try:
                st = obj.stat()
            except FileNotFoundError:
                continue
            if st.st_nlink == 1 and now - st.st_mtime >= min_age_s:
                obj.unlink(missing_ok=True)
                removed += 1
        return removed

    # -- reads

    def bundle_dirs(self) -> list[str]:
        return sorted(p.name for p in self.bundles.iterdir() if p.is_dir())

    def gc(self, live_bundles: set[str], max_age_s: float = 3600.0) -> GCReport:
        """Remove what no catalog entry needs and that is older than `max_age_s` (younger
        entries may belong to an upload in flight on this or another node)."""
        now = time.time()
        tmp_removed = bundles_removed = objects_removed = 0
        for p in self.tmp.iterdir():
            if now - p.lstat().st_mtime >= max_age_s:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                tmp_removed += 1
        for name in self.bundle_dirs():
            if name not in live_bundles and now - self.bundle_path(name).lstat().st_mtime >= max_age_s:
                objects_removed += self.remove_bundle(name)
                bundles_removed += 1
        all_objects = (p.name for d in self.objects.iterdir() if d.is_dir() for p in d.iterdir()
                       if not p.name.startswith("."))
        objects_removed += self._drop_unlinked(list(all_objects), min_age_s=max_age_s)
        return GCReport(tmp_removed, bundles_removed, objects_removed)
