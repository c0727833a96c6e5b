"""Fixtures shared by the test modules.

* Redis: `redis_url` (the shared Redis on 127.0.0.1:6379, or a clear failure), `redis_namespace`
  (fresh key prefixes, their keys removed afterwards), `redis_prefix` and `make_registry` (the
  registry catalog on sqlite and on Redis).
* Bundles: `bundles` (the registry tests' two exported bases, copied under rewritten manifests) and
  `tracked` (a world from the orthophoto crop, its dataset and a tracked bundle), each built once a session.
* Servers, real `strm serve` processes (service_support.Server, a service.testing.LiveServer with the
  suite's API keys: ADMIN_KEY, CLIENT_KEY, OTHER_KEY there): `start_server` (in a test) and
  `start_module_server` (in a module-scoped fixture) start them, and stop every one still running when
  their scope ends, checking its exit report; `server` is a module's own server, configured by
  overriding `server_env` in the module (a module that needs more, an upload, say, overrides `server`
  itself and asks for this one).

Heavy imports stay inside the fixtures: collecting a module that uses none of them costs nothing.

Markers (pyproject.toml): a test that uses the shared Redis or a live server through these fixtures is
marked `e2e` here (pytest_collection_modifyitems), one that uses `tracked` `slow`; a module or test that
starts other processes in its own way (Chromium, npm, torchrun, Ray, the `strm` CLI) says so with
`pytestmark` or a decorator, as does one that runs the service in-process (`service`) or builds a world of
its own (`slow`). What is left is a unit test: `make test-fast` runs those.
"""

from __future__ import annotations

import re
import uuid
from pathlib import Path

import pytest

REDIS_URL = "redis://127.0.0.1:6379/0"  # what scripts/test-prereqs.sh starts


# ----------------------------------------------------------------------------- markers

# Fixtures that reach another process: the shared Redis, or a `strm serve` (each depends on one of these).
E2E_FIXTURES = frozenset({"redis_url", "start_server", "start_module_server"})
SLOW_FIXTURES = frozenset({"tracked"})  # a world of three days, simulated and tracked


def pytest_collection_modifyitems(items) -> None:
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        params = getattr(getattr(item, "callspec", None), "params", {})
        if fixtures & E2E_FIXTURES or params.get("make_registry") == "redis":
            item.add_marker(pytest.mark.e2e)
        if fixtures & SLOW_FIXTURES:
            item.add_marker(pytest.mark.slow)


# ----------------------------------------------------------------------------- Redis


@pytest.fixture(scope="session")
def redis_url() -> str:
    """The shared Redis's URL, once it answers PING; every test that needs it fails, saying so, when it does not."""
    import redis

    client = redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2)
    try:
        client.ping()
    except redis.RedisError:
        pytest.fail("these tests need Redis on 127.0.0.1:6379 (redis-server --port 6379)")
    finally:
        client.close()
    return REDIS_URL


@pytest.fixture(scope="module")
def redis_namespace(redis_url):
    """new(label) -> a key prefix `<label>-<hex>:` no other test (or suite) uses. After the module, every key
    under each prefix handed out is deleted, and checked gone."""
    import redis

    prefixes: list[str] = []

    def new(label: str = "strm-test") -> str:
        prefixes.append(f"{label}-{uuid.uuid4().hex[:10]}:")
        return prefixes[-1]

    yield new
    client = redis.Redis.from_url(redis_url)
    try:
        for prefix in prefixes:
            for key in client.scan_iter(f"{prefix}*"):
                client.delete(key)
            assert not list(client.scan_iter(f"{prefix}*")), prefix
    finally:
        client.close()


@pytest.fixture
def redis_prefix(redis_url):
    """A Redis key prefix for a registry catalog (`<prefix>:...`) no other test uses; its keys are removed afterwards."""
    import redis

    client = redis.Redis.from_url(redis_url)
    prefix = f"strm-test:registry:{uuid.uuid4().hex[:10]}"
    yield prefix
    keys = list(client.scan_iter(match=f"{prefix}:*"))
    if keys:
        client.delete(*keys)
    client.close()


@pytest.fixture(params=["sqlite", "redis"])
def make_registry(request, tmp_path):
    """Factory of registries on one artifact root and one catalog, for both backends.

    make_registry.open_catalog(cls) opens that one catalog as `cls`, a test's subclass of the backend's
    class (make_registry.catalog_type), for make_registry(catalog=...)."""
    from model_registry import Registry
    from model_registry.catalog import RedisCatalog, SQLiteCatalog

    opened = []
    prefix = request.getfixturevalue("redis_prefix") if request.param == "redis" else None
    catalog_type = RedisCatalog if request.param == "redis" else SQLiteCatalog

    def open_catalog(cls: type = catalog_type):
        assert issubclass(cls, catalog_type), (cls, catalog_type)
        if request.param == "redis":
            return cls(REDIS_URL, prefix=prefix)
        (tmp_path / "registry").mkdir(exist_ok=True)
        return cls(tmp_path / "registry" / "catalog.sqlite")

    def factory(**kwargs):
        if request.param == "redis" and "catalog" not in kwargs:
            kwargs.setdefault("redis_url", REDIS_URL)
            kwargs.setdefault("redis_prefix", prefix)
        kwargs.setdefault("catalog", request.param)
        reg = Registry(tmp_path / "registry", **kwargs)
        opened.append(reg)
        return reg

    factory.backend, factory.catalog_type, factory.open_catalog = request.param, catalog_type, open_catalog
    yield factory
    for reg in opened:
        reg.close()


# ----------------------------------------------------------------------------- bundles


@pytest.fixture(scope="session")
def bundles(tmp_path_factory):
    """registry_fixtures.Bundles: makes bundle directories from two tiny exported bases (with and without a decoder)."""
    from registry_fixtures import make_bundles

    return make_bundles(tmp_path_factory.mktemp("bundles"))


@pytest.fixture(scope="session")
def tracked(tmp_path_factory):
    """(world, dataset, bundle): a world of three days from the orthophoto crop, a dataset of all, and a bundle
    whose latent map and tracker hold the first two (tracker_fixtures.make_tracked)."""
    from tracker_fixtures import make_tracked

    return make_tracked(tmp_path_factory.mktemp("tracker"))


# ----------------------------------------------------------------------------- servers


class ServerStarter:
    """start(workdir=None, registry_root=None, env=None, name="srv") -> a started, ready service_support.Server.

    workdir defaults to a fresh temporary folder, registry_root to workdir/registry. close() stops every
    server it started that still runs (a server the test stopped or killed itself is left as it is), and
    checks each exit report: drained and stopped, torch never imported."""

    def __init__(self, tmp_path_factory, label: str):
        self.tmp_path_factory, self.label = tmp_path_factory, label
        self.started: list = []

    def __call__(self, workdir: Path | None = None, registry_root: Path | None = None, env: dict | None = None,
                 name: str = "srv", timeout: float = 60.0):
        from service_support import Server

        workdir = Path(workdir) if workdir is not None else self.tmp_path_factory.mktemp(f"{self.label}-{name}")
        srv = Server(workdir, registry_root if registry_root is not None else workdir / "registry", env=env, name=name)
        self.started.append(srv)
        return srv.start(timeout)

    def close(self) -> None:
        problems = []
        for srv in reversed(self.started):
            if not srv.running:
                srv.kill()  # already ended: only its log to close
                continue
            try:
                report = srv.stop()
            except Exception as exc:
                problems.append(f"{srv.name}: {exc!r}\n{srv.log()}")
                srv.kill()
                continue
            if not (report.get("stopped") and report.get("torch_imported") is False):
                problems.append(f"{srv.name}: exit report {report}\n{srv.log()}")
        assert not problems, "\n".join(problems)


@pytest.fixture
def start_server(request, tmp_path_factory):
    """Starts servers for one test (ServerStarter); they stop when the test ends."""
    starter = ServerStarter(tmp_path_factory, re.sub(r"\W", "_", request.node.name)[:30])
    yield starter
    starter.close()


@pytest.fixture(scope="module")
def start_module_server(request, tmp_path_factory):
    """Starts servers for a module's fixtures (ServerStarter); they stop when the module ends."""
    starter = ServerStarter(tmp_path_factory, request.module.__name__.rpartition(".")[2])
    yield starter
    starter.close()


@pytest.fixture(scope="module")
def server_env() -> dict:
    """STRM_* settings of the module's `server`: none, the defaults. A module overrides this fixture to set them."""
    return {}


@pytest.fixture(scope="module")
def server(start_module_server, server_env):
    """The module's own `strm serve`, with an empty registry and the settings of `server_env`."""
    return start_module_server(env=server_env, name="server")
