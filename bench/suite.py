"""`make bench`: every figure of BENCHMARKS.md, measured in one run on this machine.

    .venv/bin/python bench/suite.py [--quick] [--only streaming,peer,...] [--out bench/results]

Sections (each writes bench/results/<section>.json with the machine and the date):
  machine    CPU, cores, load, library versions
  gemm       fp32 GEMM GFLOP/s with numpy and onnxruntime, 1 thread and all cores: the machine's limit
  flops      FLOPs per streamed frame, counted from the paper-size bundle's ONNX graphs (bench/flops.py)
  parts      per-frame cost of encoder / head / decoder, torch eager vs onnxruntime (bench/model_cpu.py)
  streaming  `strm serve` over gRPC loopback: 1 stream FPS and p50/p99, 1 / 8 / 64 concurrent streams,
             bytes per session, and 64 sessions straight into the core (bench/service_stream.py)
  peer       the naive peer on the same frames and weights: a TorchServe-style handler that decodes the
             frame, then recomputes the whole 24-frame window in torch eager for every frame
  registry   resolve latency at 100,000 regions (bench/registry.py), model cold load, upload validation
             of the paper-size bundle
  training   training samples/s on CPU (one sample = one 24-frame window)
  simulate   simulator frames/s (bench/simulate_speed.py), short drive
  tracker    not in the default run (minutes): the bundle as served with its tracker (bench/tracked.py), with
             and without it: 1 stream lock-step and 64 sessions in-process, 1 and 64 streams over gRPC, where
             the tracker's time goes, its state's bytes (`--only tracker`, `make bench-tracker`)
Then BENCHMARKS.md is written from the JSON files, with the ratios and targets.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

import service_stream as ss
from support import drive_frames, jpeg

RESULTS = REPO / "bench" / "results"
CACHE = REPO / "artifacts" / "bench-suite"
SEQ_LEN = ss.SEQ_LEN
SECTIONS = ("machine", "gemm", "flops", "parts", "streaming", "peer", "slots", "registry", "training", "simulate",
            "tracker")
# `tracker` takes minutes (64 tracked sessions, in-process and over gRPC): `--only tracker`, `make bench-tracker`.
DEFAULT_SECTIONS = tuple(name for name in SECTIONS if name != "tracker")
TARGET_PEER_GMP_OFF, TARGET_PEER_GMP_ON, TARGET_PEAK_FRACTION = 5.0, 2.0, 0.40


def now_iso() -> str:
    return dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat()


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        mem = f"{int(Path('/proc/meminfo').read_text().split()[1]) / 1e6:.0f} GB"
    except (OSError, ValueError, IndexError):
        pass
    import onnxruntime as ort

    versions = {"python": sys.version.split()[0], "numpy": np.__version__, "onnxruntime": ort.__version__}
    try:
        import torch

        versions["torch"] = torch.__version__
        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        gpu = None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"host": platform.node(), "cpu": cpu, "cores": cores, "memory": mem, "os": platform.platform(),
            "load_avg_at_start": list(os.getloadavg()), "gpu": gpu, "versions": versions}


def stamp(payload: dict, m: dict) -> dict:
    """A section's figures with where and when they were measured; the load average is the section's end's."""
    return {"machine": {k: m[k] for k in ("host", "cpu", "cores")}, "date": now_iso(),
            "load_avg": [round(x, 2) for x in os.getloadavg()], **payload}


# ----------------------------------------------------------------------------- the machine's limit


def gemm(quick: bool) -> dict:
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    n = 1024
    a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((n, n), dtype=np.float32)
    flop = 2.0 * n ** 3
    reps = 5 if quick else 12

    def best(fn):
        fn()
        return min(_timed(fn) for _ in range(reps))

    out = {"n": n, "numpy_all_threads_gflops": flop / best(lambda: a @ b) / 1e9}
    try:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1):
            out["numpy_1_thread_gflops"] = flop / best(lambda: a @ b) / 1e9
    except ImportError:
        pass
    graph = helper.make_graph([helper.make_node("MatMul", ["A", "B"], ["C"])], "gemm",
                              [helper.make_tensor_value_info("A", TensorProto.FLOAT, [n, n]),
                               helper.make_tensor_value_info("B", TensorProto.FLOAT, [n, n])],
                              [helper.make_tensor_value_info("C", TensorProto.FLOAT, [n, n])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 9)
    blob = model.SerializeToString()
    onnx.checker.check_model(model)
    for threads, key in ((1, "ort_1_thread_gflops"), (0, "ort_all_threads_gflops")):
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        sess = ort.InferenceSession(blob, so, providers=["CPUExecutionProvider"])
        out[key] = flop / best(lambda: sess.run(None, {"A": a, "B": b})) / 1e9
    out["peak_gflops"] = max(v for k, v in out.items() if k.endswith("all_threads_gflops"))
    out["peak_1_thread_gflops"] = max(v for k, v in out.items() if k.endswith("1_thread_gflops"))
    return out


def json_rows(rows: dict[str, dict]) -> dict[str, dict]:
    """The rows with NaN percentiles (none measured) as null: JSON has no NaN."""
    for r in rows.values():
        for k in ("p50", "p99"):
            if isinstance(r.get(k), float) and np.isnan(r[k]):
                r[k] = None
    return rows


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


# ----------------------------------------------------------------------------- model and bundle


EXPORT_REVISION = "7"  # bump when the exported graphs change for the same config (a cached bundle is re-exported)


def paper_model_and_bundle(window_mode: str = "sliding"):
    """The paper-size STRM (current STRMConfig defaults, seed 0) and its bundle, exported from that very
    model; cached per config, so a change of the defaults re-exports."""
    import hashlib

    import torch

    from strm.export.onnx_export import export_bundle
    from strm.models.model import STRM, STRMConfig

    cfg = STRMConfig(norm_bbox=ss.NORM, window_mode=window_mode)
    key = hashlib.sha256((cfg.to_json() + EXPORT_REVISION).encode()).hexdigest()[:12]
    cache = CACHE / f"paper-{key}"
    cache.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    model = STRM(cfg).eval()
    bundle = cache / "bundle"
    weights = cache / "weights.pt"
    if weights.exists() and (bundle / "manifest.json").exists():
        model.load_state_dict(torch.load(weights, weights_only=True))
    else:
        shutil.rmtree(bundle, ignore_errors=True)
        print(f"exporting a paper-size STRM ({model.num_parameters() / 1e6:.1f} M parameters)", flush=True)
        export_bundle(model, bundle, name="sf", version=1)
        torch.save(model.state_dict(), weights)
    return model, bundle


def bundle_bytes(bundle: Path) -> int:
    return sum(f.stat().st_size for f in bundle.iterdir())


def parts(model, bundle: Path, quick: bool) -> dict:
    """bench/model_cpu.py's per-part rows; torch at 1 thread like the onnxruntime sessions (on a shared
    2-core box torch's 2-thread pool stalls: see the peer's all_runs)."""
    import torch

    import model_cpu
    from strm.runtime import Runtime

    torch.set_num_threads(1)
    return {"rows": model_cpu.part_timings(model, Runtime(bundle, intra_op_threads=1), 5 if quick else 15),
            "torch_threads": 1, "onnxruntime_threads": 1}


# ----------------------------------------------------------------------------- streaming (ours)


def streaming(bundle: Path, frames: list[bytes], quick: bool) -> dict:
    from service.settings import usable_cores
    from support import Server

    n = 100 if quick else 200
    per = SEQ_LEN + (8 if quick else 16)
    work = Path(tempfile.mkdtemp(prefix="strm-suite-"))
    rows: dict[str, dict] = {}
    try:
        ss.register(work / "registry", bundle)
        env = {"STRM_WARM_MODELS": json.dumps(["sf"]), "STRM_MAX_SESSIONS": "1000", "STRM_QUEUE_MAX_FRAMES": "4096",
               "STRM_STREAM_MAX_INFLIGHT": "16", "STRM_MAX_BATCH": "32", "STRM_MAX_WAIT_MS": "2"}
        srv = Server(work, work / "registry", env=env, name="suite").start(timeout=240)
        try:
            rows["1 stream, GMP off, lock-step"] = ss.single(srv, frames[:n], False, 1)
            rows["1 stream, GMP off, pipelined x8"] = ss.single(srv, frames[:n], False, 8)
            rows["1 stream, GMP every frame, pipelined x8"] = ss.single(srv, frames[:n], True, 8)
            for k in (1, 8, 64):
                before = ss.batch_stats(srv)
                r = ss.many(srv, frames, k, per, 1)
                after = ss.batch_stats(srv)
                r["batch"] = (after[0] - before[0]) / max(1.0, after[1] - before[1])
                rows[f"{k} concurrent streams, GMP off"] = r
                print(k, r, flush=True)
            state = ss.session_bytes(srv, frames)
        finally:
            report = srv.stop()
        assert report.get("torch_imported") is False, report
        core = ss.core_only(work / "registry", frames, 64, per, 32, 1, workers=0)
        core["batch"] = float(core["batch"])
        rows["64 sessions in-process (no transport), max_batch 32"] = core
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"rows": json_rows(rows), "session": {k: state[k] for k in ("state_bytes", "buffer_entries", "recent_frames", "frames")},
            "frames_per_single_run": n, "frames_per_stream_multi": per,
            "settings": f"max_batch 32, max_wait 2 ms, {usable_cores()} inference workers (one per core), 1 onnxruntime "
                        "thread each; client on the same host"}


# ----------------------------------------------------------------------------- slots vs sliding (issue 17)

CAMERA_FPS = 10.0  # frames 0.1 s apart against the 10 s interval: a slots-mode grid advances once per 100 frames


# The slots section's batch: 64 sessions in one batch (the step is cheap, so per-call overhead matters).
SLOTS_MAX_BATCH = 64


def slots(frames: list[bytes], quick: bool) -> dict:
    """The paper-size model as a sliding-window head and as a slots-mode head (the same sizes), on the
    same load: each stream first gets a full window (24 frames 10 s apart), then frames at CAMERA_FPS.
    In-process (the core alone: one inference worker, then one per core), over gRPC, the session's
    bytes, and where a slots-mode frame's time goes."""
    from service.settings import usable_cores
    from support import Server

    out: dict = {"camera_fps": CAMERA_FPS, "inference_workers": usable_cores()}
    per = SEQ_LEN + (40 if quick else 100)
    n = 150 if quick else 400
    for mode in ("sliding", "slots"):
        _, bundle = paper_model_and_bundle(mode)
        work = Path(tempfile.mkdtemp(prefix=f"strm-suite-{mode}-"))
        rows: dict[str, dict] = {}
        try:
            ss.register(work / "registry", bundle)
            # One worker: what a core does. Then the server's default, a worker per core.
            for label, workers in (("64 sessions in-process, 1 worker", 1), ("64 sessions in-process", 0)):
                core = ss.core_only(work / "registry", frames, 64, per, SLOTS_MAX_BATCH, 1, fps=CAMERA_FPS, workers=workers)
                rows[label] = {**core, "batch": float(core["batch"]), "ms_per_frame": 1000.0 / core["fps"]}
            env = {"STRM_WARM_MODELS": json.dumps(["sf"]), "STRM_MAX_SESSIONS": "1000", "STRM_QUEUE_MAX_FRAMES": "4096",
                   "STRM_STREAM_MAX_INFLIGHT": "16", "STRM_MAX_BATCH": str(SLOTS_MAX_BATCH), "STRM_MAX_WAIT_MS": "2"}
            srv = Server(work, work / "registry", env=env, name=f"suite-{mode}").start(timeout=240)
            try:
                rows["1 stream, lock-step"] = ss.single(srv, (frames * 4)[:n], False, 1, fps=CAMERA_FPS)
                rows["64 concurrent streams"] = ss.many(srv, frames * 2, 64, per, 1, fps=CAMERA_FPS)
                state = ss.session_bytes(srv, frames)
            finally:
                report = srv.stop()
            assert report.get("torch_imported") is False, report
            print(mode, {k: round(v["fps"], 1) for k, v in rows.items()}, state["state_bytes"], flush=True)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        out[mode] = {"rows": json_rows(rows), "state_bytes": state["state_bytes"], "buffer_entries": state["buffer_entries"],
                     "recent_frames": state["recent_frames"]}
    out["breakdown"] = slot_breakdown(frames, quick)
    out["latent_map"] = latent_map_scaling(quick)
    return out


def slot_breakdown(frames: list[bytes], quick: bool) -> dict:
    """Per frame of a slots-mode stream at 64 sessions, ms: JPEG decode, the encoder and the step (batch 64,
    as served), the prefix (one per session per interval: 1/100 of a call at CAMERA_FPS)."""
    from service import images
    from strm.runtime import Runtime

    _, bundle = paper_model_and_bundle("slots")
    rt = Runtime(bundle, intra_op_threads=1)
    reps = 3 if quick else 8
    rgb = [images.decode(f, images.probe(f, None, images.Limits())) for f in frames[:SLOTS_MAX_BATCH]]
    pixels = rt.preprocess(rgb)
    mu = rt.encode(pixels)  # (64, D)
    slots_mu = np.repeat(mu[:, None], SEQ_LEN - 1, axis=1)
    offsets = np.zeros((len(mu), SEQ_LEN - 1), np.float32)
    cache = rt.prefix(slots_mu, offsets)
    n = len(mu)

    def per_frame(fn, frames_per_call: int) -> float:
        fn()
        return min(_timed(fn) for _ in range(reps)) / frames_per_call * 1000.0

    out = {
        "batch": n,
        "jpeg_decode": per_frame(lambda: [images.decode(f, images.probe(f, None, images.Limits())) for f in frames[:n]], n),
        "preprocess": per_frame(lambda: rt.preprocess(rgb), n),
        "encoder": per_frame(lambda: rt.encode(pixels), n),
        "step": per_frame(lambda: rt.step(mu, np.zeros(n, np.float32), cache), n),
        "prefix_call": per_frame(lambda: rt.prefix(slots_mu, offsets), n),
        "sliding_head": per_frame(lambda: rt.head(np.concatenate([slots_mu, mu[:, None]], 1)[:32],
                                                  np.zeros((32, SEQ_LEN), np.float32)), 32),
    }
    out["prefix_amortised"] = out["prefix_call"] / (CAMERA_FPS * 10.0)
    # A lone stream's frames run at batch one, and its grid crossing is the slowest of them: a prefix over
    # every slot, or (built ahead in the worker's idle time, service/ahead.py) one step call for the new slot.
    mu1, zero1 = mu[:1].copy(), np.zeros(1, np.float32)
    cache1, ahead1 = np.ascontiguousarray(cache[:, :1]), np.ascontiguousarray(cache[:, :1, :, :-1])
    out["batch_1"] = {"step": per_frame(lambda: rt.step(mu1, zero1, cache1), 1),
                      "encoder": per_frame(lambda: rt.encode(pixels[:1]), 1),
                      "prefix": per_frame(lambda: rt.prefix(slots_mu[:1], offsets[:1]), 1),
                      "extend": per_frame(lambda: rt.extend(mu1, zero1, ahead1), 1)}
    return out


def latent_map_scaling(quick: bool) -> dict:
    """A latent map's refinement at 10^4 and 10^6 mapped frames (64-d thumbnail descriptors spread over
    a 1 km square): one fix's gated search (`refine`: the frames within the gate, then their
    similarities), the same with the similarities to every mapped frame first, as the tracker's global
    proposals need them, and per fix of a micro-batch of SLOTS_MAX_BATCH streams' fixes at once
    (`refine_many`, as the service refines a batch), each fix at its own place."""
    from strm.runtime.latent_map import LatentMap

    out = {}
    rng = np.random.default_rng(0)
    for n in (10_000, 100_000 if quick else 1_000_000):
        desc = rng.standard_normal((n, 64), dtype=np.float32)
        lm = LatentMap(desc, 37.76 + rng.uniform(-0.0045, 0.0045, n), -122.44 + rng.uniform(-0.0057, 0.0057, n))
        q = desc[int(rng.integers(0, n))]
        picks = rng.integers(0, n, SLOTS_MAX_BATCH)
        queries, lats, lons = desc[picks], lm.lat[picks], lm.lon[picks]
        radii = np.full(SLOTS_MAX_BATCH, 5.0)

        def gated():
            return lm.refine(q, 37.76, -122.44, 5.0)

        def with_sims():
            return lm.refine(q, 37.76, -122.44, 5.0, lm.similarities(q))

        def batch():
            return lm.refine_many(queries, lats, lons, radii)

        def one_by_one():
            return [lm.refine(*fix) for fix in zip(queries, lats, lons, radii)]

        reps = 3 if quick else 5
        gated(), with_sims(), batch(), one_by_one()
        out[str(n)] = {"gated_ms": min(_timed(gated) for _ in range(reps)) * 1000.0,
                       "with_global_similarities_ms": min(_timed(with_sims) for _ in range(reps)) * 1000.0,
                       "batch": SLOTS_MAX_BATCH,
                       # the batch's places one at a time, then together: the same fixes and memory traffic
                       "one_by_one_per_fix_ms": min(_timed(one_by_one) for _ in range(reps)) * 1000.0 / SLOTS_MAX_BATCH,
                       "batch_per_fix_ms": min(_timed(batch) for _ in range(reps)) * 1000.0 / SLOTS_MAX_BATCH,
                       "frames_in_gate": int(len(lm.within(37.76, -122.44, lm.gate_m(5.0))))}
    return out


# ----------------------------------------------------------------------------- the served method with its tracker (issue 33)

TRACKER_WARM = 10  # a filter starts lost and searches the whole map: frames are counted after each stream's first 10
TRACKER_MAX_BATCH = 32
# 64 streams starting lost at once queue for longer than the service's default frame deadline (5 s) on a
# 2-core machine: the bench waits for every frame, to measure them all.
TRACKER_DEADLINE_MS = 120_000.0
# The tracker's methods a fix's time is split by, each timed without the wrapped methods it calls (a
# stage's time is its own): class attribute -> stage. Wrapped in the bench process only.
TRACKER_STAGES = {
    ("Tracker", "frame_grey"): "frame: grey and local contrast",
    ("Tracker", "frame_values"): "frame: grey and local contrast",
    ("GroundProjection", "pixels"): "projection: rays to the ground",
    ("GroundProjection", "correlations"): "correlation: map sampling and scoring",
    ("Tracker", "score_many"): "correlation: map sampling and scoring",
    ("GlobalSearch", "candidates"): "proposals: global search (matchTemplate)",
    ("Tracker", "proposals"): "proposals: latent-map matches",
    ("LatentMap", "similarities"): "proposals: latent-map similarities",
    ("Tracker", "_velocities_from"): "proposals: grids around them",
    ("Tracker", "_seed"): "predict",
    ("Tracker", "_predict"): "predict",
    ("Tracker", "_attitude"): "predict",
    ("AppearanceGrid", "likelihood"): "appearance likelihood",
    ("GroundOdometry", "view"): "odometry",
    ("GroundOdometry", "profile"): "odometry",
    ("GroundOdometry", "likelihood"): "odometry",
    ("Tracker", "_estimate"): "estimate",
    ("Tracker", "_resample"): "resampling",
    ("Tracker", "update_many"): "the rest of update (weights, decisions, state)",  # update calls it, as the service does
}


class StageTimer:
    """Exclusive wall time per stage of wrapped methods: a call's time less that of the wrapped calls
    inside it. `install` wraps the class attributes, `remove` puts them back."""

    def __init__(self, targets: dict[tuple[object, str], str]):
        self.targets = targets
        self.seconds: dict[str, float] = {}
        self.poses = 0  # poses projected (GroundProjection.pixels' rows): what the projection and correlation scale with
        self._stack: list[float] = []
        self._saved: list[tuple[object, str, object]] = []

    def install(self) -> StageTimer:
        for (owner, name), stage in self.targets.items():
            fn = owner.__dict__[name]
            self._saved.append((owner, name, fn))
            setattr(owner, name, self._timed(fn, stage, name == "pixels"))
        return self

    def remove(self) -> None:
        for owner, name, fn in reversed(self._saved):
            setattr(owner, name, fn)
        self._saved.clear()

    def _timed(self, fn, stage: str, counts_poses: bool):
        import functools

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            if counts_poses:
                self.poses += len(args[1])
            self._stack.append(0.0)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                took = time.perf_counter() - start
                inner = self._stack.pop()
                self.seconds[stage] = self.seconds.get(stage, 0.0) + took - inner
                if self._stack:
                    self._stack[-1] += took
        return timed


def one_blas_thread():
    """threadpoolctl's limit on the BLAS threads where it is installed (the server runs with
    OMP_NUM_THREADS=1); else the libraries' own thread counts (tracker.json's blas_threads says which)."""
    try:
        from threadpoolctl import threadpool_limits as limits
    except ImportError:
        import contextlib

        return contextlib.nullcontext()
    return limits(1)


def _blas_threads() -> str:
    if importlib.util.find_spec("threadpoolctl") is None:
        return f"the library default (no threadpoolctl; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')})"
    return "1 (threadpoolctl)"


def _uptime() -> str:
    import subprocess

    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _lockstep(bundle: Path, rgb: list[np.ndarray], times: list[float], tracker: bool, timer: StageTimer | None = None):
    """One stream through StreamLocalizer, a frame at a time (decoded already; preprocess, encode, head,
    latent map, tracker): -> (row, localizer)."""
    from strm.runtime import Runtime, StreamLocalizer
    from strm.runtime.stream import FROM_BUNDLE

    loc = StreamLocalizer(Runtime(bundle, intra_op_threads=1), tracker=FROM_BUNDLE if tracker else None)
    ms = []
    if timer is not None:
        timer.install()
    try:
        for t, frame in zip(times, rgb):
            start = time.perf_counter()
            loc.push_frame(t, frame)
            ms.append(time.perf_counter() - start)
    finally:
        if timer is not None:
            timer.remove()
    counted = np.array(ms[TRACKER_WARM:])
    return {"fps": len(counted) / counted.sum(), "p50": ss.pct(counted, 50), "p99": ss.pct(counted, 99),
            "mean_ms": float(counted.mean() * 1000.0), "first_frames_mean_ms": float(np.mean(ms[:TRACKER_WARM]) * 1000.0),
            "all_frames_mean_ms": float(np.mean(ms) * 1000.0), "frames": len(counted)}, loc


def tracker_served(quick: bool, sessions: int = 64) -> dict:
    """The bundle as served with its tracker (bench/tracked.py: a tiny STRM, its latent map and ground-map
    tracker over the orthophoto crop), on the held-out drive's frames a second apart, and the same bundle
    without its tracker: one stream lock-step in-process (StreamLocalizer), 64 sessions in-process (the
    service core: one inference worker, then one per core), one stream and 64 streams over gRPC through
    `strm serve`; where the tracker's time goes (StageTimer over a lock-step stream); its state's bytes.
    `sessions` 0 leaves the many-session rows out (on a loaded machine they queue for minutes)."""
    import cv2

    import tracked as tk
    from service.settings import usable_cores
    from strm.runtime import Runtime
    from strm.runtime.latent_map import LatentMap
    from strm.runtime.odometry import GroundOdometry
    from strm.runtime.projection import GroundProjection
    from strm.runtime.tracker import AppearanceGrid, GlobalSearch, Tracker
    from support import Server

    load, up = list(os.getloadavg()), _uptime()
    t = tk.tracked_bundle(CACHE)
    cv2.setNumThreads(1)  # the lock-step row on one core, as a served worker's OpenCV calls (ServiceCore)
    rt = Runtime(t.bundle, intra_op_threads=1)
    tr = rt.tracker
    n = min(len(t.jpegs), 60 if quick else 240)
    per = TRACKER_WARM + (10 if quick else 30)
    rgb, times = t.rgb[:n], t.times[:n]
    out: dict = {
        "quick": quick, "load_avg_at_start": load, "uptime_at_start": up, "inference_workers": usable_cores(),
        "blas_threads_in_process": _blas_threads(), "opencv_threads_in_process": cv2.getNumThreads(),
        "ort_1_thread_gemm_gflops": gemm(True)["ort_1_thread_gflops"],  # the machine's speed, beside the head figures'
        "bundle": {"model": "tiny STRM (strm.export.testing.tiny_config), untrained", "frame_px": list(rgb[0].shape[:2]),
                   "fpp_px": [rt.manifest.fpp.height, rt.manifest.fpp.width], "seq_len": rt.manifest.seq_len,
                   "particles": tr.settings.particles, "compared_points": int(len(tr.rays)),
                   "global_search": tr.settings.global_search, "recheck_every": tr.settings.recheck_every,
                   "latent_map_frames": len(rt.latent_map) if rt.latent_map is not None else 0,
                   "ground_map_px": [tr.ground_map.spec.height, tr.ground_map.spec.width],
                   "ground_map_res_m": tr.ground_map.spec.res_m},
        "drive": {"frames": len(t.jpegs), "seconds_between_frames": float(np.median(np.diff(t.times))),
                  "counted_after": TRACKER_WARM, "lock_step_frames": n, "sessions": sessions,
                  "frames_per_stream_64": per}}
    rows: dict[str, dict[str, dict]] = {"with tracker": {}, "without tracker": {}}
    for label, bundle in (("with tracker", t.bundle), ("without tracker", t.untracked)):
        r = rows[label]
        work = Path(tempfile.mkdtemp(prefix="strm-suite-tracker-"))
        try:
            ss.register(work / "registry", bundle)
            with one_blas_thread():  # one BLAS thread in-process where it can, as the server's OMP_NUM_THREADS=1
                r["1 stream lock-step, in-process (StreamLocalizer)"], loc = _lockstep(bundle, rgb, times,
                                                                                       label == "with tracker")
                if loc.tracker_state is not None:
                    out["state"] = {"tracker_state_bytes": len(loc.tracker_state.to_bytes()),
                                    "tracker_arrays_bytes": loc.tracker_state.nbytes}
                for name, workers in ((f"{sessions} sessions in-process, 1 worker", 1),
                                      (f"{sessions} sessions in-process", 0))[:2 if sessions else 0]:
                    core = ss.core_only(work / "registry", t.jpegs, sessions, per, TRACKER_MAX_BATCH, 1, workers=workers,
                                        times=t.times, prior=None, warm=TRACKER_WARM,
                                        frame_deadline_ms=TRACKER_DEADLINE_MS)
                    r[name] = {**core, "batch": float(core["batch"]), "ms_per_frame": 1000.0 / core["fps"]}
            env = {"STRM_WARM_MODELS": json.dumps(["autzen"]), "STRM_MAX_SESSIONS": "1000",
                   "STRM_QUEUE_MAX_FRAMES": "4096", "STRM_STREAM_MAX_INFLIGHT": "16",
                   "STRM_MAX_BATCH": str(TRACKER_MAX_BATCH), "STRM_MAX_WAIT_MS": "2",
                   "STRM_FRAME_DEADLINE_MS": str(TRACKER_DEADLINE_MS)}
            srv = Server(work, work / "registry", env=env, name="suite-tracker").start(timeout=240)
            try:
                r["1 stream over gRPC, lock-step"] = ss.single(srv, t.jpegs[:n], False, 1, times=times, prior=None,
                                                               warm=TRACKER_WARM)
                if sessions:
                    r[f"{sessions} streams over gRPC"] = ss.many(srv, t.jpegs, sessions, per, 1, times=t.times, prior=None,
                                                                 warm=TRACKER_WARM)
                if label == "with tracker":
                    out.setdefault("state", {})["session_state_bytes"] = _session_state_bytes(srv, t)
            finally:
                report = srv.stop()
            assert report.get("torch_imported") is False, report
        finally:
            shutil.rmtree(work, ignore_errors=True)
        print(label, {k: round(v["fps"], 1) for k, v in r.items()}, flush=True)
    out["rows"] = {label: json_rows(r) for label, r in rows.items()}
    classes = {"Tracker": Tracker, "GlobalSearch": GlobalSearch, "LatentMap": LatentMap, "AppearanceGrid": AppearanceGrid,
               "GroundOdometry": GroundOdometry, "GroundProjection": GroundProjection}
    timer = StageTimer({(classes[c], m): stage for (c, m), stage in TRACKER_STAGES.items()})
    with one_blas_thread():
        timed, _ = _lockstep(t.bundle, rgb, times, True, timer)
    fixes = n  # every frame's tracker time, the first (lost) ones too: the shares are of all of it
    total = sum(timer.seconds.values())
    out["stages"] = {"fixes": fixes, "tracker_ms_per_fix": total / fixes * 1000.0, "poses_projected_per_fix": timer.poses / fixes,
                     "step_ms_per_fix_timed": timed["all_frames_mean_ms"],
                     "ms_per_fix": {k: v / fixes * 1000.0 for k, v in sorted(timer.seconds.items(), key=lambda kv: -kv[1])},
                     "share": {k: v / total for k, v in sorted(timer.seconds.items(), key=lambda kv: -kv[1])}}
    return out


def _session_state_bytes(srv, t) -> int:
    """A served session's serialised state (window, latent-map and tracker state) after 40 frames of the drive."""
    import asyncio

    import httpx

    from support import CLIENT

    _, _, _, sid, _ = asyncio.run(ss.one_stream(srv.grpc_target, t.jpegs[:40], 0.0, False, 1, times=t.times[:40],
                                                prior=None))
    return int(httpx.get(f"{srv.rest}/v1/sessions/{sid}", headers=dict(CLIENT)).json()["state_bytes"])


# ----------------------------------------------------------------------------- the naive peer


class NaivePeerHandler:
    """What a plain TorchServe handler for this model does: for every incoming frame, decode and
    preprocess it, then run the model on the stream's whole 24-frame window in torch eager (no
    encoder cache, no onnxruntime), postprocess to lat/lon (+ a PNG GMP)."""

    def __init__(self, model, manifest, gmp: bool):
        self.model, self.m, self.gmp = model, manifest, gmp
        self.windows: dict[str, deque] = {}

    def preprocess(self, data: bytes):
        import cv2
        import torch

        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        rgb = cv2.resize(rgb, (self.m.fpp.width, self.m.fpp.height), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) * self.m.fpp.scale)

    def handle(self, batch: list[tuple[str, bytes]]) -> list[dict]:
        import torch

        from service import images

        xs = []
        for sid, data in batch:
            w = self.windows.setdefault(sid, deque(maxlen=self.m.seq_len))
            w.append(self.preprocess(data))
            xs.append(torch.stack(list(w)))
        with torch.inference_mode():
            mu = self.model.encode(torch.cat(xs))  # every frame of every window, every time
            seqs = mu.split([len(x) for x in xs])
            out = []
            for s in seqs:  # windows differ in length while warming; full windows batch in one call
                h = self.model.run_head(s[None])
                r = {"coords": h.coords[0, -1].tolist()}
                if self.gmp:
                    img = self.model.decode(h.latent[:, -1])[0].clamp(0, 1).mul(255).byte().permute(1, 2, 0).numpy()
                    r["gmp"] = images.encode(np.ascontiguousarray(img), images.PNG)
                out.append(r)
        b = self.m.norm_bbox
        for r in out:
            y, x = r["coords"]
            r["lat"], r["lon"] = b.min_lat + y * (b.max_lat - b.min_lat), b.min_lon + x * (b.max_lon - b.min_lon)
        return out


def peer(model, bundle: Path, frames: list[bytes], quick: bool) -> dict:
    """The peer with 1 torch thread and with one per core; each figure is the better of the two
    (torch's thread pool suffers more than onnxruntime's from a shared box: give the peer its best)."""
    import torch

    from strm.bundle.manifest import read_manifest
    from strm.runtime import Runtime, StreamLocalizer

    m = read_manifest(bundle)
    n = 12 if quick else 30
    out: dict = {}
    # same weights: the peer's fix on a full window equals the streaming runtime's
    sl = StreamLocalizer(Runtime(bundle))
    h = NaivePeerHandler(model, m, gmp=False)
    for i, data in enumerate(frames[:SEQ_LEN]):
        want = sl.push_frame(10.0 * i, _rgb(data, m))
        got = h.handle([("parity", data)])[0]
    out["parity_max_abs_deg"] = max(abs(got["lat"] - want.lat), abs(got["lon"] - want.lon))
    runs: dict[str, dict] = {}
    for threads in sorted({1, os.cpu_count() or 1}):
        torch.set_num_threads(threads)
        for gmp in (False, True):
            h = NaivePeerHandler(model, m, gmp=gmp)
            for data in frames[:SEQ_LEN]:  # fill the window: every timed frame recomputes 24 frames
                h.handle([("s", data)])
            lat = []
            t0 = time.perf_counter()
            for data in frames[SEQ_LEN: SEQ_LEN + n]:
                t = time.perf_counter()
                h.handle([("s", data)])
                lat.append(time.perf_counter() - t)
            wall = time.perf_counter() - t0
            runs[f"single_gmp_{'on' if gmp else 'off'}@{threads}"] = {
                "fps": n / wall, "p50": ss.pct(lat, 50), "p99": ss.pct(lat, 99), "torch_threads": threads}
        # the peer's best case with many streams: TorchServe batching 8 requests (8 streams) per call
        h = NaivePeerHandler(model, m, gmp=False)
        for data in frames[:SEQ_LEN]:
            h.handle([(f"s{k}", data) for k in range(8)])
        rounds = 3 if quick else 6
        t0 = time.perf_counter()
        for data in frames[SEQ_LEN: SEQ_LEN + rounds]:
            h.handle([(f"s{k}", data) for k in range(8)])
        runs[f"batched_8_streams_gmp_off@{threads}"] = {"fps": 8 * rounds / (time.perf_counter() - t0),
                                                         "torch_threads": threads}
        print("peer", threads, {k: round(v["fps"], 2) for k, v in runs.items()}, flush=True)
    for key in ("single_gmp_off", "single_gmp_on", "batched_8_streams_gmp_off"):
        out[key] = max((v for k, v in runs.items() if k.startswith(key + "@")), key=lambda v: v["fps"])
    out["all_runs"] = runs
    out["torch_threads"] = "best of " + "/".join(str(t) for t in sorted({1, os.cpu_count() or 1}))
    return out


def _rgb(data: bytes, m):
    import cv2

    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------- registry, training, simulator


def registry_figures(bundle: Path, quick: bool) -> dict:
    import registry as rb
    from model_registry import Registry
    from strm.runtime import Runtime
    from support import pack_bundle as pack

    out = {"index": rb.measure(20_000 if quick else 100_000, 20_000 if quick else 100_000, 0, quiet=True)}
    size = bundle_bytes(bundle)
    blob = pack(bundle)
    work = Path(tempfile.mkdtemp(prefix="strm-suite-reg-"))
    try:
        reg = Registry(work / "registry")
        t = time.perf_counter()
        reg.upload_stream(iter([blob[i: i + (1 << 20)] for i in range(0, len(blob), 1 << 20)]))
        out["upload_validation_s"] = time.perf_counter() - t
        reg.close()
        reg = Registry(work / "registry")  # a fresh process's view: nothing loaded
        t = time.perf_counter()
        reg.warm("sf")
        out["cold_load_s"] = time.perf_counter() - t
        reg.close()
        t = time.perf_counter()
        Runtime(bundle, verify=False)
        out["runtime_open_no_verify_s"] = time.perf_counter() - t
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out["bundle_bytes"] = size
    out["archive_bytes"] = len(blob)
    return out


def training(model_cfg_seed: int, quick: bool) -> dict:
    import torch

    from strm.models.model import STRM, STRMConfig
    from strm.training.train import pick_decode_steps

    torch.manual_seed(model_cfg_seed)
    torch.set_num_threads(os.cpu_count() or 1)
    cfg = STRMConfig(norm_bbox=ss.NORM)
    model = STRM(cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    batch = 4
    g = torch.Generator().manual_seed(0)
    fpp = torch.rand(batch, cfg.seq_len, 3, *cfg.fpp_size, generator=g)
    coords = torch.rand(batch, cfg.seq_len, 2, generator=g)
    gmp = torch.rand(batch, cfg.seq_len, 3, *cfg.gmp_size, generator=g)
    steps_k = 4  # the paper preset's decode_steps

    def step():
        out = model(fpp, decode_steps=pick_decode_steps(cfg.seq_len, steps_k, g))
        terms = model.loss(out, coords, gmp, 0.5)
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        opt.step()

    step()  # warm-up
    n = 2 if quick else 4
    t = time.perf_counter()
    for _ in range(n):
        step()
    s = (time.perf_counter() - t) / n
    return {"batch_windows": batch, "seq_len": cfg.seq_len, "decode_steps": steps_k, "s_per_step": s,
            "samples_per_s": batch / s, "frames_per_s": batch * cfg.seq_len / s, "torch_threads": torch.get_num_threads(),
            "gpu": "not measured: no GPU in this session (the paper: batch-32 inference 37 ms, 2.12 GB on an RTX 3080)"}


def simulate(quick: bool) -> dict:
    import simulate_speed

    return simulate_speed.measure(duration_s=120.0 if quick else 300.0, budget_s=120.0 * (300.0 / 3600.0))


# ----------------------------------------------------------------------------- BENCHMARKS.md


def write_markdown(results: Path, out: Path) -> None:
    R = {p.stem: json.loads(p.read_text()) for p in sorted(results.glob("*.json"))}

    def when(key):
        r = R.get(key)
        return f"{r['date'][:16].replace('T', ' ')}Z" if r else "not run"

    m = R.get("machine", {})
    lines = ["# Benchmarks", "",
             "Written by `make bench` (`bench/suite.py`) from `bench/results/*.json`; every figure below was measured",
             "on the machine named here, at the time in its row. Regenerate with `make bench` (about 70 s on an idle "
             "2-core VM, minutes on a loaded one)",
             "or one section with `python bench/suite.py --only SECTION`; the tracker's section is not in the default run "
             "(minutes): `make bench-tracker` (`--only tracker`).", ""]
    if m:
        mm = m
        lines += [f"**Machine:** `{mm['host']}`, {mm['cpu']}, {mm['cores']} cores available, {mm['memory']} RAM, "
                  f"{mm['os']}; GPU: {mm['gpu'] or 'none'}; python {mm['versions']['python']}, numpy "
                  f"{mm['versions']['numpy']}, onnxruntime {mm['versions']['onnxruntime']}, torch "
                  f"{mm['versions'].get('torch', '-')}. Load average when the run started: "
                  f"{', '.join(f'{x:.1f}' for x in mm['load_avg_at_start'])} (the box is shared; see notes).", ""]
    host = m.get("host", "?")
    lines += _provenance_markdown(R)

    def row(*cells):
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")

    def header(*columns):
        row(*columns)
        row(*["---"] * len(columns))

    FIGURE = ("figure", "value", "machine", "measured")

    s, p, fl, gm = R.get("streaming"), R.get("peer"), R.get("flops"), R.get("gemm")
    lines += ["## Streaming vs the naive peer", ""]
    if s and p:
        rows = s["rows"]
        params = f"{fl['parameters'] / 1e6:.1f} M parameters, d_ff {fl['config']['d_ff']}" if fl and "parameters" in fl else "paper size"
        lines += [f"Paper-size STRM ({params}, 128x128, 24-frame windows 10 s apart: every measured frame has a "
                  "full window). Ours: `strm serve` over gRPC loopback, client on the same host (" + s["settings"] + "). "
                  "Peer: a TorchServe-style handler in-process (no transport at all, which favours it), torch eager, "
                  f"{p['torch_threads']} threads (the better of the two per row), recomputing the whole window for every "
                  "frame; same frames, same weights "
                  f"(its fixes equal ours to {p['parity_max_abs_deg']:.1e} degrees).", ""]
        header("scenario", "FPS", "p50 ms", "p99 ms", "mean batch", "machine", "measured")
        for name, r in rows.items():
            row(name, f"{r['fps']:.1f}", _ms(r.get("p50")), _ms(r.get("p99")), _b(r.get("batch")), host, when("streaming"))
        for key, label in (("single_gmp_off", "peer: 1 stream, GMP off"), ("single_gmp_on", "peer: 1 stream, GMP every frame"),
                           ("batched_8_streams_gmp_off", "peer: 8 streams batched per call, GMP off")):
            r = p[key]
            row(f"{label} ({r['torch_threads']} torch thread{'s' if r['torch_threads'] > 1 else ''})", f"{r['fps']:.1f}",
                _ms(r.get("p50")), _ms(r.get("p99")), "8" if "batched" in key else "1", host, when("peer"))
        sess = s["session"]
        lines += ["", f"Bytes per session (serialised state with a full window: {sess['buffer_entries']} buffer entries, "
                  f"{sess['recent_frames']} kept frames for handoff): **{sess['state_bytes']:,} B** ({host}, {when('streaming')}).", ""]
        ours_off = rows["1 stream, GMP off, pipelined x8"]["fps"]
        ours_on = rows["1 stream, GMP every frame, pipelined x8"]["fps"]
        ours_64 = rows["64 concurrent streams, GMP off"]["fps"]
        core_64 = rows["64 sessions in-process (no transport), max_batch 32"]["fps"]
        r_off = ours_off / p["single_gmp_off"]["fps"]
        r_on = ours_on / p["single_gmp_on"]["fps"]
        # the peer's best many-stream throughput: one request at a time or 8 batched, whichever is faster
        peer_many = max(p["single_gmp_off"]["fps"], p["batched_8_streams_gmp_off"]["fps"])
        r_64 = ours_64 / peer_many
        r_core = core_64 / peer_many
        lines += ["| ratio (ours / peer) | value | target | |", "|---|---:|---:|---|",
                  "| 1 stream, GMP off (ours over gRPC, pipelined x8, vs the peer in-process) | "
                  f"{r_off:.1f}x | >= {TARGET_PEER_GMP_OFF:.0f}x | {_met(r_off >= TARGET_PEER_GMP_OFF)} |",
                  f"| 1 stream, GMP every frame | {r_on:.1f}x | >= {TARGET_PEER_GMP_ON:.0f}x | {_met(r_on >= TARGET_PEER_GMP_ON)} |",
                  f"| many streams: 64 over gRPC vs the peer's best ({peer_many:.1f} FPS) | {r_64:.1f}x | "
                  f">= {TARGET_PEER_GMP_OFF:.0f}x | {_met(r_64 >= TARGET_PEER_GMP_OFF)} |",
                  f"| many streams, in-process both: 64 sessions in the core vs the peer's best | {r_core:.1f}x | - | |", ""]
    if gm and fl:
        lines += ["## The machine's limit", ""]
        header(*FIGURE)
        for k, label in (("numpy_all_threads_gflops", "fp32 GEMM 1024^3, numpy, all threads"),
                         ("numpy_1_thread_gflops", "fp32 GEMM, numpy, 1 thread"),
                         ("ort_all_threads_gflops", "fp32 GEMM, onnxruntime MatMul, all threads"),
                         ("ort_1_thread_gflops", "fp32 GEMM, onnxruntime MatMul, 1 thread")):
            if k in gm:
                row(label, f"{gm[k]:.1f} GFLOP/s", host, when("gemm"))
        for k, label in (("encoder_per_frame", "encoder, one frame"), ("head_per_window", "head, one 24-frame window"),
                         ("decoder_per_gmp", "decoder, one GMP"), ("streamed_frame", "**one streamed frame** (encode once + head)"),
                         ("streamed_frame_gmp", "one streamed frame with a GMP"),
                         ("naive_frame", "one naive-peer frame (24 encodes + head)")):
            row(label, f"{fl[k] / 1e6:,.1f} MFLOP", "(graph count)", when("flops"))
        lines += ["", "FLOPs are 2 x multiply-adds of the Conv/ConvTranspose/Gemm/MatMul nodes of the exported ONNX graphs "
                  f"after shape inference (`bench/flops.py`); the attention products ({fl['attention_from_config'] / 1e6:.1f} MFLOP "
                  "per window) come from the config because their shapes are runtime Reshapes.", ""]
        if s:
            peak, peak1 = gm["peak_gflops"], gm["peak_1_thread_gflops"]
            lines += ["| path | frames/s | achieved GFLOP/s | fraction of the all-core GEMM peak | target |", "|---|---:|---:|---:|---|"]
            for name in ("64 sessions in-process (no transport), max_batch 32", "64 concurrent streams, GMP off",
                         "1 stream, GMP off, pipelined x8"):
                fps = s["rows"][name]["fps"]
                g = fps * fl["streamed_frame"] / 1e9
                tgt = f">= {TARGET_PEAK_FRACTION:.0%}: {_met(g / peak >= TARGET_PEAK_FRACTION)}" if "max_batch 32" in name else ""
                lines.append(f"| {name} | {fps:.1f} | {g:.1f} | {g / peak:.0%} (of 1 thread: {g / peak1:.0%}) | {tgt} |")
            lines.append("")
    sl = R.get("slots")
    if sl:
        lines += _slots_markdown(sl, p, when("slots"), host)
    tk = R.get("tracker")
    if tk:
        lines += _tracker_markdown(tk, p, tk["machine"]["host"], when("tracker"))
    rg = R.get("registry")
    if rg:
        ix = rg["index"]
        lines += ["## Registry", ""]
        header(*FIGURE)
        row(f"resolve(lat, lon), {ix['regions']:,} regions: p50 / p99 / p99.9",
            f"{ix['resolve_us']['p50']:.1f} / {ix['resolve_us']['p99']:.1f} / {ix['resolve_us']['p99.9']:.1f} us "
            f"(target p99 <= 50 us: {_met(ix['resolve_target_met'])})", host, when("registry"))
        row("register a region at that size: p50 / p99",
            f"{ix['register_us']['p50']:.1f} / {ix['register_us']['p99']:.1f} us", host, when("registry"))
        row(f"upload validation, paper-size bundle ({rg['bundle_bytes'] / 1e6:.1f} MB, .tar.gz {rg['archive_bytes'] / 1e6:.1f} MB): "
            "receive, unpack, sha256, graph checks, test inference, store", f"{rg['upload_validation_s']:.2f} s", host, when("registry"))
        row("model cold load (registry warm: sha256 verify + 3 onnxruntime sessions)", f"{rg['cold_load_s']:.2f} s", host, when("registry"))
        row("  of which opening the 3 sessions alone", f"{rg['runtime_open_no_verify_s']:.2f} s", host, when("registry"))
        lines.append("")
    tr = R.get("training")
    if tr:
        lines += ["## Training", ""]
        header(*FIGURE)
        row(f"CPU training, paper-size model, batch {tr['batch_windows']} windows x {tr['seq_len']} frames, "
            f"{tr['decode_steps']} GMP steps decoded, Adam, {tr['torch_threads']} threads",
            f"{tr['samples_per_s']:.2f} samples/s ({tr['frames_per_s']:.1f} frames/s, {tr['s_per_step']:.2f} s/step)",
            host, when("training"))
        row("GPU: batch-32 inference time and peak memory (paper: 37 ms, 2.12 GB on an RTX 3080)", tr["gpu"], host, when("training"))
        lines.append("")
    sim = R.get("simulate")
    if sim:
        lines += ["## Simulator", ""]
        header(*FIGURE)
        row(f"`strm simulate` {sim['preset']}, {sim['duration_s']:.0f} s of drive at {sim['fps']:g} fps, {sim['size']}px",
            f"{sim['seconds']:.1f} s = {sim['frames_per_s']:.1f} frames/s "
            f"(1 h would take ~{3600 / sim['duration_s'] * sim['seconds']:.0f} s; "
            "target <= 120 s)", host, when("simulate"))
        lines += ["", "Not in `make bench`, from the run logs of docs/results/realcam-2026-12-24/: "
                      "`strm simulate --ortho ... --real-flight`",
                  "renders through its own ray caster against the terrain (Newton-inverted lens distortion, 2x2 supersampling, 256 px):",
                  "four 1200 s drives at 2 fps, 9,600 frames, took 421 s in each of two processes side by side on the two cores, about",
                  "23 frames/s per process (the flat-ground renderer it replaced drew about 100 frames/s).", ""]
    so = R.get("soak")
    if so:
        lines += ["## Soak (`make soak`, not in CI)", ""]
        header(*FIGURE)
        row(f"{so['streams']} streams x {so['minutes']:g} min, {so['model']} model, {so['fps_per_stream_target']:g} fps per stream, "
            "a new session every 120 frames", f"{so['frames']:,} frames ({so['aggregate_fps']:.1f} FPS), "
            f"{so['sessions_completed']} sessions", so["host"], so["date"][:16].replace("T", " ") + "Z")
        row(f"RSS after {so['warmup_s']:.0f} s warm-up -> end (target growth <= 5 %)",
            f"{so['rss_after_warmup_mb']:.1f} -> {so['rss_end_mb']:.1f} MB ({so['rss_growth_after_warmup']:+.1%}): "
            f"{_met(so['rss_growth_after_warmup'] <= 0.05)}", so["host"], so["date"][:16].replace("T", " ") + "Z")
        row("error responses (target 0)", f"{so['frame_errors']} per-frame, {so['stream_errors']} stream: "
            f"{_met(so['frame_errors'] == 0 and so['stream_errors'] == 0)}", so["host"], so["date"][:16].replace("T", " ") + "Z")
        lines.append("")
    pa = R.get("parts")
    if pa:
        lines += ["## Per-part cost, torch eager vs onnxruntime (`bench/model_cpu.py`), 1 thread each", ""]
        header("part", "torch eager ms", "onnxruntime ms", "speed-up", "machine", "measured")
        for name, a, b in pa["rows"]:
            row(name, f"{a:.2f}", f"{b:.2f}", f"{a / b:.1f}x", host, when("parts"))
        lines.append("")
    notes = results / "NOTES.md"
    if notes.exists():
        lines += ["## Notes", "", notes.read_text().strip(), ""]
    out.write_text("\n".join(lines) + "\n")


def _slots_markdown(sl: dict, p: dict | None, measured: str, host: str) -> list[str]:
    """The slots-mode head against the sliding one and the naive peer (issue 17's figures)."""
    lines = ["## A streaming head at O(1) per frame: slots vs sliding windows", "",
             f"The paper-size STRM as a sliding-window head and as a slots-mode head (`--window-mode slots`: the "
             f"slots' keys and values cached, one token per frame through `step.onnx`), the same sizes and "
             f"weights' seed. Each stream first gets a full window (24 frames 10 s apart), then frames "
             f"{1 / sl['camera_fps']:.1f} s apart (a {sl['camera_fps']:.0f} fps camera: the slots' grid advances "
             f"once per 100 frames). {_workers_text(sl)}, one onnxruntime thread each, max_batch "
             f"{SLOTS_MAX_BATCH} (one batch for all 64 sessions: 12 % more frames/s in-process than 32).", ""]
    lines += ["| scenario | sliding FPS | slots FPS | slots p50 / p99 ms | speed-up | machine | measured |",
              "|---|---:|---:|---:|---:|---|---|"]
    for name in sl["slots"]["rows"]:
        a, b = sl["sliding"]["rows"][name], sl["slots"]["rows"][name]
        lat = f"{_ms(b.get('p50'))} / {_ms(b.get('p99'))}" if b.get("p50") is not None else "-"
        lines.append(f"| {name} | {a['fps']:.1f} | {b['fps']:.1f} | {lat} | {b['fps'] / a['fps']:.1f}x | {host} | {measured} |")
    lines.append("")
    core = sl["slots"]["rows"]["64 sessions in-process"]
    grpc64 = sl["slots"]["rows"]["64 concurrent streams"]
    one = sl["slots"]["rows"]["1 stream, lock-step"]
    bd = sl["breakdown"]
    lm = sl.get("latent_map") or {}
    smallest = min(lm.items(), key=lambda kv: int(kv[0]))[1] if lm else {}
    # the service refines a batch's fixes together (refine_many); older results have one fix's figure only
    refine = smallest.get("batch_per_fix_ms", smallest.get("gated_ms", 0.0))
    model_ms = bd["jpeg_decode"] + bd["preprocess"] + bd["encoder"] + bd["step"] + bd["prefix_amortised"]
    compute = model_ms + refine
    one_worker = sl["slots"]["rows"].get("64 sessions in-process, 1 worker")
    served_ms = core["ms_per_frame"] + refine  # the refinement at one core's cost: the bundle here has no map
    rows = [(f"per-frame server time, 64 sessions in-process ({_workers_text(sl).lower()}): the wall time per frame "
             f"({core['ms_per_frame']:.2f} ms: decode, encode, step, prefix and the Python around them) + a latent "
             f"map's refinement at 10,000 mapped frames ({refine:.3f} ms a fix"
             f"{', refined a batch at a time' if 'batch_per_fix_ms' in smallest else ''})", f"{served_ms:.2f} ms",
             "<= 0.5 ms",
             served_ms <= 0.5),
            ("one core's compute per frame, 64 sessions: decode + preprocess + encode + step + prefix "
             f"({model_ms:.2f} ms) + refinement ({refine:.2f} ms)", f"{compute:.2f} ms", "", None)]
    if one_worker:
        rows.append(("per-frame wall time in-process, 1 worker", f"{one_worker['ms_per_frame']:.2f} ms", "", None))
    rows += [("1 stream over gRPC, lock-step", f"{one['fps']:.0f} FPS, p99 {_ms(one.get('p99'))} ms",
              ">= 300 FPS, p99 <= 5 ms", one["fps"] >= 300 and (one.get("p99") or 1e9) <= 5.0),
             ("bytes per session (serialised state, full window)", f"{sl['slots']['state_bytes']:,} B "
              f"(sliding: {sl['sliding']['state_bytes']:,} B)", "<= 65,536 B", sl["slots"]["state_bytes"] <= 65536)]
    if p:
        peer_best = max(p["single_gmp_off"]["fps"], p["batched_8_streams_gmp_off"]["fps"])
        rows += [(f"64 sessions in-process vs the naive peer's best ({peer_best:.1f} FPS)",
                  f"{core['fps'] / peer_best:.1f}x", ">= 30x", core["fps"] / peer_best >= 30),
                 ("64 streams over gRPC vs the naive peer's best", f"{grpc64['fps'] / peer_best:.1f}x", ">= 10x",
                  grpc64["fps"] / peer_best >= 10)]
    lines += ["| figure | value | target | |", "|---|---:|---|---|"]
    lines += [f"| {a} | {b} | {c} | {_met(d)} |" for a, b, c, d in rows]
    lines += ["", "Where a slots-mode frame's time goes (ms per frame, 64 sessions, one onnxruntime thread):", "",
              f"| JPEG decode | preprocess | encoder (batch {bd.get('batch', 32)}) | step (batch {bd.get('batch', 64)}) "
              "| prefix, amortised (1 per 100 frames) "
              "| the sliding head instead (batch 32) |", "|---:|---:|---:|---:|---:|---:|",
              f"| {bd['jpeg_decode']:.3f} | {bd['preprocess']:.3f} | {bd['encoder']:.3f} | {bd['step']:.3f} | "
              f"{bd['prefix_amortised']:.3f} (a call: {bd['prefix_call']:.2f}) | {bd['sliding_head']:.3f} |", "",
              f"Transport and the service around the model (64 streams over gRPC against 64 sessions in-process): "
              f"{1000.0 / grpc64['fps'] - core['ms_per_frame']:.2f} ms per frame.", ""]
    if bd.get("batch_1"):
        b1 = bd["batch_1"]
        lines += [f"A lone stream runs at batch one: the encoder {b1['encoder']:.2f} ms, the step {b1['step']:.2f} ms. "
                  f"Its grid crossing (one frame in 100) adds a prefix over every slot, {b1['prefix']:.2f} ms, or, "
                  f"where the worker built the next prefix ahead in its idle time (`service/ahead.py`), one step "
                  f"call for the new slot, {b1['extend']:.2f} ms.", ""]
    if lm:
        batched = all("one_by_one_per_fix_ms" in r for r in lm.values())
        width = next(iter(lm.values())).get("batch", SLOTS_MAX_BATCH)
        lines += ["Latent-map refinement of one fix (64-d descriptors over a 1 km square):", "",
                  "| mapped frames | gated search (grid index), one place | with the similarities to every frame "
                  "(tracker proposals) |" + (f" {width} places, one at a time | the {width} as one batch "
                                             "(`refine_many`, as the service) |" if batched else ""),
                  "|---:|---:|---:|" + ("---:|---:|" if batched else "")]
        lines += [f"| {int(n):,} | {r['gated_ms']:.3f} ms ({r['frames_in_gate']} frames in the gate) | "
                  f"{r['with_global_similarities_ms']:.2f} ms |"
                  + (f" {r['one_by_one_per_fix_ms']:.3f} ms | {r['batch_per_fix_ms']:.3f} ms |" if batched else "")
                  for n, r in lm.items()]
        lines.append("")
    return lines


TRACKER_TARGETS = {"per_core_ms": 3.0, "grpc_fps": 150.0, "grpc_p99_ms": 10.0, "peer_ratio": 10.0, "state_bytes": 16384}


def _load(r: dict) -> str:
    load = r.get("load_avg") or r.get("load_avg_at_start")
    return "not recorded" if not load else " / ".join(f"{x:.1f}" for x in load)


def _provenance_markdown(R: dict) -> list[str]:
    """Which figures were measured on which machine, when, and under what load (each section's JSON)."""
    lines = ["## Which machine, under what load", "",
             "Each section's figures come from its own JSON file, written when that section last ran: the sections "
             "below were not all measured in one run, nor on one machine. Load average is 1 / 5 / 15 min, at the "
             "end of the section's run; older files did not record it. On a 2-core "
             "machine a load above 2 means other work shared the cores, and the figures are indicative only.", "",
             "| section | machine | CPU | cores | measured | load average |", "|---|---|---|---:|---|---|"]
    for name, r in R.items():
        if name == "machine" or not ("machine" in r or "host" in r):
            continue
        mm = r.get("machine") or {"host": r["host"], "cpu": "-", "cores": "-"}
        lines.append(f"| {name} | {mm['host']} | {mm['cpu']} | {mm['cores']} | {r['date'][:16].replace('T', ' ')}Z | "
                     f"{_load(r)} |")
    return lines + [""]


def _tracker_markdown(tr: dict, p: dict | None, host: str, measured: str) -> list[str]:
    """The bundle as served with its tracker beside the same bundle without it (issue 33)."""
    b, d, st, T = tr["bundle"], tr["drive"], tr["stages"], TRACKER_TARGETS
    load = _load(tr)
    lines = ["## The served method with its tracker", "",
             f"The bundle as served: {b['model']} ({b['fpp_px'][0]}x{b['fpp_px'][1]} encoder input, "
             f"{b['seq_len']}-frame windows), its latent map ({b['latent_map_frames']:,} frames) and its ground-map "
             f"tracker ({b['particles']} particles, {b['compared_points']} compared points, a "
             f"{b['ground_map_px'][1]}x{b['ground_map_px'][0]} px ground map at {b['ground_map_res_m']:g} m, global "
             f"search {'on' if b['global_search'] else 'off'}, every {b['recheck_every']} frames while tracking), "
             f"built by `bench/tracked.py` over the committed orthophoto crop (tests/fixtures/autzen_crop.tif). "
             f"Frames: the held-out drive's {b['frame_px'][1]}x{b['frame_px'][0]} px frames "
             f"{d['seconds_between_frames']:.1f} s apart, as JPEG; each stream is counted after its first "
             f"{d['counted_after']} frames (a filter starts lost and searches the whole map). One stream: "
             f"{d['lock_step_frames']} frames"
             f"{' (a `--quick` run)' if tr.get('quick') else ''}; "
             + (f"{d['sessions']} sessions: {d['frames_per_stream_64']} frames each, every session the same drive with "
                f"its own filter" if d.get("sessions", 64) else "no many-session rows in this run (`--tracker-sessions 0`)")
             + f". In-process: one onnxruntime thread (BLAS: {tr.get('blas_threads_in_process', '1')}; OpenCV: "
             f"{tr.get('opencv_threads_in_process', 'its default')}); the core with one "
             f"inference worker, then one per core ({tr['inference_workers']}); over gRPC: `strm serve` on loopback, "
             f"max_batch {TRACKER_MAX_BATCH}, max_wait 2 ms, a worker per core, the client on the same host; the frame "
             f"deadline raised from 5 s to {TRACKER_DEADLINE_MS / 1000:.0f} s (64 streams starting lost at once queue "
             f"past 5 s on this machine). "
             f"Without the tracker: the same bundle less its tracker (head and latent map). "
             f"**Machine and load:** {host}, onnxruntime one-thread GEMM {tr['ort_1_thread_gemm_gflops']:.1f} GFLOP/s "
             f"(the head-only figures' machine: see the machine's limit), load average "
             f"{_load({'load_avg': tr.get('load_avg_at_start')})} when it started, {load} at its end "
             f"(`{tr.get('uptime_at_start', '')}`).", "",
             "| scenario | head only: FPS | p50 / p99 ms | with the tracker: FPS | p50 / p99 ms | cost of the tracker | "
             "machine | load | measured |", "|---|---:|---:|---:|---:|---:|---|---|---|"]
    off, on = tr["rows"]["without tracker"], tr["rows"]["with tracker"]
    for name in on:
        a, c = off[name], on[name]
        lines.append(f"| {name} | {a['fps']:.1f} | {_ms(a.get('p50'))} / {_ms(a.get('p99'))} | {c['fps']:.1f} | "
                     f"{_ms(c.get('p50'))} / {_ms(c.get('p99'))} | {a['fps'] / c['fps']:.1f}x | {host} | {load} | {measured} |")
    core1, grpc1, grpc64 = on.get("64 sessions in-process, 1 worker"), on["1 stream over gRPC, lock-step"], on.get("64 streams over gRPC")
    state = tr["state"]
    rows = [("a tracked fix at 64 sessions in-process, one worker (one core): wall time per frame",
             f"{1000.0 / core1['fps']:.2f} ms" if core1 else "not measured in this run", f"<= {T['per_core_ms']:g} ms",
             1000.0 / core1["fps"] <= T["per_core_ms"] if core1 else None),
            ("one tracked stream over gRPC, lock-step", f"{grpc1['fps']:.1f} FPS, p99 {_ms(grpc1.get('p99'))} ms",
             f">= {T['grpc_fps']:.0f} FPS, p99 <= {T['grpc_p99_ms']:g} ms",
             grpc1["fps"] >= T["grpc_fps"] and (grpc1.get("p99") or 1e9) <= T["grpc_p99_ms"])]
    if p and grpc64:
        peer_best = max(p["single_gmp_off"]["fps"], p["batched_8_streams_gmp_off"]["fps"])
        rows.append((f"the served method at 64 streams over gRPC vs the naive peer's best ({peer_best:.1f} FPS, peer.json: "
                     f"the paper-size model, {p['date'][:10]}, {p['machine']['host']}, load {_load(p)})",
                     f"{grpc64['fps'] / peer_best:.1f}x", f">= {T['peer_ratio']:g}x", grpc64["fps"] / peer_best >= T["peer_ratio"]))
    else:
        rows.append(("the served method at 64 streams over gRPC vs the naive peer's best", "not measured in this run",
                     f">= {T['peer_ratio']:g}x", None))
    rows.append(("tracker state per session (serialised TrackerState)", f"{state['tracker_state_bytes']:,} B "
                 f"(the whole session: {state.get('session_state_bytes', 0):,} B)", f"<= {T['state_bytes']:,} B",
                 state["tracker_state_bytes"] <= T["state_bytes"]))
    lines += ["", "Targets (issue 33), from this run:", "", "| figure | value | target | |", "|---|---:|---|---|"]
    lines += [f"| {a} | {v} | {t} | {_met(ok)} |" for a, v, t, ok in rows]
    lines += ["", f"Where a tracked fix's time goes (`StageTimer`: the tracker's methods wrapped in the bench process, "
              f"each stage's own time without the wrapped calls inside it; one stream lock-step, all "
              f"{st['fixes']} frames including the first, lost ones; {st['poses_projected_per_fix']:,.0f} poses "
              f"projected and scored per fix; the timed step {st['step_ms_per_fix_timed']:.2f} ms a frame). "
              "The grids around proposals and the polish (each frame's estimate climbed to its correlation peak "
              "too) ask for their poses' scores from inside the update (Tracker.run_scoring), so their own "
              "arithmetic is in \"the rest of update\" and their scoring in projection and correlation.", "",
              "| stage | ms per fix | share of the tracker |", "|---|---:|---:|"]
    lines += [f"| {k} | {v:.3f} | {st['share'][k]:.0%} |" for k, v in st["ms_per_fix"].items()]
    lines += [f"| **the tracker, all stages** | **{st['tracker_ms_per_fix']:.2f}** | 100% |", ""]
    return lines


def _workers_text(sl: dict) -> str:
    n = sl.get("inference_workers", 1)
    return "One inference worker" if n == 1 else f"A worker per core ({n} inference workers)"


def _ms(v):
    return "-" if v is None else f"{v:.1f}"


def _b(v):
    return "-" if v is None else f"{float(v):.1f}"


def _met(ok: bool | None) -> str:
    return "" if ok is None else "met" if ok else "**missed**"


# ----------------------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer frames and repeats (a smoke run)")
    ap.add_argument("--only", default=",".join(DEFAULT_SECTIONS),
                    help=f"comma-separated sections of {', '.join(SECTIONS)} (default: all but tracker)")
    ap.add_argument("--tracker-sessions", type=int, default=64,
                    help="the tracker section's many-session rows (0: the lock-step rows, stages and state only)")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--markdown", default=str(REPO / "BENCHMARKS.md"))
    ap.add_argument("--markdown-only", action="store_true", help="rewrite BENCHMARKS.md from the JSON files")
    args = ap.parse_args()
    results = Path(args.out)
    results.mkdir(parents=True, exist_ok=True)
    if not args.markdown_only:
        only = [x.strip() for x in args.only.split(",") if x.strip()]
        m = machine()
        if "machine" in only:  # the page's machine line: left as it was by a run of other sections alone
            (results / "machine.json").write_text(json.dumps(stamp(m, m), indent=2))
        need_model = {"parts", "peer", "streaming", "registry", "flops"} & set(only)
        model = bundle = None
        if need_model:
            model, bundle = paper_model_and_bundle()
        frames = [jpeg(f) for f in drive_frames(240, size=(128, 128))]

        def section(name, fn):
            if name not in only:
                return
            t = time.perf_counter()
            print(f"== {name}", flush=True)
            payload = fn()
            payload["section_s"] = round(time.perf_counter() - t, 1)
            (results / f"{name}.json").write_text(json.dumps(stamp(payload, m), indent=2, default=float))

        section("gemm", lambda: gemm(args.quick))
        section("flops", lambda: {**__import__("flops").bundle_flops(bundle), "parameters": model.num_parameters(),
                                  "config": model.cfg.to_dict()})
        section("parts", lambda: parts(model, bundle, args.quick))
        section("streaming", lambda: streaming(bundle, frames, args.quick))
        section("peer", lambda: peer(model, bundle, frames, args.quick))
        section("slots", lambda: slots(frames, args.quick))
        section("registry", lambda: registry_figures(bundle, args.quick))
        section("training", lambda: training(0, args.quick))
        section("simulate", lambda: simulate(args.quick))
        section("tracker", lambda: tracker_served(args.quick, args.tracker_sessions))
    write_markdown(results, Path(args.markdown))
    print(f"wrote {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
