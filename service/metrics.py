"""Prometheus metrics (prometheus-client), one CollectorRegistry per service instance."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

_LATENCY_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)


class _RegistryCollector:
    """Model loads / evictions / hits read from the model registry's stats() at scrape time."""

    def __init__(self, stats: Callable[[], object]):
        self._stats = stats

    def collect(self):
        try:
            stats = self._stats()
        except Exception:
            stats = None
        values = _flatten(stats)
        for key, help_ in (("loads", "models loaded into the cache"), ("evictions", "models evicted from the cache"),
                           ("hits", "cache hits")):
            metric = CounterMetricFamily(f"strm_model_{key}", help_)
            metric.add_metric([], float(values.get(key, 0)))
            yield metric
        gauge = GaugeMetricFamily("strm_models_loaded", "models held in the cache")
        gauge.add_metric([], float(values.get("models", values.get("loaded", 0))))
        yield gauge
        gauge = GaugeMetricFamily("strm_model_cache_bytes", "bytes held by the loaded-model cache")
        gauge.add_metric([], float(values.get("bytes", values.get("cache_bytes", 0))))
        yield gauge


def _flatten(stats) -> dict:
    """Accept a dict, a NamedTuple/dataclass, or a nested {'cache': {...}} shape."""
    if stats is None:
        return {}
    if hasattr(stats, "_asdict"):
        stats = stats._asdict()
    elif hasattr(stats, "__dataclass_fields__"):
        stats = {k: getattr(stats, k) for k in stats.__dataclass_fields__}
    elif not isinstance(stats, dict):
        stats = {k: v for k, v in vars(stats).items() if not k.startswith("_")} if hasattr(stats, "__dict__") else {}
    flat: dict = {}
    for key, value in stats.items():
        if isinstance(value, (int, float)):
            flat.setdefault(key, value)
        else:
            for k, v in _flatten(value).items():
                flat.setdefault(k, v)
    return flat


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("strm_requests", "API requests", ["api", "method", "code"], registry=r)
        self.frames = Counter("strm_frames", "frames answered, per model and status", ["model", "code"], registry=r)
        self.frame_latency = Histogram("strm_frame_latency_seconds", "server latency of one frame, per model",
                                       ["model"], buckets=_LATENCY_BUCKETS, registry=r)
        self.active_sessions = Gauge("strm_active_sessions", "sessions attached to a stream on this replica", registry=r)
        self.batch_size = Histogram("strm_batch_size", "frames per micro-batch", buckets=_BATCH_BUCKETS, registry=r)
        self.queue_depth = Gauge("strm_queue_depth", "frames waiting for the inference workers", registry=r)
        self.at_capacity = Gauge("strm_at_capacity", "1 while the inference queue is full or turned frames away "
                                 "for lack of room within retry_after_s (RESOURCE_EXHAUSTED / 503)", registry=r)
        self.refused_frames = Counter("strm_refused_frames", "frames refused before queueing: queue_full, or "
                                      "principal_quota (one API key over max_inflight_per_principal)", ["reason"], registry=r)
        self.paced_seconds = Counter("strm_paced_seconds", "seconds the stream slots of a key whose streams wait for a "
                                     "slot rested while a key that does not wait streamed (shared_duty)", registry=r)
        self.queue_capacity = Gauge("strm_queue_capacity", "frames the inference queue holds at most", registry=r)
        self.handoffs = Counter("strm_handoffs", "sessions handed to another model", ["from_model", "to_model"], registry=r)
        self.gmp = Counter("strm_gmp_images", "GMP images returned, per model", ["model"], registry=r)
        self.session_bytes = Histogram("strm_session_state_bytes", "serialised session state size at save",
                                       buckets=(1e3, 1e4, 5e4, 1e5, 2.5e5, 5e5, 1e6, 2e6, 4e6), registry=r)

    def watch_registry(self, stats: Callable[[], object]) -> None:
        self.registry.register(_RegistryCollector(stats))

    def render(self) -> bytes:
        return generate_latest(self.registry)
