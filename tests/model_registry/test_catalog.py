"""Both catalog backends, against real SQLite and the real Redis: versions, aliases,
retirement, deletion, resolve order, and replicas that see each other through pub/sub."""

from __future__ import annotations

import threading
import time

import pytest

from model_registry import LATEST, PRODUCTION, Registry
from model_registry.catalog import RedisCatalog
from model_registry.errors import ModelNotFound, ValidationFailed, VersionExists
from model_registry.versions import NameState, VersionRow, add_version, parse_ref, retire, served_version
from registry_fixtures import CAMPUS, CAMPUS_POINT, CITY, CITY_POINT, COUNTRY, COUNTRY_POINT, REDIS_URL


def wait_for(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_versions_aliases_and_refs(make_registry, bundles):
    reg = make_registry()
    v1 = reg.upload(bundles.make("munich", 1, CITY))
    assert v1.ref == "munich@1" and v1.aliases == (LATEST,) and not v1.retired
    assert (v1.artifact_dir / "manifest.json").is_file()
    reg.upload(bundles.make("munich", 2, CITY), aliases=[PRODUCTION])
    reg.upload(bundles.make("munich", 3, CITY))
    # "name" = production if set, else latest
    assert reg.get("munich").ref == "munich@2"
    assert reg.get("munich@latest").ref == "munich@3"
    assert reg.get("munich@1").version == 1
    assert [r.ref for r in reg.list("munich")] == ["munich@1", "munich@2", "munich@3"]
    reg.set_alias("munich", PRODUCTION, 3)
    assert reg.get("munich").ref == "munich@3"
    assert reg.get("munich@3").aliases == (LATEST, PRODUCTION)
    reg.set_alias("munich", LATEST, 1)  # latest can be moved by hand (a rollback)
    assert reg.get("munich@latest").version == 1
    reg.remove_alias("munich", PRODUCTION)
    assert reg.get("munich").ref == "munich@1"
    for bad in ("munich@9", "munich@canary", "nowhere", "@3", "munich@"):
        with pytest.raises(ModelNotFound):
            reg.get(bad)
    with pytest.raises(ValidationFailed):
        reg.remove_alias("munich", LATEST)
    with pytest.raises(ValidationFailed):
        reg.set_alias("munich", "42", 1)  # an all-digit alias would read as a version


def test_immutable_and_monotonic(make_registry, bundles):
    reg = make_registry()
    reg.upload(bundles.make("munich", 5, CITY))
    with pytest.raises(VersionExists, match="different content"):
        reg.upload(bundles.make("munich", 5, CITY, edit=lambda m: m["metrics"].update(auc=0.9)))
    with pytest.raises(VersionExists, match="must be above 5"):
        reg.upload(bundles.make("munich", 4, CITY))
    reg.delete("munich@5")
    with pytest.raises(VersionExists, match="never reused"):  # deleted numbers stay taken
        reg.upload(bundles.make("munich", 5, CITY))
    assert reg.upload(bundles.make("munich", 6, CITY)).aliases == (LATEST,)


def test_retire_and_delete(make_registry, bundles):
    reg = make_registry()
    for v in (1, 2, 3):
        reg.upload(bundles.make("munich", v, CITY))
    reg.set_alias("munich", PRODUCTION, 3)
    retired = reg.retire("munich@3")
    assert retired.retired and retired.aliases == ()
    # production went with it, latest fell back to the highest live version
    assert reg.get("munich").ref == "munich@2" and reg.get("munich@latest").ref == "munich@2"
    assert [r.version for r in reg.list("munich")] == [1, 2]
    assert [r.version for r in reg.list("munich", include_retired=True)] == [1, 2, 3]
    assert reg.get("munich@3").retired  # still there by number
    with pytest.raises(ValidationFailed, match="retired"):
        reg.set_alias("munich", PRODUCTION, 3)
    with pytest.raises(VersionExists, match="retired"):
        reg.upload(reg.get("munich@3").artifact_dir)  # the identical bundle does not revive it
    artifact = reg.get("munich@2").artifact_dir
    reg.delete("munich@2")
    assert not artifact.exists()
    with pytest.raises(ModelNotFound):
        reg.get("munich@2")
    assert reg.get("munich").ref == "munich@1"
    reg.delete("munich@1")
    with pytest.raises(ModelNotFound):
        reg.get("munich")
    assert reg.resolve(*CITY_POINT) == []
    reg.delete("munich@3")
    # every object went with the last bundle that linked it
    assert list(reg.store.objects.rglob("*")) == [p for p in reg.store.objects.rglob("*") if p.is_dir()]


def test_resolve_nested_regions_and_served_versions(make_registry, bundles):
    reg = make_registry()
    reg.upload(bundles.make("germany", 1, COUNTRY))
    reg.upload(bundles.make("munich", 1, CITY))
    reg.upload(bundles.make("tum-campus", 1, CAMPUS))
    assert [r.name for r in reg.resolve(*CAMPUS_POINT)] == ["tum-campus", "munich", "germany"]
    assert [r.name for r in reg.resolve(*CITY_POINT)] == ["munich", "germany"]
    assert [r.name for r in reg.resolve(*COUNTRY_POINT)] == ["germany"]
    assert reg.resolve(40.0, -3.7) == []
    assert [r.name for r in reg.resolve_bbox(48.0, 11.0, 48.3, 11.8)] == ["tum-campus", "munich", "germany"]
    with pytest.raises(ValidationFailed, match="antimeridian"):
        reg.resolve_bbox(0.0, 170.0, 1.0, -170.0)
    # one version per name is served: production, else latest; a new region comes with it
    reg.upload(bundles.make("munich", 2, (48.0, 11.0, 48.4, 11.9)))
    assert [r.ref for r in reg.resolve(48.35, 11.85)] == ["munich@2", "germany@1"]
    reg.set_alias("munich", PRODUCTION, 1)
    assert [r.ref for r in reg.resolve(*CITY_POINT)] == ["munich@1", "germany@1"]
    assert [r.ref for r in reg.resolve(48.35, 11.85)] == ["germany@1"]
    reg.retire("munich@1")  # production goes; latest (2) is served again
    assert [r.ref for r in reg.resolve(48.35, 11.85)] == ["munich@2", "germany@1"]
    reg.retire("tum-campus@1")  # nothing live: not served at all
    assert [r.name for r in reg.resolve(*CAMPUS_POINT)] == ["munich", "germany"]


def test_a_restart_sees_the_same_catalog(make_registry, bundles):
    reg = make_registry()
    reg.upload(bundles.make("munich", 1, CITY), aliases=[PRODUCTION])
    reg.upload(bundles.make("munich", 2, CITY))
    reg.retire("munich@2")
    reg.close()
    again = make_registry()
    assert [(r.ref, r.aliases, r.retired) for r in again.list(include_retired=True)] == [
        ("munich@1", (LATEST, PRODUCTION), False), ("munich@2", (), True)]
    assert [r.ref for r in again.resolve(*CITY_POINT)] == ["munich@1"]


def test_on_change_is_called_for_own_changes(make_registry, bundles):
    seen = []
    reg = make_registry(on_change=seen.append)
    reg.upload(bundles.make("munich", 1, CITY))
    reg.set_alias("munich", PRODUCTION, 1)
    reg.retire("munich@1")
    reg.delete("munich@1")
    assert [(e.kind, e.name, e.version, e.alias, e.local) for e in seen] == [
        ("upload", "munich", 1, None, True), ("alias", "munich", 1, PRODUCTION, True),
        ("retire", "munich", 1, None, True), ("delete", "munich", 1, None, True)]


def test_concurrent_uploads_of_one_name_serialise(make_registry, bundles):
    regs = [make_registry(), make_registry()]
    dirs = [bundles.make("munich", v, CITY) for v in range(1, 7)]
    errors = []

    def worker(reg, mine):
        for d in mine:
            try:
                reg.upload(d)
            except VersionExists as exc:  # a lower version after a higher one: refused, fine
                errors.append(exc)
    threads = [threading.Thread(target=worker, args=(regs[i], dirs[i::2])) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    regs[0].refresh()
    versions = [r.version for r in regs[0].list("munich")]
    assert versions == sorted(versions) and len(versions) + len(errors) == 6
    assert regs[0].get("munich@latest").version == max(versions)
    # no bundle was left behind by a refused upload
    assert len(regs[0].store.bundle_dirs()) == len(versions)


# ----------------------------------------------------------------------------- Redis: replicas


def test_two_redis_replicas_see_each_other_through_pubsub(tmp_path, bundles, redis_prefix):
    events_b = []
    got = threading.Event()

    def on_b(change):
        events_b.append(change)
        got.set()
    a = Registry(tmp_path / "shared", catalog="redis", redis_url=REDIS_URL, redis_prefix=redis_prefix)
    b = Registry(tmp_path / "shared", catalog="redis", redis_url=REDIS_URL, redis_prefix=redis_prefix,
                 on_change=on_b)
    try:
        a.upload(bundles.make("munich", 1, CITY))
        assert got.wait(5), "replica b heard nothing"
        assert events_b[0].kind == "upload" and events_b[0].origin == a.id and not events_b[0].local
        # b's tile index follows without a restart, and without b asking the catalog
        assert wait_for(lambda: [r.ref for r in b.resolve(*CITY_POINT)] == ["munich@1"])
        b.upload(bundles.make("munich", 2, CITY))
        assert wait_for(lambda: a.get("munich@latest").version == 2)
        a.set_alias("munich", PRODUCTION, 1)
        assert wait_for(lambda: [r.ref for r in b.resolve(*CITY_POINT)] == ["munich@1"])
        assert wait_for(lambda: b.get("munich").aliases == (PRODUCTION,))
        b.retire("munich@1")
        assert wait_for(lambda: [r.ref for r in a.resolve(*CITY_POINT)] == ["munich@2"])
        a.delete("munich@2")
        assert wait_for(lambda: b.resolve(*CITY_POINT) == [])
        assert wait_for(lambda: len(events_b) == 5)
        assert [(e.kind, e.local) for e in events_b] == [
            ("upload", False), ("upload", True), ("alias", False), ("retire", True), ("delete", False)]
    finally:
        a.close()
        b.close()


def test_a_replica_answers_for_a_model_it_has_not_heard_of_yet(tmp_path, bundles, redis_prefix):
    class Deaf(RedisCatalog):
        def subscribe(self, callback):
            pass  # b never listens

    a = Registry(tmp_path / "shared", catalog="redis", redis_url=REDIS_URL, redis_prefix=redis_prefix)
    b = Registry(tmp_path / "shared", catalog=Deaf(REDIS_URL, prefix=redis_prefix))
    try:
        a.upload(bundles.make("munich", 1, CITY))
        assert b.get("munich@1").ref == "munich@1"  # a miss asks the catalog before failing
    finally:
        a.close()
        b.close()


def test_redis_prefixes_isolate_registries(tmp_path, bundles, redis_prefix):
    a = Registry(tmp_path / "a", catalog="redis", redis_url=REDIS_URL, redis_prefix=redis_prefix)
    other = Registry(tmp_path / "b", catalog="redis", redis_url=REDIS_URL, redis_prefix=redis_prefix + "-other")
    try:
        a.upload(bundles.make("munich", 1, CITY))
        time.sleep(0.2)
        assert other.list() == []
    finally:
        a.close()
        other.close()
        import redis as redis_lib
        client = redis_lib.Redis.from_url(REDIS_URL)
        keys = list(client.scan_iter(match=f"{redis_prefix}-other:*"))
        if keys:
            client.delete(*keys)


# ----------------------------------------------------------------------------- the pure rules


def test_pure_transitions():
    row = VersionRow(1, "{}", "a" * 64, "2024-01-01T00:00:00+00:00")
    s = add_version(NameState("x"), row, ["production"])
    assert s.hwm == 1 and s.aliases == {"latest": 1, "production": 1} and served_version(s) == 1
    s2 = add_version(s, row._replace(version=2, manifest_sha256="b" * 64))
    assert served_version(s2) == 1 and s2.aliases["latest"] == 2
    s3 = retire(s2, 1)
    assert served_version(s3) == 2 and "production" not in s3.aliases
    assert s2.aliases["production"] == 1  # states are values: s2 did not change
    with pytest.raises(TypeError):
        s3.aliases["x"] = 1  # and read-only
    assert parse_ref("a@7") == ("a", 7, None) and parse_ref("a@prod") == ("a", None, "prod")


def test_an_older_state_never_overwrites_a_newer_one(make_registry, bundles):
    # the subscriber thread and a local commit may apply states of one name out of order
    held = {}

    class Late(make_registry.catalog_type):  # hands out a state read earlier, as a late subscriber thread would
        def load(self, name):
            return held.pop(name, None) or super().load(name)

    catalog = make_registry.open_catalog(Late)
    reg = make_registry(catalog=catalog)
    reg.upload(bundles.make("munich", 1, CITY))
    stale = catalog.load("munich")
    reg.upload(bundles.make("munich", 2, CITY))
    assert catalog.load("munich").rev == stale.rev + 1
    held["munich"] = stale
    reg.refresh("munich")  # applies the stale state
    assert reg.get("munich").ref == "munich@2"
