"""A harness, not part of serving: the real gRPC + REST server in a child process on loopback, for the
tests, the demo and the benchmarks (as `starlette.testclient` is Starlette's).

    from service.testing import LiveKeys, LiveServer

    with LiveServer(workdir, settings={"max_sessions": 8}) as srv:   # registry: workdir/registry
        Client(srv.grpc_target, api_key=srv.keys.admin).upload_model(bundle)
        httpx.get(f"{srv.rest}/v1/models", headers=LiveKeys.headers(srv.keys.client))
    srv.report   # the exit report: {"rest", "grpc", "pid", "stopped": True, "torch_imported": False}

The server binds free ports (port 0) and reports them through a port file; it is ready when /readyz
answers 200, never after a sleep. stop() is SIGTERM (the service drains, persists its sessions and
writes its exit report into the port file), kill() is SIGKILL (a crash). The child runs
`python -m service.testing` (below: `service.server.run` on the STRM_* settings, what `strm serve` runs
without flags); `command=` runs something else that takes `--port-file PATH`, e.g. `strm serve`.

Settings come from the environment, as for `strm serve`: the parent's, then this module's defaults
(loopback, ports 0, the registry, the keys, a 3 s shutdown grace), then `settings` (ServiceSettings
field names: {"max_sessions": 8} is STRM_MAX_SESSIONS=8), then `env` (raw variables), later winning.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import secrets
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

PACKAGE_ROOT = Path(__file__).resolve().parents[1]  # the folder holding `service`: the child's cwd by default
SHUTDOWN_GRACE_S = "3"


@dataclass(frozen=True)
class LiveKeys:
    """API keys for a live server: `admin` (scope admin), `client` and `other` (scope localize, two
    tenants: neither sees the other's sessions). `names` are their principals."""

    admin: str
    client: str
    other: str
    names: tuple[str, str, str] = ("admin", "client", "other")

    @classmethod
    def fresh(cls, label: str = "live", principal_prefix: str = "") -> LiveKeys:
        """New random keys, `<label>-admin-key-<hex>` ...; principals `<principal_prefix>admin` ..."""
        def key(role: str) -> str:
            return f"{label}-{role}-key-{secrets.token_hex(8)}"

        return cls(key("admin"), key("client"), key("other"),
                   (f"{principal_prefix}admin", f"{principal_prefix}client", f"{principal_prefix}other"))

    def configs(self) -> list[dict]:
        """The server's view of them (ServiceSettings.api_keys): sha256 hex digests (service.auth.hash_key)
        with scopes, never the keys."""
        return [{"name": name, "sha256": hashlib.sha256(key.encode()).hexdigest(), "scopes": [scope]}
                for name, key, scope in zip(self.names, (self.admin, self.client, self.other),
                                            ("admin", "localize", "localize"))]

    def settings_json(self) -> str:
        """STRM_API_KEYS for these keys."""
        return json.dumps(self.configs())

    @staticmethod
    def metadata(key: str) -> tuple[tuple[str, str], ...]:
        """gRPC call metadata carrying `key`."""
        return (("authorization", f"Bearer {key}"),)

    @staticmethod
    def headers(key: str) -> dict[str, str]:
        """HTTP headers carrying `key`."""
        return {"Authorization": f"Bearer {key}"}


def settings_env(settings: Mapping[str, Any] | None) -> dict[str, str]:
    """ServiceSettings field names and values as STRM_* variables: lists and dicts as JSON, booleans
    as true/false, paths and numbers as text."""
    out = {}
    for name, value in (settings or {}).items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, (list, tuple, dict)):
            text = json.dumps(value)
        elif isinstance(value, os.PathLike):
            text = os.fspath(value)
        else:
            text = str(value)
        out[f"STRM_{name.upper()}"] = text
    return out


def serve_command() -> list[str]:
    """The child LiveServer runs unless told otherwise: this module's main() in this interpreter."""
    return [sys.executable, "-m", "service.testing"]


class LiveServer:
    """The service in a child process on 127.0.0.1, on ports it picks itself.

    workdir holds its port file (`<name>-<id>.ports.json`) and its log (`<name>.log`, appended);
    registry_root defaults to workdir/registry. keys: a LiveKeys (fresh ones unless given), put into
    STRM_API_KEYS. A context manager: `with LiveServer(...) as srv` starts it and waits until it is
    ready, and stops it on the way out."""

    def __init__(self, workdir: str | os.PathLike, registry_root: str | os.PathLike | None = None, *,
                 settings: Mapping[str, Any] | None = None, env: Mapping[str, str] | None = None,
                 keys: LiveKeys | None = None, name: str = "srv", command: Sequence[str] | None = None,
                 cwd: str | os.PathLike | None = None):
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.registry_root = Path(registry_root) if registry_root is not None else self.workdir / "registry"
        self.keys = keys or LiveKeys.fresh()
        self.name = name
        self.port_file = self.workdir / f"{name}-{uuid.uuid4().hex[:6]}.ports.json"
        self.log_path = self.workdir / f"{name}.log"
        self.command = list(command) if command is not None else serve_command()
        self.cwd = Path(cwd) if cwd is not None else PACKAGE_ROOT
        self.env = {
            **os.environ,
            "STRM_HOST": "127.0.0.1",
            "STRM_REST_PORT": "0",
            "STRM_GRPC_PORT": "0",
            "STRM_REGISTRY_ROOT": str(self.registry_root),
            "STRM_API_KEYS": self.keys.settings_json(),
            "STRM_SHUTDOWN_GRACE_S": SHUTDOWN_GRACE_S,
            **settings_env(settings),
            **(env or {}),
        }
        self.proc: subprocess.Popen | None = None
        self.ports: dict = {}
        self.report: dict | None = None  # the exit report, once stop() has read it
        self._log: BinaryIO | None = None

    # ------------------------------------------------------------------------- lifecycle

    def start(self, timeout: float = 60.0, wait: bool = True) -> LiveServer:
        """Start the child and (unless wait=False) wait until it is ready: see wait_ready()."""
        if self.proc is not None and self.running:
            raise RuntimeError(f"{self.name} is already running (pid {self.proc.pid})")
        self.port_file.unlink(missing_ok=True)
        self.ports, self.report = {}, None
        self._close_log()
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen([*self.command, "--port-file", str(self.port_file)], cwd=self.cwd, env=self.env,
                                     stdout=self._log, stderr=subprocess.STDOUT)
        if wait:
            self.wait_ready(timeout)
        return self

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Until the port file names the ports and /readyz answers 200. RuntimeError (with the log's
        tail) if the child exits first, TimeoutError if `timeout` seconds pass."""
        if self.proc is None:
            raise RuntimeError(f"{self.name} was never started")
        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.proc.returncode}:\n{self.log()}")
            if not self.ports and self.port_file.exists():
                self.ports = json.loads(self.port_file.read_text())
            if self.ports and _ready(f"{self.rest}/readyz"):
                return
            if time.monotonic() > deadline:
                what = "was not ready" if self.ports else "did not listen"
                raise TimeoutError(f"{self.name} {what} in {timeout:.0f} s:\n{self.log()}")
            time.sleep(0.02)

    def stop(self, timeout: float = 20.0, *, raise_on_timeout: bool = True) -> dict:
        """SIGTERM, wait, and return the exit report from the port file ({} if there is none). A child
        still running after `timeout` seconds is killed, and then TimeoutExpired raised unless
        raise_on_timeout=False. Stopping a stopped server returns its report again."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                self._close_log()
                if raise_on_timeout:
                    raise
        self._close_log()
        try:
            self.report = json.loads(self.port_file.read_text())
        except (OSError, ValueError):
            self.report = {}
        return self.report

    def kill(self) -> None:
        """SIGKILL: a crash, no drain and no exit report."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._close_log()

    def __enter__(self) -> LiveServer:
        if not self.running:
            self.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.stop(raise_on_timeout=exc_type is None)

    # ------------------------------------------------------------------------- where it is

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def rest(self) -> str:
        """The REST base URL, http://127.0.0.1:<port>."""
        return f"http://127.0.0.1:{self.ports['rest']}"

    @property
    def grpc_target(self) -> str:
        """The gRPC target, 127.0.0.1:<port>."""
        return f"127.0.0.1:{self.ports['grpc']}"

    grpc = grpc_target  # the demo's name for it

    @property
    def admin_key(self) -> str:
        return self.keys.admin

    @property
    def client_key(self) -> str:
        return self.keys.client

    def log(self, limit: int = 6000) -> str:
        """The last `limit` characters of the child's log."""
        try:
            return self.log_path.read_text(errors="replace")[-limit:]
        except OSError:
            return ""

    def _close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


_NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback: never through $http_proxy


def _ready(url: str) -> bool:
    try:
        with _NO_PROXY.open(url, timeout=2) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def main(argv: list[str] | None = None) -> int:
    """What LiveServer runs: the service on the STRM_* settings (plus an optional settings file),
    writing {rest, grpc, pid} to --port-file once listening and its exit report there at the end."""
    parser = argparse.ArgumentParser(prog="python -m service.testing", description=main.__doc__)
    parser.add_argument("--config", help="TOML or JSON settings file (also STRM_CONFIG_FILE)")
    parser.add_argument("--port-file", help="write {rest, grpc, pid} as JSON here once listening")
    args = parser.parse_args(argv)
    from service.server import run
    from service.settings import load_settings

    return run(load_settings(args.config), port_file=args.port_file)


if __name__ == "__main__":
    sys.exit(main())
