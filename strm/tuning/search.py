"""`strm tune`: TPE (Optuna, through Ray Tune's OptunaSearch) over a YAML space, ASHA stopping poor
trials on the validation loss each epoch reports, on a local Ray (by default) or a cluster."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from strm.tuning.space import SERVING_PARAMS, load_space, to_ray
from strm.tuning.trial import SCORES, TrialSettings, run_trial

EXPERIMENT = "search"  # TUNE_DIR/search: Ray Tune's experiment (trials, checkpoints, searcher state)
MODES = {"median_m": "min", "auc": "max"}
ASHA_REDUCTION = 3


STOP_ON = ("val_loss", "score")


def asha_settings(settings: SearchSettings, max_epochs: int) -> dict:
    """ASHA's arguments. It compares the trials at its rungs by their validation loss, or with
    `stop_on` "score" by the search's objective itself: every trial is scored at each rung, and the
    served fix can part ways with the loss (a configuration's map and tracker settings never touch it)."""
    if settings.stop_on not in STOP_ON:
        raise SearchError(f"--stop-on must be one of {list(STOP_ON)}, got {settings.stop_on!r}")
    metric, mode = ("val_loss", "min") if settings.stop_on == "val_loss" else (settings.metric, MODES[settings.metric])
    return {"metric": metric, "mode": mode, "time_attr": "training_iteration",
            "grace_period": min(settings.grace_epochs, max_epochs), "max_t": max_epochs,
            "reduction_factor": ASHA_REDUCTION}


def asha_rungs(grace_epochs: int, max_epochs: int, reduction: int = ASHA_REDUCTION) -> tuple[int, ...]:
    """The epochs at which ASHA may stop a trial: grace, grace x reduction, ... below max_epochs."""
    rungs = []
    epoch = max(1, grace_epochs)
    while epoch < max_epochs:
        rungs.append(epoch)
        epoch *= reduction
    return tuple(rungs)


class SearchError(ValueError):
    """A search that cannot start (or resume); the message says what to change."""


@dataclass(frozen=True)
class SearchSettings:
    dataset: str
    out: str
    val_drive_dirs: tuple[str, ...]
    space_path: str | None = None
    test_drives: tuple[str, ...] = ()
    samples: int = 20  # configurations
    seeds: int = 5  # per configuration
    metric: str = "median_m"  # or "auc"
    score: str = "served"  # or "head" (strm.tuning.trial.SCORES)
    tracker: bool | None = None  # the served score's tracker (None: when the dataset has a camera, as export)
    subsample: float = 0.1
    cell_m: float = 50.0
    subsample_seed: int = 0
    search_seed: int = 0
    threads_per_trial: int = 1
    cpus: int | None = None  # local Ray's CPUs (default: every core)
    max_concurrent: int | None = None  # default: cpus // threads_per_trial
    address: str | None = None  # an existing Ray cluster ("auto", "ray://host:10001")
    resume: bool = False
    budget_minutes: float | None = None
    trial_minutes: float | None = None
    max_epochs: int | None = None
    grace_epochs: int = 2
    eval_every: int = 0  # extra scores every N epochs; a trial is always scored at ASHA's rungs and its end
    stop_on: str = "val_loss"  # what ASHA compares at its rungs: "val_loss", or "score" (the objective)
    stream_interval_s: float = 1.0
    progress: bool = True


def prepare_subsample(settings: SearchSettings, held_out: tuple[str, ...]) -> dict:
    """The stratified subsample of the training frames, written to TUNE_DIR/subsample.json (read back on
    --resume, so that a resumed search trains on the same frames)."""
    from strm.data.dataset import DriveDataset
    from strm.data.splits import TEST, TRAIN, stratified_anchors

    path = Path(settings.out) / "subsample.json"
    if settings.resume and path.is_file():
        return json.loads(path.read_text())
    data = DriveDataset(settings.dataset)
    drive = np.asarray(data.drive)
    held = [i for i, name in enumerate(data.drives) if name in held_out]
    roles = np.where(np.isin(drive, held), TEST, TRAIN)
    anchors = stratified_anchors(data.lat, data.lon, drive, roles, settings.subsample, settings.cell_m,
                                 settings.subsample_seed)
    per_drive = {name: {"frames": int(np.sum((drive == i) & (roles == TRAIN))),
                        "kept": int(np.sum(drive[anchors] == i))} for i, name in enumerate(data.drives)
                 if i not in held}
    info = {"fraction": settings.subsample, "cell_m": settings.cell_m, "seed": settings.subsample_seed,
            "rule": "per stratum (drive x square cell), round(fraction x frames), at least one; a window trains "
                    "when its newest frame is kept", "held_out_drives": list(held_out),
            "training_frames": int(np.sum(roles == TRAIN)), "kept_frames": int(len(anchors)),
            "per_drive": per_drive, "anchors": anchors.tolist()}
    path.write_text(json.dumps(info, indent=1))
    return info


def held_out_drives(settings: SearchSettings) -> tuple[str, ...]:
    """The dataset's drives no trial trains on: the test drives and the validation drives it holds."""
    from strm.data.dataset import DriveDataset

    names = list(DriveDataset(settings.dataset).drives)
    unknown = [d for d in settings.test_drives if d not in names]
    if unknown:
        raise SearchError(f"--test-drives {unknown} are not drives of {settings.dataset} ({names})")
    val_names = [Path(d).name for d in settings.val_drive_dirs]
    return tuple(dict.fromkeys([*settings.test_drives, *[n for n in val_names if n in names]]))


# What a resumed search must share with the search it goes on with (the rest: budgets, display, CPUs).
FIXED_ON_RESUME = ("dataset", "val_drive_dirs", "space_path", "test_drives", "seeds", "metric", "score", "tracker", "stop_on",
                   "subsample", "cell_m", "subsample_seed", "max_epochs", "eval_every", "stream_interval_s", "threads_per_trial")


def _check_resumed_settings(settings: SearchSettings, saved_path: Path) -> None:
    if not saved_path.is_file():
        return
    saved = json.loads(saved_path.read_text())
    now = json.loads(json.dumps(asdict(settings)))  # tuples as lists, as they were saved
    changed = [name for name in FIXED_ON_RESUME if name in saved and saved[name] != now[name]]
    if changed:
        raise SearchError(f"--resume: {', '.join(changed)} differ from the search in {saved_path.parent} "
                          f"({', '.join(f'{n}={saved[n]!r}' for n in changed)}); resume with the same values")


def run_search(settings: SearchSettings):
    """Run (or resume) the search; returns Ray Tune's ResultGrid. strm.tuning.report writes the outputs."""
    import ray
    from ray import tune
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.optuna import OptunaSearch

    from strm.training.train import PRESETS
    from strm.tuning.scheduler import STOPPED_FILE, RecordingASHA

    if settings.metric not in MODES:
        raise SearchError(f"--metric must be one of {sorted(MODES)}, got {settings.metric!r}")
    if settings.score not in SCORES:
        raise SearchError(f"--score must be one of {list(SCORES)}, got {settings.score!r}")
    if not settings.val_drive_dirs:
        raise SearchError("a search scores configurations on validation drives: give --val-drives")
    for d in settings.val_drive_dirs:
        if not Path(d).is_dir():
            raise SearchError(f"--val-drives: {d} is not a drive folder")
    out = Path(settings.out).resolve()
    experiment = out / EXPERIMENT
    if settings.resume and not tune.Tuner.can_restore(str(experiment)):
        raise SearchError(f"--resume: {experiment} holds no search to resume")
    if not settings.resume and experiment.exists():
        raise SearchError(f"{experiment} already holds a search: --resume to go on, or another --out")
    out.mkdir(parents=True, exist_ok=True)
    if settings.resume:
        _check_resumed_settings(settings, out / "settings.json")
    space = load_space(settings.space_path)
    serving = [p.name for p in space.params if p.name in SERVING_PARAMS]
    if serving and settings.score == "head":
        raise SearchError(f"{space.source}: {serving} set the served fix's latent map or tracker, which --score head "
                          "never streams: score served, or leave them out")
    tracked = [name for name in serving if name.startswith("tracker.")]
    if tracked and settings.tracker is False:
        raise SearchError(f"{space.source}: {tracked} set the tracker, which --no-tracker leaves out of the served "
                          "fix: drop one or the other")
    (out / "space.json").write_text(json.dumps(space._asdict(), indent=1, default=list))
    held = held_out_drives(settings)
    subsample = prepare_subsample(settings, held)
    (out / "settings.json").write_text(json.dumps(asdict(settings), indent=1))
    max_epochs = settings.max_epochs or PRESETS[space.base.get("preset", "medium")]["train"]["max_epochs"]

    trial_settings = TrialSettings(
        dataset=str(Path(settings.dataset).resolve()), space=space, seeds=tuple(range(settings.seeds)),
        val_drive_dirs=tuple(str(Path(d).resolve()) for d in settings.val_drive_dirs), held_out=held,
        anchors=tuple(subsample["anchors"]) if settings.subsample < 1 else None,
        threads=settings.threads_per_trial, eval_every=settings.eval_every,
        score_epochs=asha_rungs(min(settings.grace_epochs, max_epochs), max_epochs), max_epochs=settings.max_epochs,
        trial_minutes=settings.trial_minutes, stream_interval_s=settings.stream_interval_s, score=settings.score,
        tracker=settings.tracker)
    # Every trial checkpoints each epoch, by design (num_to_keep=1): Ray's warning about it is noise here.
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    if not ray.is_initialized():
        if settings.address:
            ray.init(address=settings.address, log_to_driver=False)
        else:
            cpus = settings.cpus or os.cpu_count() or 1
            ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"OMP_NUM_THREADS": str(settings.threads_per_trial)}})
    cpus = int(ray.cluster_resources().get("CPU", 1))
    concurrent = settings.max_concurrent or max(1, cpus // settings.threads_per_trial)
    trainable = tune.with_resources(tune.with_parameters(run_trial, settings=trial_settings),
                                    {"cpu": settings.threads_per_trial})
    callbacks: list[tune.Callback] = []
    if settings.progress:
        from strm.tuning.progress import TrialTable

        callbacks.append(TrialTable([p.name for p in space.params if p.kind != "fixed"], settings.metric,
                                    settings.samples))
    run_config = tune.RunConfig(
        name=EXPERIMENT, storage_path=str(out), verbose=0, callbacks=callbacks,
        failure_config=tune.FailureConfig(max_failures=0, fail_fast=False),
        checkpoint_config=tune.CheckpointConfig(num_to_keep=1))
    if settings.resume:
        tuner = tune.Tuner.restore(str(experiment), trainable, resume_unfinished=True, resume_errored=False,
                                   restart_errored=False)
    else:
        searcher = ConcurrencyLimiter(
            OptunaSearch(metric=settings.metric, mode=MODES[settings.metric],
                         points_to_evaluate=list(space.initial) or None, seed=settings.search_seed),
            max_concurrent=concurrent)
        scheduler = RecordingASHA(out / STOPPED_FILE, **asha_settings(settings, max_epochs))
        tune_config = tune.TuneConfig(search_alg=searcher, scheduler=scheduler, num_samples=settings.samples,
                                      time_budget_s=settings.budget_minutes * 60 if settings.budget_minutes else None)
        tuner = tune.Tuner(trainable, param_space=to_ray(space), tune_config=tune_config, run_config=run_config)
    return tuner.fit(), space, subsample
