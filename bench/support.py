"""What the benchmarks share: a real server (service.testing), its keys, and frames as the wire carries them.

Not the test suite's helpers: bench runs from a checkout without importing tests/.
"""

from __future__ import annotations

import sys
from pathlib import Path

from google.protobuf import timestamp_pb2

from service.testing import LiveKeys, LiveServer
from strm.bundle.testing import drive_frames, jpeg, pack_bundle  # noqa: F401  (re-exported)
from strm.export.testing import make_tiny_bundle
from strm_protos import localizer_pb2 as lpb

REPO = Path(__file__).resolve().parents[1]
KEYS = LiveKeys.fresh("bench")
CLIENT = KEYS.metadata(KEYS.client)
WEST = (48.00, 11.00, 48.02, 11.02)


class Server(LiveServer):
    """A real `strm serve` with the benchmark's keys; one OpenMP thread unless `env` says otherwise
    (the published figures were measured so)."""

    def __init__(self, workdir: Path, registry_root: Path, env: dict | None = None, name: str = "bench"):
        super().__init__(workdir, registry_root, env={"OMP_NUM_THREADS": "1", **(env or {})}, keys=KEYS, name=name,
                         command=[sys.executable, "-m", "strm_cli", "serve"], cwd=REPO)


def frame_msg(data: bytes, t: float, seq: int, **kw) -> lpb.Frame:
    sec = int(t)
    return lpb.Frame(data=data, capture_time=timestamp_pb2.Timestamp(seconds=sec, nanos=int(round((t - sec) * 1e9))),
                     sequence=seq, **kw)


NORM = (47.99, 10.99, 48.03, 11.05)


def rss_bytes(pid: int) -> int:
    """A process's resident set size, from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


def bench_model(kind: str, work: Path):
    """The bundle a service benchmark serves: the paper-size STRM ("paper", cached by bench/suite.py) or the
    test suite's tiny one ("tiny") -> (bundle, its name, a prior inside it, seconds between frames, (h, w))."""
    if kind == "paper":
        import suite

        _, bundle = suite.paper_model_and_bundle()
        return bundle, "sf", (37.76, -122.44), 10.0, (128, 128)
    bundle = make_tiny_bundle(work / "tiny", name="west", norm_bbox=NORM, region_bbox=WEST, frame_interval_s=1.0,
                              seq_len=4)
    return bundle, "west", (48.01, 11.01), 1.0, (48, 64)


def serving(work: Path, bundle: Path, name: str, env: dict | None = None, label: str = "bench") -> Server:
    """A started `strm serve` over a fresh registry in `work` holding `bundle`, warmed before it turns ready."""
    import json

    from model_registry import Registry

    reg = Registry(work / "registry")
    reg.upload(bundle)
    reg.close()
    return Server(work, work / "registry", env={"STRM_WARM_MODELS": json.dumps([name]), **(env or {})},
                  name=label).start(timeout=240)
