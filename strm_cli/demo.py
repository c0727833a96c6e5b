"""`strm demo`: the whole loop on one machine, from a simulated world to fixes streamed by a live service.

    simulate a small world (tiny preset)  ->  build the HDF5 dataset  ->  train a small STRM (smoke preset)
    ->  export the bundle (+ a satellite preview)  ->  start `strm serve` on loopback  ->  upload the bundle
    over gRPC  ->  stream the held-out drive over gRPC with the client library (live fixes)  ->  accuracy
    table (stream mode offline through strm.runtime, and the fixes the service returned, with the phone
    GPS and retrieval baselines) and the report folder with its plots.

Artifacts are cached under `CACHE/<key>/`, the key a hash of the configuration: a repeat run
reuses the world, the dataset, the trained model and the bundle and only serves, streams and
scores again. The service runs in a child process with a temporary registry and free ports,
and never imports torch (its exit report says so).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CACHE_VERSION = 2  # bump when the steps change what they write


@dataclass(frozen=True)
class DemoConfig:
    # Simulated days: the last is the test drive, outside the dataset; the one before it is held out of
    # training as the validation drive, on which export fits the served fix (5 training days: 5.4 m
    # against 9.9 m with 3).
    drives: int = 7
    duration_s: float = 300.0
    size: int = 64  # rendered video, FPP and GMP side
    seed: int = 0
    epochs: int | None = None  # at most; None: the smoke preset's 15
    # Training stops at this budget once min_epochs are done, so a loaded machine gets a
    # somewhat weaker model instead of a demo that takes several times as long.
    train_budget_s: float = 90.0
    min_epochs: int = 2
    stream_interval_s: float = 1.0
    t_max_m: float = 20.0

    @classmethod
    def quick(cls) -> DemoConfig:
        """A minute-scale variant for tests: six 150 s days (four to train on), the smoke preset's early
        stopping. With two training days of 90 s the served fix was of the place for one world seed in three;
        with these, for eight in eleven (bench/results/NOTES.md, 2026-12-25)."""
        return cls(drives=6, duration_s=150.0)

    def estimates_s(self) -> dict[str, float]:
        """Seconds per stage on an idle 2-core machine (measured for the default configuration,
        scaled by the frames each stage handles); the printed estimate also scales by the load."""
        days = self.drives * self.duration_s / (7 * 300.0)
        held_out = self.duration_s / 300.0
        # export fits the latent map and each tracker profile on the held-out drive's video; evaluation
        # and the stream run the tracker on every frame
        train = min(self.train_budget_s, (self.epochs or 15) * 13.0 * days) + 10.0
        return {"simulate": 10.0 * days, "dataset": 2.0 * days, "train": train,
                "export": 30.0 * held_out, "evaluate": 15.0 * held_out, "serve": 2.0, "upload": 2.0,
                "stream": 10.0 * held_out}

    def key(self) -> str:
        blob = json.dumps({**asdict(self), "v": CACHE_VERSION}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


def load_factor() -> float:
    """How many times slower than idle this machine runs now (1-minute load over its cores)."""
    try:
        return max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))
    except OSError:
        return 1.0


class Steps:
    """Timing, estimates and cache bookkeeping for the printed log."""

    def __init__(self, console, estimates_s: dict[str, float]):
        self.console = console
        self.say = console.print
        self.estimates_s = estimates_s
        self.times: dict[str, float] = {}
        self.estimated: dict[str, float] = {}  # seconds, scaled by the load, of the stages that ran
        self.cached: list[str] = []

    def run(self, name: str, done_marker: Path | None, fn, estimate: str | None = None, spinner: bool = False):
        """Run one stage: `estimate` names its entry in estimates_s; `spinner` shows a live
        status for a stage that draws no progress bar of its own."""
        if done_marker is not None and done_marker.exists():
            self.cached.append(name)
            self.say(f"[dim]· {name}: cached ({done_marker.parent})[/dim]")
            return None
        note = ""
        if estimate is not None:
            load = 1.0 if estimate == "train" else load_factor()  # training runs to its time budget
            seconds = self.estimates_s[estimate] * load
            self.estimated[name] = seconds
            note = f" [dim](est. {seconds:.0f} s{f' at load ×{load:.1f}' if load > 1.2 else ''})[/dim]"
        self.say(f"[bold cyan]▶ {name}[/bold cyan]{note}")
        t0 = time.perf_counter()
        if spinner and self.console.is_terminal:
            with self.console.status(name):
                out = fn()
        else:
            out = fn()
        self.times[name] = time.perf_counter() - t0
        if done_marker is not None:
            done_marker.write_text(json.dumps({"seconds": self.times[name]}))
        against = f" (est. {self.estimated[name]:.0f} s)" if name in self.estimated else ""
        self.say(f"[green]✓ {name}[/green] in {self.times[name]:.1f} s{against}")
        return out


# ----------------------------------------------------------------------------- the cached pipeline


def simulate_world(cfg: DemoConfig, world: Path) -> None:
    from strm.sim.simulate import SimConfig, simulate

    if world.exists():
        shutil.rmtree(world)
    simulate(world, SimConfig(preset="tiny", drives=cfg.drives, seed=cfg.seed, duration_s=cfg.duration_s,
                              size=(cfg.size, cfg.size)), overwrite=True)


def build(cfg: DemoConfig, world: Path, dataset: Path) -> None:
    """The dataset of every drive but the last (the test drive)."""
    from strm.data.pipeline import BuildConfig, build_dataset

    drives = sorted((world / "drives").iterdir())[:-1]
    build_dataset(world / "region", drives, dataset,
                  BuildConfig(fpp_size=(cfg.size, cfg.size), gmp_size_px=cfg.size)).render()


def train_model(cfg: DemoConfig, dataset: Path, run_dir: Path, validation: str) -> None:
    from strm.training.train import TrainConfig, train

    if run_dir.exists():
        shutil.rmtree(run_dir)
    train(TrainConfig(dataset=str(dataset), out=str(run_dir), preset="smoke", test_drives=[validation], seed=cfg.seed,
                      max_epochs=cfg.epochs, max_minutes=cfg.train_budget_s / 60.0, min_epochs=cfg.min_epochs))


def export(run_dir: Path, bundle: Path, region_dir: Path) -> None:
    from strm.bundle.manifest import read_manifest
    from strm.export.onnx_export import export_checkpoint
    from strm.export.preview import add_preview, render_region_preview

    export_checkpoint(run_dir / "best.safetensors", bundle, name="demo-town")
    b = read_manifest(bundle).region_bbox
    add_preview(bundle, render_region_preview(region_dir, (b.min_lat, b.min_lon, b.max_lat, b.max_lon)))


# ----------------------------------------------------------------------------- streaming and scoring


def served_result(offline, results):
    """A DriveResult with the service's fixes in place of the offline ones (same frames, same truth)."""
    from dataclasses import replace

    from strm.runtime.geo import geodesic_distance_m

    lat = np.array([r.fix.lat if r.ok else np.nan for r in results])
    lon = np.array([r.fix.lon if r.ok else np.nan for r in results])
    reported = np.array([r.fix.horizontal_accuracy_m if r.ok else np.nan for r in results])
    err = np.where(offline.scored, geodesic_distance_m(offline.rtk_lat, offline.rtk_lon, lat, lon), np.nan)
    return replace(offline, pred_lat=lat, pred_lon=lon, reported_m=reported,
                   warming=np.array([r.warming for r in results]), error_m=err, baselines={}, head_only=None, untracked=None,
                   samples=[])


# What each row of the demo's table is, by the start of its label.
ROW_NOTES = (
    ("transformer (served, gRPC)", "the fixes the live service streamed back for the same frames (must equal the row above)"),
    ("transformer (head only)", "the sequence model alone, before the latent map refines its fix"),
    ("transformer", "the exported bundle, streamed offline through strm.runtime: one fix per frame from the frames so far"),
    ("phone GPS", "the simulator's error model of a phone GPS on the same drive (not a phone)"),
    ("retrieval (k-average)", "the k most similar training frames by encoder mu, anywhere, averaged; no sequence"),
    ("retrieval (place descriptor)", "the most similar training frame by the place descriptor, anywhere; no sequence"),
    ("retrieval", "the single most similar training frame by encoder mu, anywhere in the region; no sequence"),
    ("thumbnail NN (below", "the training frame whose grey 32-pixel thumbnail below the top quarter correlates best"),
    ("thumbnail NN", "the training frame whose grey 32-pixel thumbnail correlates best: a model-free baseline"),
)


def row_notes(labels) -> list[str]:
    """One line per row of the table, saying what it measures."""
    lines = []
    for label in labels:
        note = next((text for start, text in ROW_NOTES if label.startswith(start)), None)
        if note is not None:
            lines.append(f"  {label}: {note}")
    return ["rows:", *lines] if lines else []


def run_demo(cfg: DemoConfig, cache_root: Path, out: Path | None = None, fresh: bool = False, console=None,
             keep_serving: bool = False) -> dict:
    from rich.console import Console

    console = console or Console()
    say = console.print
    t_start = time.perf_counter()
    root = Path(cache_root) / cfg.key()
    if fresh and root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    world, dataset, run_dir, bundle = root / "world", root / "dataset.h5", root / "run", root / "bundle"
    report = Path(out) if out else root / "report"
    steps = Steps(console, cfg.estimates_s())
    say(f"[bold]strm demo[/bold]: {cfg.drives} simulated drives × {cfg.duration_s:.0f} s at {cfg.size}px, "
        f"smoke-preset model (training budget {cfg.train_budget_s:.0f} s, at least {cfg.min_epochs} epochs); "
        f"cache {root}")

    steps.run("simulate the world", root / "world.done", lambda: simulate_world(cfg, world), "simulate")
    drives = sorted((world / "drives").iterdir())
    held, validation = drives[-1], drives[-2]
    steps.run("build the dataset", root / "dataset.done", lambda: build(cfg, world, dataset), "dataset")
    steps.run(f"train (validation: {validation.name}; test: {held.name})", root / "train.done",
              lambda: train_model(cfg, dataset, run_dir, validation.name),
              "train")
    steps.run("export the bundle", root / "bundle.done", lambda: export(run_dir, bundle, world / "region"), "export",
              spinner=True)

    from service.testing import LiveKeys, LiveServer
    from strm.data.drive import iter_frames, load_drive
    from strm.data.sync import stream_frames
    from strm.evaluation.evaluate import ModelRun, ModelSource, evaluate_models
    from strm.evaluation.report import table, verdict, write_report
    from strm_cli.commands.stream import stream_with_display
    from strm_client import Client, Frame
    from strm_client.frames import encode_rgb

    runs = steps.run("stream-mode evaluation through strm.runtime", None, lambda: evaluate_models(
        {"transformer": [ModelSource(str(bundle), bundle, {})]}, [held], stream_interval_s=cfg.stream_interval_s,
        dataset=str(dataset), retrieval=True), "evaluate")

    tmp = Path(tempfile.mkdtemp(prefix="strm-demo-"))
    # `strm serve` in a child process on loopback, with a temporary registry and fresh API keys.
    service = LiveServer(tmp, keys=LiveKeys.fresh("demo", principal_prefix="demo-"), name="serve",
                         settings={"session_backend": "memory"}, command=[sys.executable, "-m", "strm_cli", "serve"])
    try:
        steps.run("start strm serve on loopback", None, lambda: service.start(timeout=120), "serve", spinner=True)
        say(f"  REST {service.rest}  gRPC {service.grpc}  operator page {service.rest}/", soft_wrap=True)
        with Client(service.grpc, api_key=service.admin_key) as admin:
            model = steps.run("upload the bundle over gRPC", None, lambda: admin.upload_model(bundle, aliases=["production"]),
                              "upload", spinner=True)
        r = model.region
        say(f"  registered {model.ref} ({', '.join(model.aliases)}), region lat {r.min_lat:.5f}..{r.max_lat:.5f} "
            f"lon {r.min_lon:.5f}..{r.max_lon:.5f}", soft_wrap=True)

        drive = load_drive(held)
        wanted, times = stream_frames(drive, cfg.stream_interval_s)

        def frames():
            for (_, rgb), t in zip(iter_frames(drive.video, wanted), times):
                data, enc, w, h = encode_rgb(rgb, "png")  # lossless: the served fixes must match offline ones
                yield Frame(float(t), data, enc, w, h)

        centre = ((model.region.min_lat + model.region.max_lat) / 2, (model.region.min_lon + model.region.max_lon) / 2)
        with Client(service.grpc, api_key=service.client_key) as client:
            stream = client.stream(frames(), prior=centre, gmp="every_n", gmp_every_n=30)
            results = steps.run(f"stream {held.name} over gRPC ({len(times)} frames)", None,
                                lambda: stream_with_display(stream, len(times), quiet=False, print_every=max(1, len(times) // 12),
                                                            console=console), "stream")
        exit_report = {} if keep_serving else service.stop(raise_on_timeout=False)
    except BaseException:
        service.stop(raise_on_timeout=False)
        raise

    offline = runs[0].results[0]
    served = ModelRun("transformer (served, gRPC)", service.grpc, bundle, [served_result(offline, results)])
    from strm.runtime.geo import geodesic_distance_m

    gap = float(np.nanmax(geodesic_distance_m(served.results[0].pred_lat, served.results[0].pred_lon,
                                              offline.pred_lat, offline.pred_lon)))
    metrics = write_report(report, [*runs, served], world / "region", t_max_m=cfg.t_max_m,
                           extra={"demo": {**asdict(cfg), "key": cfg.key(), "served_session": stream.session_id,
                                           "served_vs_offline_max_m": float(gap)}})
    total = time.perf_counter() - t_start
    console.file.flush()
    print("\n" + table(metrics["methods"], cfg.t_max_m), flush=True)  # plain: a markdown table must not wrap
    for line in row_notes(metrics["methods"]):
        say(line, soft_wrap=True, highlight=False)
    served_label, phone = served.label, next((k for k in metrics["methods"] if k.startswith("phone GPS")), None)
    if phone is not None:
        say(verdict(metrics["methods"], served_label, phone), soft_wrap=True, highlight=False)
    say(f"report: {report}/report.md (lpc.png, deviation.png, tracks.png, gmp_grid.png, metrics.json)", soft_wrap=True)
    estimate = sum(steps.estimated.values())
    say(f"total {total:.1f} s against an estimate of {estimate:.0f} s"
        + (f" (cached: {', '.join(steps.cached)})" if steps.cached else ""), soft_wrap=True)
    if keep_serving:
        # The key goes into the page's API key field, never into a URL (logs, history, Referer keep URLs).
        say(f"\n[bold]operator page: {service.rest}/[/bold] (Ctrl-C stops the service)\n"
            f"API key for its 'API key' field: {service.client_key}", soft_wrap=True)
        def _stop(*_):
            raise KeyboardInterrupt

        previous = signal.signal(signal.SIGTERM, _stop)
        try:
            if service.proc is not None:  # started above
                service.proc.wait()
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGTERM, previous)
        exit_report = service.stop(raise_on_timeout=False)
    say(f"served fixes vs offline stream mode: max difference {gap:.3f} m over {len(results)} frames; "
        f"the serving process imported torch: {exit_report.get('torch_imported')}", soft_wrap=True)
    shutil.rmtree(tmp, ignore_errors=True)
    return {"metrics": metrics, "report": str(report), "seconds": total, "cached": steps.cached,
            "served_vs_offline_max_m": float(gap), "torch_imported": exit_report.get("torch_imported"),
            "session_id": stream.session_id, "results": len(results)}
