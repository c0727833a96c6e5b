"""Unit tests of service/settings.py: STRM_* variables over the config file, and their defaults."""

from __future__ import annotations

import pytest

from service.auth import hash_key
from service.settings import ApiKeyConfig, ServiceSettings, load_settings


def test_settings_from_env_and_file(tmp_path, monkeypatch):
    cfg = tmp_path / "service.toml"
    cfg.write_text('grpc_port = 6000\nmax_batch = 7\n[[api_keys]]\nname = "f"\nsha256 = "{}"\nscopes = ["admin"]\n'
                   .format(hash_key("k")))
    monkeypatch.setenv("STRM_MAX_BATCH", "9")
    monkeypatch.setenv("STRM_SESSION_BACKEND", "redis")
    s = load_settings(cfg)
    assert (s.grpc_port, s.max_batch, s.session_backend) == (6000, 9, "redis")  # env wins over the file
    assert s.api_keys[0].scopes == ["admin"]
    monkeypatch.setenv("STRM_CONFIG_FILE", str(cfg))
    assert ServiceSettings().grpc_port == 6000
    with pytest.raises(ValueError):
        ServiceSettings(max_batch=0)
    with pytest.raises(ValueError):
        ApiKeyConfig(sha256="not-a-digest")


def test_inference_workers_default_to_one_per_usable_core(monkeypatch):
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert ServiceSettings().inference_workers == 3  # the process's cores, not the machine's
    monkeypatch.setenv("STRM_INFERENCE_WORKERS", "1")
    assert ServiceSettings().inference_workers == 1
    with pytest.raises(ValueError):
        ServiceSettings(inference_workers=-1)
