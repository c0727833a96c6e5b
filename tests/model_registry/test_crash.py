"""kill -9 during an upload: a real subprocess, killed with SIGKILL at each stage of the
upload path. Afterwards the catalog shows the upload either not at all or whole, every
bundle directory in the store is complete, a retry succeeds, and gc clears the leftovers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from model_registry import Registry
from model_registry.errors import ModelNotFound
from registry_fixtures import CITY, CITY_POINT, pack
from strm.bundle.manifest import MANIFEST_NAME, sha256_file

pytestmark = pytest.mark.e2e  # processes killed with -9

UPLOADER = textwrap.dedent("""
    import sys, time
    from model_registry import Registry, _faults

    root, bundle, stage = sys.argv[1:4]

    def hook(at):
        if at == stage:
            print("AT", at, flush=True)
            time.sleep(600)  # wait here for the SIGKILL

    _faults.set_hook(hook)
    reg = Registry(root)
    print("READY", flush=True)
    if stage == "streaming":
        data = open(bundle, "rb").read()
        reg.upload_stream(data[i:i + 4096] for i in range(0, len(data), 4096))
    else:
        reg.upload(bundle)
    print("DONE", flush=True)
""")


def kill_at(tmp_path, root, bundle, stage: str) -> None:
    script = tmp_path / "uploader.py"
    script.write_text(UPLOADER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, str(script), str(root), str(bundle), stage],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        line = ""
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line or line.startswith(("AT", "DONE")):
                break
        assert line.strip() == f"AT {stage}", (line, proc.stderr.read() if proc.poll() is not None else "")
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def assert_store_whole(reg: Registry) -> None:
    """No half-written bundle: each directory holds its manifest and every listed file intact."""
    for name in reg.store.bundle_dirs():
        d = reg.store.bundle_path(name)
        assert sha256_file(d / MANIFEST_NAME) == name
        manifest = json.loads((d / MANIFEST_NAME).read_text())
        assert sorted(p.name for p in d.iterdir()) == sorted([MANIFEST_NAME, *manifest["files"]])
        for fname, sha in manifest["files"].items():
            assert sha256_file(d / fname) == sha
    for obj in reg.store.objects.rglob("*"):
        if obj.is_file():
            assert sha256_file(obj) == obj.name


@pytest.mark.parametrize("stage", ["streaming", "validated", "objects", "bundle", "committed"])
def test_kill_9_during_upload(tmp_path, bundles, stage):
    root = tmp_path / "registry"
    with Registry(root) as reg:
        reg.upload(bundles.make("munich", 1, CITY), aliases=["production"])
    v2 = bundles.make("munich", 2, CITY)
    source = pack(v2, tmp_path / "v2.tar.gz") if stage == "streaming" else v2

    kill_at(tmp_path, root, source, stage)

    with Registry(root) as reg:
        refs = [r.ref for r in reg.list()]
        if stage == "committed":  # killed after the catalog commit: the upload is there, whole
            assert refs == ["munich@1", "munich@2"]
            with reg.acquire("munich@2") as rt:
                assert rt.ref == "munich@2"
        else:  # killed before it: the upload is not there at all
            assert refs == ["munich@1"]
            with pytest.raises(ModelNotFound):
                reg.get("munich@2")
        assert [r.ref for r in reg.resolve(*CITY_POINT)] == ["munich@1"]  # production never moved
        assert_store_whole(reg)
        # the client retries; a bundle the dead process had already materialised is reused
        assert reg.upload(v2).ref == "munich@2"
        with reg.acquire("munich@2") as rt:
            assert rt.ref == "munich@2"
        # and gc takes away whatever the dead process left in staging
        reg.gc(max_age_s=0)
        assert list(reg.store.tmp.iterdir()) == []
        assert len(reg.store.bundle_dirs()) == 2
        assert_store_whole(reg)


def test_gc_removes_an_orphaned_bundle(tmp_path, bundles):
    root = tmp_path / "registry"
    with Registry(root) as reg:
        reg.upload(bundles.make("munich", 1, CITY))
    kill_at(tmp_path, root, bundles.make("munich", 2, CITY), "bundle")
    with Registry(root) as reg:
        assert len(reg.store.bundle_dirs()) == 2  # the orphan: complete, but no catalog entry
        report = reg.gc(max_age_s=0)
        assert report.bundles_removed == 1 and report.objects_removed >= 1
        assert reg.store.bundle_dirs() == [reg.get("munich@1").manifest_sha256]
        with reg.acquire("munich@1"):
            pass
        assert_store_whole(reg)
