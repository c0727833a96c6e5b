"""Service configuration: pydantic-settings from `STRM_*` environment variables and an optional file.

    STRM_GRPC_PORT=50051 STRM_SESSION_BACKEND=redis STRM_REDIS_URL=redis://host:6379/0 strm serve
    strm serve --config service.toml        # or STRM_CONFIG_FILE=service.toml (TOML or JSON)

Environment variables win over the file. Nested values (lists, API keys) are JSON in env vars:
    STRM_API_KEYS='[{"name": "fleet", "sha256": "<hex>", "scopes": ["localize"]}]'
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from model_registry import DEFAULT_REGISTRY_ROOT
from model_registry.validate import UploadLimits

_UPLOAD = UploadLimits()  # the upload gate's defaults: defined there once, configured here

Scope = Literal["localize", "admin"]


def _localize_only() -> list[Scope]:
    return ["localize"]


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask, as a container's cpuset sets it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class ApiKeyConfig(BaseModel):
    """A key is configured by its sha256 hex digest only; the key itself is never stored."""

    name: str = Field("key", description="the principal: sessions belong to it; keys sharing a name (rotation) are one")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    scopes: list[Scope] = Field(default_factory=_localize_only)


class _FileSource(PydanticBaseSettingsSource):
    """Values from a TOML or JSON file named by STRM_CONFIG_FILE (or ServiceSettings(_config_file=...))."""

    def __init__(self, settings_cls, path: str | None):
        super().__init__(settings_cls)
        self.path = path

    def get_field_value(self, field, field_name):  # pragma: no cover - __call__ does the work
        return None, field_name, False

    def __call__(self) -> dict[str, Any]:
        if not self.path:
            return {}
        path = Path(self.path)
        raw = path.read_bytes()
        if path.suffix.lower() == ".json":
            data = json.loads(raw)
        else:
            import tomllib

            data = tomllib.loads(raw.decode())
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a table of settings")
        return data


class ServiceSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STRM_", extra="forbid", validate_default=True)

    # -- listeners
    host: str = "0.0.0.0"
    rest_port: int = Field(8080, ge=0, le=65535)
    grpc_port: int = Field(50051, ge=0, le=65535)
    shutdown_grace_s: float = Field(10.0, ge=0)

    # -- registry (model_registry.Registry)
    registry_root: Path = DEFAULT_REGISTRY_ROOT
    registry_catalog: Literal["sqlite", "redis"] = "sqlite"
    registry_redis_url: str | None = None
    model_cache_bytes: int = Field(2 << 30, gt=0)
    warm_models: list[str] = Field(default_factory=list, description="refs loaded before the server turns ready")

    # -- model uploads (model_registry.UploadLimits; max_upload_bytes is under limits) and listings
    max_unpacked_bytes: int = Field(_UPLOAD.max_unpacked_bytes, gt=0, description="a bundle's files together, unpacked")
    max_bundle_file_bytes: int = Field(_UPLOAD.max_file_bytes, gt=0, description="any one file of a bundle, unpacked")
    max_graph_bytes: int = Field(_UPLOAD.max_graph_bytes, gt=0,
                                 description="one ONNX graph; validating it holds about twice this in memory")
    max_archive_members: int = Field(_UPLOAD.max_members, gt=0, description="members of an uploaded archive")
    max_manifest_bytes: int = Field(_UPLOAD.max_manifest_bytes, gt=0,
                                    description="manifest.json; it is stored in the catalog and sent in listings")
    max_manifest_depth: int = Field(_UPLOAD.max_manifest_depth, gt=0, description="nesting of manifest.json")
    max_graph_run_s: float = Field(_UPLOAD.max_graph_run_s, gt=0, allow_inf_nan=False,
                                   description="an upload's test inference of one graph (batch 1, a full window) "
                                               "must end within this; a graph that costs more is refused")
    models_page_size: int = Field(50, gt=0, description="models per ListModels page when the request names none")
    models_page_max: int = Field(500, gt=0, description="the most models per page; a larger page_size is cut to this")
    models_page_bytes: int = Field(1 << 20, gt=0,
                                   description="a page ends before its manifests pass this (at least one model a page)")

    # -- sessions
    session_backend: Literal["memory", "redis"] = "memory"
    redis_url: str = "redis://127.0.0.1:6379/0"
    redis_prefix: str = "strm:"
    session_idle_ttl_s: float = Field(600.0, gt=0)
    max_sessions: int = Field(10_000, gt=0)
    session_lease_ttl_s: float = Field(10.0, gt=0, description="ownership lease of a session held by a stream")
    session_lease_wait_s: float | None = Field(None, ge=0, description="how long a resume waits for a lease; default lease ttl + 1 s")
    max_sessions_per_principal: int | None = Field(
        None, gt=0, description="open sessions one API key (principal) may hold; default a tenth of max_sessions "
                                "(at least 1), so that neither one key nor two can take every slot")
    admin_reserved_sessions: int | None = Field(
        None, ge=0, description="sessions only a key with the admin scope may open once the rest are taken; default "
                                "1 % of max_sessions (at least 1)")
    session_replay_answers: int = Field(
        32, ge=0, description="answers a session keeps by client sequence number, so a frame resent after a failover "
                              "gets its stored answer (exactly once); keep it >= stream_max_inflight; 0 = off")

    # -- routing and handoff
    handoff_margin_m: float = Field(25.0, ge=0, description="a fix must be this far outside the region to count")
    handoff_confirm_fixes: int = Field(3, ge=1, description="consecutive outside fixes before a handoff")
    handoff_frames: int | None = Field(None, ge=0, description="recent frames kept for re-encoding; default seq_len")
    handoff_frame_px: int = Field(64, ge=8, le=1024, description="longer side of the kept (downscaled) frames")
    handoff_keep_within_m: float | None = Field(
        2000.0, gt=0, description="frames for a handoff are kept only while another model's region lies within this "
                                  "distance of the session's fix (None: always): a session far from any other region, "
                                  "or pinned, stores only its buffer")

    # -- inference
    max_batch: int = Field(32, ge=1)
    max_wait_ms: float = Field(2.0, ge=0)
    shared_max_batch: int = Field(
        4, ge=1, description="while more than one API key streams on an inference worker, a batch holds one key's "
                             "frames only, at most this many, taken without waiting: another key's frame then waits "
                             "behind this much work at most")
    # A worker thread per core, each running its own batches with one onnxruntime thread: sessions are
    # spread over the workers, and onnxruntime releases the GIL, so the cores run batches side by side.
    # On the 2-core box two workers gave 64 streams over gRPC 1191 frames/s against 838 for one; one
    # worker with two intra-op threads gave 745, its thread barriers losing to the event loop for the
    # cores (bench/results/NOTES.md, 2026-12-21).
    inference_workers: int = Field(0, ge=0, description="inference worker threads; 0 = one per core this process may use")
    inference_threads: int = Field(1, ge=0, description="onnxruntime intra-op threads per model; 0 = one per core")
    build_ahead: bool = Field(True, description="an idle worker builds its slots-mode streams' next prefix one token "
                                                "at a time, so that a grid crossing costs one step call (service.ahead)")
    queue_max_frames: int = Field(512, ge=1)
    # Frames are decoded before the queue (service.decoding), so that one key's costly images never sit in
    # front of another key's frames in a batch.
    decode_workers: int = Field(0, ge=0, description="image decoding threads; 0 = one per core this process may use")
    decodes_per_principal: int = Field(1, ge=1, description="frames of one API key decoded at once")
    decode_nice: int = Field(5, ge=0, le=19, description="how much lower than the inference workers the decoding "
                                                         "threads are scheduled (Linux: each thread's nice value)")
    decoded_bytes_per_principal: int = Field(
        256 << 20, gt=0, description="decoded frames (width x height x 3 bytes) one API key may hold in the pipeline; "
                                     "its further frames wait to be decoded")
    max_decoded_bytes: int = Field(1 << 30, gt=0, description="decoded frames all keys together may hold in the pipeline")
    stream_max_inflight: int = Field(8, ge=1, description="frames of one stream in the pipeline at once")
    max_inflight_per_principal: int | None = Field(
        None, gt=0, description="frames of one API key (all its streams and requests) queued or processing at once; "
                                "default half of queue_max_frames, at least max_frames_per_request")
    shared_inflight_per_principal: int | None = Field(
        None, gt=0, description="while more than one API key streams, the frames one key's streams may have in "
                                "flight; default one less than the inference workers, at least one: a worker is left "
                                "for the other keys' frames, which go to an idle worker when theirs is busy")
    shared_duty: float = Field(
        0.5, gt=0, le=1, allow_inf_nan=False,
        description="while another API key streams that does not wait for slots itself, the share of the time a key "
                    "whose streams wait for a slot may keep each of its slots busy: a slot its frame leaves rests for "
                    "that frame's time in flight x (1 / shared_duty - 1), which leaves the cores headroom for the other "
                    "keys' frames; 1: no rest")
    frame_deadline_ms: float = Field(5000.0, gt=0)
    inference_timeout_ms: float = Field(
        2000.0, gt=0, allow_inf_nan=False,
        description="one graph call (a batch through one model's encoder, head or decoder) past this is stopped and "
                    "its frames answered DEADLINE_EXCEEDED, so that the worker goes on with the next batch")
    retry_after_s: float = Field(1.0, gt=0)

    # -- limits
    max_message_bytes: int = Field(16 << 20, gt=0)
    max_frame_bytes: int = Field(8 << 20, gt=0)
    max_image_width: int = Field(4096, gt=0)
    max_image_height: int = Field(4096, gt=0)
    max_image_pixels: int = Field(4096 * 3072, gt=0)
    max_frames_per_request: int = Field(256, gt=0)
    max_request_pixels: int = Field(128 << 20, gt=0, description="decoded pixels one request may ask for: the sum "
                                    "of width x height over its frames, read from their headers before decoding")
    max_video_bytes: int = Field(64 << 20, gt=0, description="the largest /v1/localize:video upload")
    max_video_frames: int = Field(3600, gt=0, description="frames one video upload may keep")
    max_video_decoded_pixels: int = Field(2 << 30, gt=0, description="pixels one video upload may make the server "
                                          "decode, sampled frames or not")
    max_upload_bytes: int = Field(_UPLOAD.max_upload_bytes, gt=0, description="an uploaded bundle archive as sent")

    # -- slow clients (deploy/envoy.yaml and docs/security.md: what the proxy enforces in front of these)
    http_header_timeout_s: float = Field(10.0, gt=0, description="a REST connection must finish its request "
                                         "line and headers this long after it opens or starts a request")
    http_keepalive_timeout_s: float = Field(5.0, gt=0, description="an idle REST keep-alive connection is closed")
    grpc_keepalive_time_s: float = Field(60.0, gt=0, description="the server pings an idle gRPC connection")
    grpc_keepalive_timeout_s: float = Field(20.0, gt=0, description="and closes it when the ping is not answered")
    grpc_max_connection_idle_s: float = Field(300.0, gt=0, description="a gRPC connection with no call is closed")
    grpc_handshake_timeout_s: float = Field(10.0, gt=0, description="a gRPC connection must finish its handshake")

    # -- security
    api_keys: list[ApiKeyConfig] = Field(default_factory=list)
    allow_anonymous: bool = Field(False, description="no keys needed (development only)")

    @field_validator("decode_workers")
    @classmethod
    def _decode_workers(cls, value: int) -> int:
        return value or usable_cores()

    @field_validator("inference_workers")
    @classmethod
    def _workers(cls, value: int) -> int:
        return value or usable_cores()

    @field_validator("redis_prefix")
    @classmethod
    def _prefix(cls, value: str) -> str:
        if not value or any(c.isspace() for c in value):
            raise ValueError("redis_prefix must be non-empty without whitespace")
        return value

    @model_validator(mode="after")
    def _replay_covers_the_pipeline(self) -> ServiceSettings:
        # Frames processed but unanswered at a failover are at most stream_max_inflight per stream.
        if 0 < self.session_replay_answers < self.stream_max_inflight:
            raise ValueError(f"session_replay_answers ({self.session_replay_answers}) must be 0 (off) or at least "
                             f"stream_max_inflight ({self.stream_max_inflight})")
        return self

    @property
    def sessions_per_principal(self) -> int:
        if self.max_sessions_per_principal is not None:
            return self.max_sessions_per_principal
        return max(1, self.max_sessions // 10)

    def session_limit_for(self, scopes) -> int:
        """How many sessions there may be once a key with these scopes opens one: all of max_sessions for
        an admin, less the admin's reserve for every other key."""
        if "admin" in scopes:
            return self.max_sessions
        reserve = self.admin_reserved_sessions if self.admin_reserved_sessions is not None else max(1, self.max_sessions // 100)
        return max(1, self.max_sessions - reserve)

    @property
    def shared_inflight_per_principal_limit(self) -> int:
        if self.shared_inflight_per_principal is not None:
            return self.shared_inflight_per_principal
        return max(1, self.inference_workers - 1)

    @property
    def inflight_per_principal(self) -> int:
        if self.max_inflight_per_principal is not None:
            return self.max_inflight_per_principal
        return max(self.queue_max_frames // 2, self.max_frames_per_request)  # one whole request always fits

    @property
    def upload_limits(self) -> UploadLimits:
        return UploadLimits(
            max_upload_bytes=self.max_upload_bytes, max_unpacked_bytes=self.max_unpacked_bytes,
            max_file_bytes=self.max_bundle_file_bytes, max_graph_bytes=self.max_graph_bytes,
            max_members=self.max_archive_members, max_manifest_bytes=self.max_manifest_bytes,
            max_manifest_depth=self.max_manifest_depth, max_graph_run_s=self.max_graph_run_s,
        )

    @property
    def lease_wait_s(self) -> float:
        return self.session_lease_wait_s if self.session_lease_wait_s is not None else self.session_lease_ttl_s + 1.0

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings, file_secret_settings):
        path = os.environ.get("STRM_CONFIG_FILE") or _CONFIG_FILE.get("path")
        return (init_settings, env_settings, _FileSource(settings_cls, path))


_CONFIG_FILE: dict[str, str | None] = {}


def load_settings(config_file: str | os.PathLike | None = None, **overrides) -> ServiceSettings:
    """Settings from overrides > env > file."""
    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    _CONFIG_FILE["path"] = str(config_file) if config_file else None
    try:
        return ServiceSettings(**overrides)
    except SettingsError as exc:  # a value that is not even JSON: say which variable and what it must be
        field = str(exc).partition('field "')[2].partition('"')[0]
        env = f"STRM_{field.upper()}" if field else "a STRM_* variable"
        raise ValueError(f"{env} is not valid JSON{KEYS_HELP if field == 'api_keys' else ''}") from None
    except ValidationError as exc:
        reasons = "; ".join(f"STRM_{str(e['loc'][0]).upper()} ({e['loc'][0]}): {e['msg']}" if e["loc"] else e["msg"]
                            for e in exc.errors())
        raise ValueError(f"invalid settings: {reasons}") from None
    finally:
        _CONFIG_FILE.clear()


KEYS_HELP = (": it must be a JSON list of {\"name\": ..., \"sha256\": ..., \"scopes\": [\"localize\" | \"admin\"]}; "
             "`python -m service.auth new` prints a fresh key and its sha256")
