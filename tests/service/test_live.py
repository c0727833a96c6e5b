"""service.testing: the live-server helper of the tests, the demo and bench/, on its own entry point
(`python -m service.testing`; the suite's other servers run `strm serve`)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from service.testing import LiveKeys, LiveServer, settings_env

pytestmark = pytest.mark.e2e  # live servers


def test_settings_become_strm_variables():
    assert settings_env({"max_sessions": 8, "allow_anonymous": False, "warm_models": ["west@1"],
                         "registry_root": Path("/srv/reg"), "shutdown_grace_s": 1.5}) == {
        "STRM_MAX_SESSIONS": "8", "STRM_ALLOW_ANONYMOUS": "false", "STRM_WARM_MODELS": '["west@1"]',
        "STRM_REGISTRY_ROOT": "/srv/reg", "STRM_SHUTDOWN_GRACE_S": "1.5"}


def test_a_live_server_answers_its_keys_and_stops_with_a_clean_report(tmp_path):
    keys = LiveKeys.fresh("t", principal_prefix="t-")
    srv = LiveServer(tmp_path, keys=keys, settings={"max_sessions": 8}, env={"STRM_SHUTDOWN_GRACE_S": "1"})
    assert srv.registry_root == tmp_path / "registry"
    assert (srv.env["STRM_MAX_SESSIONS"], srv.env["STRM_SHUTDOWN_GRACE_S"]) == ("8", "1")  # env wins over defaults
    assert [k["name"] for k in keys.configs()] == ["t-admin", "t-client", "t-other"]
    with srv:
        assert srv.running and srv.grpc == srv.grpc_target == f"127.0.0.1:{srv.ports['grpc']}"
        assert httpx.get(f"{srv.rest}/v1/models", headers=LiveKeys.headers(keys.admin)).status_code == 200
        assert httpx.get(f"{srv.rest}/v1/models", headers=LiveKeys.headers(keys.other)).status_code == 200
        assert httpx.get(f"{srv.rest}/v1/models").status_code == 401
        assert httpx.post(f"{srv.rest}/v1/models", headers=LiveKeys.headers(keys.client),
                          files={"bundle": ("b.tar.gz", b"x", "application/gzip")}).status_code == 403
        with pytest.raises(RuntimeError, match="already running"):
            srv.start()
    assert not srv.running and srv.proc.returncode == 0
    assert srv.report["stopped"] and srv.report["torch_imported"] is False, srv.report
    assert srv.stop() == srv.report  # stopping again: the same report


def test_a_server_that_cannot_start_says_why(tmp_path):
    srv = LiveServer(tmp_path, settings={"max_sessions": 0})
    with pytest.raises(RuntimeError, match="exited with") as err:
        srv.start(timeout=60)
    assert "max_sessions" in str(err.value)  # the log's tail names the setting
    assert srv.stop() == {}  # no port file: no report
