"""One trial of `strm tune`: a configuration trained with N seeds in lock-step (the `strm train` loop,
one epoch at a time), reported to Ray Tune after every epoch and scored on the validation drives as a
stream, through strm.runtime, the way the service serves it."""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from strm.tuning.space import SearchSpace, trial_config

# The metrics every report carries; the objective is median_m or auc, ASHA watches val_loss.
METRICS = ("val_loss", "median_m", "auc")
# What a configuration is scored by: the fix the service serves (the head, refined and tracked over the
# latent map of the training frames), or the head's own fix.
SCORES = ("served", "head")
TRIAL_STATE = "trial.json"


@dataclass(frozen=True)
class TrialSettings:
    """What every trial of one search shares."""
    dataset: str
    space: SearchSpace
    seeds: tuple[int, ...]
    val_drive_dirs: tuple[str, ...]  # raw drive folders, streamed to score a configuration
    held_out: tuple[str, ...]  # dataset drives no trial trains on: the validation drives and any test drive
    anchors: tuple[int, ...] | None  # the stratified subsample's frames (strm.data.splits.stratified_anchors)
    threads: int = 1
    eval_every: int = 0  # also score every N epochs (0: only at score_epochs and at the end)
    score_epochs: tuple[int, ...] = ()  # the epochs ASHA judges a trial at: a trial it stops there has a score
    max_epochs: int | None = None
    trial_minutes: float | None = None
    stream_interval_s: float = 1.0
    t_max_m: float = 20.0
    score: str = "served"
    tracker: bool | None = None  # the served score's tracker: None when the dataset has a camera, as export


def score_checkpoint(checkpoint: Path, bundle_dir: Path, drives: Sequence, stream_interval_s: float,
                     t_max_m: float, threads: int, score: str = "served", dataset: str | None = None,
                     tracker: bool | None = None) -> dict:
    """Export the checkpoint and stream the validation drives through strm.runtime: the median error and
    the LPC AUC over their pooled fixes.

    `score` "served" exports what `strm export` would, less its calibration: the latent map of the
    dataset's frames outside the held-out drives, and the tracker when the dataset has a camera (`tracker`
    None; True or False, as `strm export --tracker / --no-tracker`), at the settings the trial's
    configuration fixed (its tracker.NAME and map.NAME parameters) and otherwise the defaults; nothing
    is fitted on the drives that score the trial. "head" exports the head alone."""
    from strm.evaluation.evaluate import environment_diagonal_m, pooled, stream_drive
    from strm.evaluation.metrics import summarise
    from strm.export.onnx_export import export_checkpoint
    from strm.runtime import Runtime

    if score not in SCORES:
        raise ValueError(f"score must be one of {SCORES}, got {score!r}")
    shutil.rmtree(bundle_dir, ignore_errors=True)
    if score == "served":
        export_checkpoint(checkpoint, bundle_dir, name="tune", dataset=dataset, calibrate=False, tracker=tracker)
    else:
        export_checkpoint(checkpoint, bundle_dir, name="tune", latent_map=False, tracker=False)
    runtime = Runtime(bundle_dir, intra_op_threads=threads)
    results = [stream_drive(runtime, drive, stream_interval_s=stream_interval_s, n_samples=0) for drive in drives]
    summary = summarise(pooled(results), environment_diagonal_m(results), t_max_m)
    if summary.n == 0 or not math.isfinite(summary.median_m):
        raise RuntimeError("the validation drives gave no scored fix (too short for the model's window?)")
    return {"median_m": summary.median_m, "auc": summary.auc, "fixes": summary.n}


def mean_and_spread(values: Sequence[float]) -> tuple[float, float]:
    """The mean and the sample standard deviation (0 for one value)."""
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def run_trial(config: dict, settings: TrialSettings) -> None:
    """Ray Tune's function trainable (tune.with_parameters(run_trial, settings=...))."""
    import torch
    from ray import tune

    from strm.data.drive import load_drive
    from strm.training.train import PreloadedDataset, Trainer

    torch.set_num_threads(settings.threads)
    work = Path(tempfile.mkdtemp(prefix="strm-trial-"))
    state: dict[str, Any] = {"scores": {}, "scored_epoch": {}, "wall_s": 0.0}
    restored = tune.get_checkpoint()
    if restored is not None:
        with restored.as_directory() as saved:
            shutil.copytree(saved, work, dirs_exist_ok=True)
        state = json.loads((work / TRIAL_STATE).read_text())
    started = time.perf_counter() - state["wall_s"]
    data = PreloadedDataset(settings.dataset)
    drives = [load_drive(d) for d in settings.val_drive_dirs]
    fields: dict[str, Any] = dict(dataset=settings.dataset, test_drives=settings.held_out,
                                  train_anchors=settings.anchors)
    if settings.max_epochs is not None:
        fields["max_epochs"] = settings.max_epochs
    if settings.trial_minutes is not None:
        fields["max_minutes"] = settings.trial_minutes
    trainers = []
    for seed in settings.seeds:
        out = work / f"seed-{seed}"
        cfg = trial_config(settings.space, config, out=str(out), seed=seed,
                           resume=(out / "last.state.pt").is_file(), **fields)
        trainers.append(Trainer(cfg, data=data))
    try:
        while True:
            for trainer in trainers:
                if not trainer.done:
                    trainer.run_epoch()
            finished = all(t.done for t in trainers)
            epoch = max(t.state["epoch"] for t in trainers)
            if finished:
                for trainer in trainers:
                    trainer.finish()
            if _scores_now(settings, epoch, finished):
                for seed, trainer in zip(settings.seeds, trainers):
                    best_epoch = _best_epoch(trainer)
                    if finished or state["scored_epoch"].get(str(seed)) != best_epoch:
                        state["scores"][str(seed)] = score_checkpoint(
                            trainer.out_dir / "best.safetensors", work / f"bundle-{seed}", drives,
                            settings.stream_interval_s, settings.t_max_m, settings.threads,
                            settings.score, settings.dataset, settings.tracker)
                        state["scored_epoch"][str(seed)] = best_epoch
            state["wall_s"] = time.perf_counter() - started
            metrics = _metrics(trainers, state, epoch, finished)
            (work / TRIAL_STATE).write_text(json.dumps(state))
            checkpoint_dir = _checkpoint_dir(work, finished)
            tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(str(checkpoint_dir)))
            shutil.rmtree(checkpoint_dir, ignore_errors=True)
            if finished:
                return
    finally:
        for trainer in trainers:
            trainer.close()
        shutil.rmtree(work, ignore_errors=True)


def _scores_now(settings: TrialSettings, epoch: int, finished: bool) -> bool:
    """Whether this epoch's report carries a fresh score. A served score streams the validation drives
    (about a minute a seed), so a trial is scored only where its score can be its last: at the end, and at
    the epochs where ASHA may stop it."""
    return (finished or epoch in settings.score_epochs
            or (settings.eval_every > 0 and epoch % settings.eval_every == 0))


def _best_epoch(trainer) -> int:
    """The epoch of the trainer's best.safetensors (its lowest validation loss so far)."""
    lines = (trainer.out_dir / "metrics.jsonl").read_text().splitlines()
    best = [json.loads(line)["epoch"] for line in lines if json.loads(line).get("best")]
    return best[-1] if best else -1


def _metrics(trainers, state: dict, epoch: int, finished: bool) -> dict:
    val_loss, val_spread = mean_and_spread([t.state["best_val"] for t in trainers])
    scores = list(state["scores"].values())
    nan = (math.nan, math.nan)  # not scored yet: Optuna counts a trial that ends so as failed
    median, median_spread = mean_and_spread([s["median_m"] for s in scores]) if scores else nan
    auc, auc_spread = mean_and_spread([s["auc"] for s in scores]) if scores else nan
    return {"val_loss": val_loss, "val_loss_std": val_spread, "median_m": median, "median_m_std": median_spread,
            "median_m_seeds": [s["median_m"] for s in scores], "auc": auc, "auc_std": auc_spread,
            "auc_seeds": [s["auc"] for s in scores], "epochs": epoch, "wall_s": round(state["wall_s"], 1),
            "parameters": trainers[0].model.num_parameters(), "seeds": len(trainers),
            "stop_reasons": ",".join(sorted({t.stop_reason or "running" for t in trainers})), "trial_finished": finished}


def _checkpoint_dir(work: Path, finished: bool) -> Path:
    """What a trial needs to go on (each seed's run directory and trial.json), in a fresh folder for Ray to
    persist. A finished trial keeps only each seed's best checkpoint and logs."""
    out = Path(tempfile.mkdtemp(prefix="strm-trial-ckpt-"))
    shutil.copy2(work / TRIAL_STATE, out / TRIAL_STATE)
    for seed_dir in sorted(work.glob("seed-*")):
        keep: tuple[str, ...] = ("best.safetensors", "metrics.jsonl", "config.json", "summary.json")
        if not finished:
            keep += ("last.safetensors", "last.state.pt")
        (out / seed_dir.name).mkdir()
        for name in keep:
            if (seed_dir / name).is_file():
                shutil.copy2(seed_dir / name, out / seed_dir.name / name)
    return out
