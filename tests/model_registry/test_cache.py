"""The loaded-model cache: LRU under a budget, never evicting a model in use, warming
before an alias switch, refusing corrupt artifacts, and its counters."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from model_registry import PRODUCTION, Registry
from model_registry.catalog import SQLiteCatalog
from registry_fixtures import CITY, CITY_POINT
from strm.bundle.errors import BundleError
from strm.bundle.manifest import GRAPH_FILES


def model_bytes(rec) -> int:
    return sum((rec.artifact_dir / f).stat().st_size for f in GRAPH_FILES.values())


@pytest.fixture
def three(tmp_path, bundles):
    """A registry whose budget holds two of its three (equal-sized) models."""
    probe = Registry(tmp_path / "registry", durable=False)
    recs = [probe.upload(bundles.make(n, 1, CITY)) for n in ("alpha", "beta", "gamma")]
    probe.close()
    size = model_bytes(recs[0])
    reg = Registry(tmp_path / "registry", durable=False, cache_budget_bytes=2 * size + size // 2)
    yield reg
    reg.close()


def test_lru_eviction_under_budget_never_evicts_a_held_model(three):
    reg = three
    with reg.acquire("alpha") as alpha:
        assert alpha.ref == "alpha@1"
        with reg.acquire("beta"):
            pass
        with reg.acquire("gamma"):  # over budget: the idle LRU (beta) goes, not the held alpha
            pass
        assert reg.cache.refs() == ["alpha@1", "gamma@1"]
        # alpha is the least recently used but held: loading beta again evicts gamma instead
        with reg.acquire("beta"):
            assert reg.cache.refs() == ["alpha@1", "beta@1"]
        # the held model still runs
        mu = alpha.encode(np.zeros((1, 3, 32, 32), np.float32))
        assert mu.shape == (1, alpha.latent_dim)
    s = reg.stats()
    assert (s["loads"], s["misses"], s["hits"], s["evictions"]) == (4, 4, 0, 2)
    assert s["bytes"] <= s["budget_bytes"] and s["pinned"] == 0 and s["models"] == 2
    with reg.acquire("beta"):
        pass
    assert reg.stats()["hits"] == 1


def test_all_held_overruns_the_budget_then_recovers(three):
    reg = three
    with reg.acquire("alpha"), reg.acquire("beta"), reg.acquire("gamma"):
        s = reg.stats()
        assert s["models"] == 3 and s["pinned"] == 3 and s["bytes"] > s["budget_bytes"]
    # gamma was released first, while the others were still held: the only idle model, it
    # went at once, and the cache is back within budget
    s = reg.stats()
    assert s["bytes"] <= s["budget_bytes"] and reg.cache.refs() == ["alpha@1", "beta@1"]


def test_concurrent_misses_load_once(three):
    reg = three
    barrier = threading.Barrier(4)
    refs = []

    def worker():
        barrier.wait()
        with reg.acquire("alpha") as rt:
            refs.append(rt)
    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len({id(r) for r in refs}) == 1
    s = reg.stats()
    assert s["loads"] == 1 and s["misses"] == 1 and s["hits"] == 3


def test_corrupt_artifact_is_refused_at_load(three):
    reg = three
    rec = reg.get("alpha")
    with open(rec.artifact_dir / "head.onnx", "r+b") as fh:  # flip one byte in place
        fh.seek(100)
        byte = fh.read(1)
        fh.seek(100)
        fh.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(BundleError, match="alpha@1: refusing a corrupt artifact: .*head.onnx: sha256"):
        with reg.acquire("alpha"):
            pass
    assert reg.stats()["load_failures"] == 1 and "alpha@1" not in reg.cache
    # a manifest rewritten to match tampered files is caught by the catalog's manifest sha256
    rec = reg.get("beta")
    (rec.artifact_dir / "manifest.json").write_text((rec.artifact_dir / "manifest.json").read_text() + " ")
    with pytest.raises(BundleError, match="the catalog recorded"):
        reg.warm("beta")


def test_alias_switch_warms_the_new_version_first(tmp_path, bundles):
    seen_loaded = []

    class Watched(SQLiteCatalog):
        def transact(self, name, fn, change):  # look at the cache at the moment of the switch
            if change.kind == "alias":
                seen_loaded.append("munich@2" in reg.cache)
            return super().transact(name, fn, change)

    reg = Registry(tmp_path / "registry", catalog=Watched(tmp_path / "catalog.sqlite"), durable=False)
    reg.upload(bundles.make("munich", 1, CITY), aliases=[PRODUCTION])
    reg.upload(bundles.make("munich", 2, CITY))
    served = reg.resolve(*CITY_POINT)[0]
    with reg.acquire(served.ref):  # traffic on v1
        pass
    reg.set_alias("munich", PRODUCTION, 2)
    assert seen_loaded == [True]  # loaded and warmed before the alias moved
    loads = reg.stats()["loads"]
    with reg.acquire(reg.resolve(*CITY_POINT)[0].ref) as rt:
        assert rt.ref == "munich@2"
    assert reg.stats()["loads"] == loads  # the first request after the switch is a hit
    reg.close()


def test_alias_does_not_move_to_a_corrupt_version(tmp_path, bundles):
    reg = Registry(tmp_path / "registry", durable=False)
    reg.upload(bundles.make("munich", 1, CITY), aliases=[PRODUCTION])
    v2 = reg.upload(bundles.make("munich", 2, CITY))
    with reg.acquire("munich"):
        pass
    (v2.artifact_dir / "encoder.onnx").write_bytes(b"rotten")
    with pytest.raises(BundleError):
        reg.set_alias("munich", PRODUCTION, 2)
    assert reg.get("munich").ref == "munich@1"
    reg.close()


def test_retired_and_deleted_models_leave_the_cache(three):
    reg = three
    reg.warm("alpha")
    with reg.acquire("beta"):
        reg.delete("beta@1")
        assert "beta@1" in reg.cache  # held: dropped only at release
    assert "beta@1" not in reg.cache
    reg.retire("alpha@1")
    assert "alpha@1" not in reg.cache
