"""Issue 18: `strm tune`, the paper's search on Ray Tune (OptunaSearch's TPE, ASHA), on a local Ray.

The search tests run the real thing: `strm tune` in a subprocess starts a local Ray, trials train with the
`strm train` loop and are scored by streaming a validation drive's video through strm.runtime."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from strm.data.splits import TEST, TRAIN, stratified_anchors
from strm.training.train import TrainConfig
from strm.tuning.space import SearchSpaceError, parse_space, trial_config

pytestmark = pytest.mark.e2e  # Ray

REPO = Path(__file__).resolve().parents[2]
STRM = [sys.executable, "-m", "strm_cli"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def run(args, timeout=600, ok=True):
    out = subprocess.run([*STRM, *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=REPO, env=ENV)
    if ok:
        assert out.returncode == 0, f"strm {' '.join(map(str, args))} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out


# ----------------------------------------------------------------------------- the space and the subsample


def test_the_space_names_fields_and_kinds_and_says_which_entry_is_wrong():
    space = parse_space({"base": {"preset": "smoke"}, "params": {
        "lr": {"loguniform": [1e-4, 1e-2]}, "n_layer": {"randint": [1, 3]}, "window_mode": {"choice": ["sliding", "slots"]},
        "d_model": 64}, "initial": [{"lr": 1e-3, "n_layer": 2, "window_mode": "slots", "d_model": 64}]})
    assert [p.kind for p in space.params] == ["loguniform", "randint", "choice", "fixed"]
    # the searcher is given the searched parameters of an initial point: a fixed one is in every trial
    assert space.initial == ({"lr": 1e-3, "n_layer": 2, "window_mode": "slots"},)
    cfg = trial_config(space, {"lr": 2e-3, "n_layer": 3, "window_mode": "slots", "d_model": 64}, dataset="d", out="o")
    assert (cfg.preset, cfg.lr, cfg.window_mode) == ("smoke", 2e-3, "slots")
    assert cfg.model_overrides == {"n_layer": 3, "d_model": 64} and cfg.serving == {}
    # the served fix's settings: tracker.NAME and map.NAME, into the configuration's "serving"
    served = parse_space({"params": {"tracker.particles": {"choice": [100, 200]}, "map.descriptor": "thumbnail",
                                     "lr": 1e-3}})
    point = {"tracker.particles": 200, "map.descriptor": "thumbnail", "lr": 1e-3}
    assert trial_config(served, point, dataset="d", out="o").serving == {"tracker": {"particles": 200},
                                                                          "map": {"descriptor": "thumbnail"}}
    from strm.tuning.space import best_config_document

    doc = best_config_document(served, point)
    assert doc["serving"] == {"tracker": {"particles": 200}, "map": {"descriptor": "thumbnail"}}
    assert "serving" not in best_config_document(space, {"lr": 2e-3})
    bad = [({"params": {"learning_rate": {"uniform": [0, 1]}}}, "params.learning_rate: not a searchable"),
           ({"params": {"lr": {"loguniform": [0, 1]}}}, "positive low end"),
           ({"params": {"lr": {"uniform": [1, 0]}}}, "low < high"),
           ({"params": {"lr": {"normal": [0, 1]}}}, "wants one of"),
           ({"params": {"n_layer": {"randint": [1.5, 3]}}}, "randint wants integers"),
           ({"params": {"lr": 1e-3}, "initial": [{"seq_len": 8}]}, "initial[0]: ['seq_len']"),
           ({"params": {"lr": {"uniform": [0.1, 1]}, "d_model": 64}, "initial": [{"lr": 0.5, "d_model": 32}]},
            "initial[0]: ['d_model'] differ from the space's fixed value(s) {'d_model': 64}"),
           ({"params": {"lr": {"uniform": [0.1, 1]}, "n_head": {"choice": [2, 4]}}, "initial": [{"lr": 0.5}]},
            "initial[0]: wants a value for every searched parameter; missing ['n_head']"),
           ({"params": {"lr": 1e-3}, "base": {"preset": "huge"}}, "base.preset"),
           ({"params": {}}, "non-empty 'params'"),
           ({"params": {"tracker.bogus": 3}}, "params.tracker.bogus: not a searchable"),
           ({"params": {"map.file": "x.npz"}}, "params.map.file: not a searchable"),
           ({"params": {"tracker.radius_scale": 2.0}}, "params.tracker.radius_scale: not a searchable")]
    for doc, message in bad:
        with pytest.raises(SearchSpaceError, match=re.escape(message)):
            parse_space(doc, "space.yaml")


@pytest.mark.parametrize("fields, message", [
    ({"score": "head"}, r"\['tracker.particles'\] set the served fix's latent map or tracker"),
    ({"tracker": False}, r"\['tracker.particles'\] set the tracker, which --no-tracker leaves out"),
])
def test_a_search_refuses_tracker_settings_that_its_score_never_streams(tmp_path, fields, message):
    from strm.tuning.search import SearchError, SearchSettings, run_search

    drive = tmp_path / "drive_009"
    drive.mkdir()
    space = tmp_path / "space.yaml"
    space.write_text("params:\n  lr: {loguniform: [1.0e-3, 5.0e-3]}\n  tracker.particles: {choice: [100, 200]}\n")
    settings = SearchSettings(dataset=str(tmp_path / "ds.h5"), out=str(tmp_path / "tune"), val_drive_dirs=(str(drive),),
                              space_path=str(space), **fields)
    with pytest.raises(SearchError, match=message):
        run_search(settings)
    assert not (tmp_path / "tune" / "search").exists()


def test_the_default_space_covers_the_papers_parameters():
    from strm.tuning.space import load_space

    space = load_space()
    names = {p.name for p in space.params}
    assert {"lr", "seq_len", "frame_interval_s", "latent_dim", "d_model", "n_head", "n_layer"} <= names
    assert {"map.descriptor", "tracker.particles"} <= names  # the options added since: descriptor and filter
    assert space.initial and set(space.initial[0]) <= names


def test_the_stratified_subsample_keeps_every_drive_and_cell_and_never_a_held_out_frame():
    rng = np.random.default_rng(0)
    n = 6000
    drive = np.repeat([0, 1, 2], n // 3)
    lat = 37.0 + rng.uniform(0, 0.004, n)  # ~450 m x 350 m: about 70 cells of 50 m
    lon = -122.0 + rng.uniform(0, 0.004, n)
    lat[:5] = 37.01  # a far corner visited by five frames only: still in the subsample
    roles = np.where(drive == 2, TEST, TRAIN)
    kept = stratified_anchors(lat, lon, drive, roles, fraction=0.1, cell_m=50.0, seed=3)
    assert np.all(roles[kept] == TRAIN) and len(np.unique(kept)) == len(kept)
    assert 0.09 * 4000 < len(kept) < 0.13 * 4000
    assert set(drive[kept]) == {0, 1} and np.any(kept < 5)

    def cells(idx):
        return {(d, int((a - 37.0) * 111320 // 50), int((o + 122.0) * 111320 * np.cos(np.radians(37.0)) // 50))
                for d, a, o in zip(drive[idx], lat[idx], lon[idx])}

    train = np.flatnonzero(roles == TRAIN)
    assert cells(kept) == cells(train)
    assert np.array_equal(kept, stratified_anchors(lat, lon, drive, roles, 0.1, 50.0, seed=3))
    with pytest.raises(ValueError, match="fraction"):
        stratified_anchors(lat, lon, drive, roles, fraction=0.0)


def test_a_configuration_file_trains_with_the_command_lines_flags_winning(tmp_path):
    path = tmp_path / "best.json"
    path.write_text(json.dumps({"train": {"preset": "smoke", "lr": 0.004, "window_mode": "slots"},
                                "model": {"d_model": 32, "n_head": 2}, "search": {"score": 1.0}}))
    cfg = TrainConfig.from_file(path, dataset="d.h5", out="run", lr=0.001)
    assert (cfg.preset, cfg.lr, cfg.window_mode, cfg.model_overrides) == ("smoke", 0.001, "slots",
                                                                          {"d_model": 32, "n_head": 2})
    assert cfg.serving == {}
    path.write_text(json.dumps({"train": {"preset": "smoke"}, "serving": {"tracker": {"particles": 300},
                                                                       "map": {"k": 2, "descriptor": "mu"}}}))
    assert TrainConfig.from_file(path, dataset="d.h5", out="run").serving == {"tracker": {"particles": 300},
                                                                            "map": {"k": 2, "descriptor": "mu"}}
    for doc, message in [({"train": {"learning_rate": 1}}, "unknown training field"),
                         ({"model": {"fpp_size": [64, 64]}}, "data-given model field"),
                         ({"serving": {"tracker": {"particles": 3}}}, "serving.tracker: particles: Input should be"),
                         ({"serving": {"map": {"radius_scale": 2.0}}}, r"serving.map: unknown or fitted field\(s\) \['radius_scale'\]"),
                         ({"serving": {"filter": {}}}, "wants an object with 'tracker' and/or 'map'"),
                         ([1, 2], "wants an object")]:
        path.write_text(json.dumps(doc))
        with pytest.raises(ValueError, match=message):
            TrainConfig.from_file(path, dataset="d.h5", out="run")


# ----------------------------------------------------------------------------- why a trial did not finish


def test_asha_records_the_trials_it_stops_and_decides_as_plain_asha(tmp_path):
    from ray.tune.experiment import Trial
    from ray.tune.schedulers import ASHAScheduler

    from strm.tuning.scheduler import RecordingASHA, read_stopped

    kwargs = dict(metric="val_loss", mode="min", time_attr="training_iteration", grace_period=1, max_t=9,
                  reduction_factor=3)
    recording, plain = RecordingASHA(tmp_path / "stopped.json", **kwargs), ASHAScheduler(**kwargs)
    reports = [(0, 1, 0.30), (1, 1, 0.20), (2, 1, 0.90), (0, 2, 0.25), (3, 1, 0.95), (1, 3, 0.10), (0, 3, 0.50)]
    decisions = {}
    for name, scheduler in (("recording", recording), ("plain", plain)):
        trials = [Trial("__fake", trial_id=f"t{i}", stub=True) for i in range(4)]
        for trial in trials:
            scheduler.on_trial_add(None, trial)
        decisions[name] = [scheduler.on_trial_result(None, trials[i], {"training_iteration": it, "val_loss": loss})
                           for i, it, loss in reports]
        # a trial that reaches max_t has finished: ASHA says STOP to it too, but stopped nothing
        decisions[name].append(scheduler.on_trial_result(None, trials[1], {"training_iteration": 9, "val_loss": 0.05,
                                                                            "trial_finished": True}))
    assert decisions["recording"] == decisions["plain"] and decisions["plain"][-1] == "STOP"
    stopped = {f"t{reports[k][0]}": reports[k][1] for k, d in enumerate(decisions["plain"][:-1]) if d == "STOP"}
    assert stopped and read_stopped(tmp_path / "stopped.json") == stopped and "t1" not in stopped
    assert read_stopped(tmp_path / "none.json") == {}


def test_a_trial_is_scored_wherever_asha_may_stop_it_and_at_its_end_only():
    from ray.tune.experiment import Trial
    from ray.tune.schedulers import ASHAScheduler

    from strm.tuning.search import asha_rungs
    from strm.tuning.space import parse_space
    from strm.tuning.trial import TrialSettings, _scores_now

    for grace, max_t in ((5, 30), (3, 10), (1, 9), (2, 2)):
        rungs = asha_rungs(grace, max_t)
        scheduler = ASHAScheduler(metric="val_loss", mode="min", time_attr="training_iteration", grace_period=grace,
                                  max_t=max_t, reduction_factor=3)
        trials = [Trial("__fake", trial_id=f"t{i}", stub=True) for i in range(30)]
        stopped_at, running = set(), list(trials)
        for trial in trials:
            scheduler.on_trial_add(None, trial)
        for epoch in range(1, max_t):  # the report at max_t is the trial's end, which is always scored
            for k, trial in enumerate(list(running)):
                loss = 1.0 / (1 + epoch) + 0.01 * ((k * 7919) % 30)
                if scheduler.on_trial_result(None, trial, {"training_iteration": epoch, "val_loss": loss}) == "STOP":
                    stopped_at.add(epoch)
                    running.remove(trial)
        assert stopped_at <= set(rungs), (grace, max_t, stopped_at, rungs)
        assert max_t <= grace or stopped_at, "ASHA stopped nothing: the check above proves nothing"
    assert asha_rungs(5, 30) == (5, 15) and asha_rungs(2, 2) == ()
    settings = TrialSettings(dataset="d", space=parse_space({"params": {"lr": 1e-3}}), seeds=(0,), val_drive_dirs=(),
                             held_out=(), anchors=None, score_epochs=(5, 15))
    assert [e for e in range(1, 31) if _scores_now(settings, e, finished=False)] == [5, 15]
    assert _scores_now(settings, 7, finished=True)
    every_4 = dataclasses.replace(settings, eval_every=4)
    assert [e for e in range(1, 13) if _scores_now(every_4, e, finished=False)] == [4, 5, 8, 12]


def test_asha_can_stop_trials_on_the_search_objective_instead_of_the_loss(tmp_path):
    from ray.tune.experiment import Trial

    from strm.tuning.scheduler import RecordingASHA
    from strm.tuning.search import SearchError, SearchSettings, asha_settings

    # (val_loss, served AUC) at the first rung, in the order they report: C has the worst loss and the best AUC,
    # B the best loss and the worst AUC but one
    reports = {"A": (0.2, 0.80), "B": (0.1, 0.50), "C": (0.3, 0.95), "D": (0.25, 0.60)}

    def stopped(stop_on: str) -> set[str]:
        settings = SearchSettings(dataset="d", out="o", val_drive_dirs=(), metric="auc", stop_on=stop_on)
        scheduler = RecordingASHA(tmp_path / f"{stop_on}.json", **asha_settings(settings, max_epochs=9))
        out = set()
        for name, (loss, auc) in reports.items():
            trial = Trial("__fake", trial_id=name, stub=True)
            scheduler.on_trial_add(None, trial)
            if scheduler.on_trial_result(None, trial, {"training_iteration": 3, "val_loss": loss, "auc": auc}) == "STOP":
                out.add(name)
        return out

    on_loss, on_score = stopped("val_loss"), stopped("score")
    assert "C" in on_loss and "B" not in on_loss, on_loss
    assert "C" not in on_score and "B" in on_score, on_score
    with pytest.raises(SearchError, match="--stop-on"):
        asha_settings(SearchSettings(dataset="d", out="o", val_drive_dirs=(), stop_on="loss"), 9)


def test_the_report_tells_a_trial_asha_stopped_from_one_the_budget_cut(tmp_path):
    import pandas as pd
    from ray.tune import Result

    from strm.tuning.report import rows_from_results

    def result(trial_id, finished, error=None):
        metrics = {"trial_id": trial_id, "trial_finished": finished, "median_m": 3.0, "timestamp": 10.0}
        frame = pd.DataFrame([{**metrics, "time_this_iter_s": 1.0}])
        return Result(metrics=metrics, checkpoint=None, error=error, path=str(tmp_path / trial_id),
                      metrics_dataframe=frame)

    # a trial the budget cut before its first report has no metrics: its configuration is the one Ray wrote
    never = tmp_path / "run_trial_e"
    never.mkdir()
    (never / "params.json").write_text(json.dumps({"lr": 0.002, "n_head": 4}))
    results = [result("a", True), result("b", False), result("c", False), result("d", False, RuntimeError("boom")),
               Result(metrics={}, checkpoint=None, error=None, path=str(never))]
    rows = rows_from_results(results, "median_m", asha_stopped={"b": 3})
    assert {r.trial_id: r.status for r in rows} == {"a": "completed", "b": "stopped by ASHA", "c": "cut by the budget",
                                                    "d": "error", "run_trial_e": "cut by the budget"}
    assert rows[-1].params == {"lr": 0.002, "n_head": 4}


# ----------------------------------------------------------------------------- searches on a local Ray


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Three short days of the tiny world at 64x64; drive_002 scores the configurations."""
    root = tmp_path_factory.mktemp("tuneworld")
    run(["simulate", root / "world", "--preset", "tiny", "--drives", "3", "--seed", "7", "--size", "64",
         "--duration-s", "240", "--quiet"])
    drives = sorted((root / "world" / "drives").iterdir())
    run(["dataset", "build", root / "world" / "region", *drives, "--out", root / "ds.h5", "--fpp-size", "64",
         "--gmp-size", "64", "--quiet"])
    space = root / "space.yaml"
    space.write_text(
        "base: {preset: smoke, stride: 4}\n"
        "params:\n"
        "  lr: {loguniform: [1.0e-3, 5.0e-3]}\n"
        "  n_head: {choice: [2, 4, 5]}\n"
        "  d_model: 32\n"
        "  tracker.particles: {choice: [100, 200]}\n"
        "initial:\n"
        "  - {lr: 2.0e-3, n_head: 4, tracker.particles: 100}\n"
        "  - {lr: 2.0e-3, n_head: 5, tracker.particles: 100}\n"  # 32 is not divisible by 5: this trial fails
        "  - {lr: 4.0e-3, n_head: 2, tracker.particles: 200}\n")
    return root, drives, space


def tune_args(root: Path, drives, space: Path, out: Path, samples: int, epochs: int) -> list:
    return ["tune", root / "ds.h5", "--val-drives", drives[-1], "--space", space, "--out", out, "--samples", samples,
            "--seeds", 2, "--epochs", epochs, "--subsample", 0.5, "--cpus", 2, "--eval-every", 1, "--no-progress",
            "--stream-interval", 3]


def trial_rows(out: Path) -> list[dict]:
    with open(out / "trials.csv") as f:
        return list(csv.DictReader(f))


def test_a_tiny_search_reports_every_configuration_survives_a_failing_one_and_its_best_trains(world, tmp_path):
    root, drives, space = world
    out = tmp_path / "tune"
    done = run(tune_args(root, drives, space, out, samples=3, epochs=2) + ["--stop-on", "score"])
    assert "failed: " in done.stderr and "not divisible by n_head 5" in done.stderr
    rows = trial_rows(out)
    assert sorted(r["status"] for r in rows) == ["completed", "completed", "error"]
    failed = next(r for r in rows if r["status"] == "error")
    assert failed["n_head"] == "5" and "not divisible" in failed["error"]
    completed = [r for r in rows if r["status"] == "completed"]
    for r in completed:
        assert float(r["median_m"]) > 0 and 0 <= float(r["auc"]) <= 1 and r["median_m_std"] != ""
        assert int(r["epochs"]) == 2
    winner = min(completed, key=lambda r: float(r["median_m"]))
    best = json.loads((out / "best.json").read_text())
    assert best["model"] == {"n_head": int(winner["n_head"]), "d_model": 32}
    assert best["serving"] == {"tracker": {"particles": int(winner["tracker.particles"])}}
    assert best["train"]["lr"] == pytest.approx(float(winner["lr"]))
    assert best["search"]["score"] == pytest.approx(float(winner["median_m"])) and best["search"]["seeds"] == 2
    for name in ("report.md", "metric_vs_params.png", "progress.png", "subsample.json"):
        assert (out / name).stat().st_size > 500, name
    assert len((out / "trials.md").read_text().splitlines()) == 2 + 3
    assert "not divisible by n_head 5" in (out / "report.md").read_text()

    # the subsample: half the training frames, every training drive, never the scoring drive
    from strm.data.dataset import DriveDataset

    sub = json.loads((out / "subsample.json").read_text())
    with DriveDataset(root / "ds.h5") as data:
        anchors = np.asarray(sub["anchors"])
        held = data.drives.index(drives[-1].name)
        assert not np.any(np.asarray(data.drive)[anchors] == held)
        assert set(sub["per_drive"]) == {d.name for d in drives[:-1]}
        assert abs(len(anchors) - 0.5 * int(np.sum(np.asarray(data.drive) != held))) < 0.1 * len(anchors)

    # best.json is a configuration `strm train --config` trains
    run(["train", root / "ds.h5", "--config", out / "best.json", "--epochs", 1, "--test-drives", drives[-1].name,
         "--out", tmp_path / "run"])
    trained = json.loads((tmp_path / "run" / "config.json").read_text())
    assert trained["model"]["n_head"] == best["model"]["n_head"] and trained["model"]["d_model"] == 32
    assert trained["train"]["lr"] == pytest.approx(best["train"]["lr"])
    assert trained["train"]["serving"] == best["serving"]
    assert "the served fix" in (out / "report.md").read_text()


def test_a_served_score_streams_the_bundle_strm_export_would_build_less_its_calibration(world, tmp_path):
    from strm.data.dataset import DriveDataset
    from strm.tuning.trial import score_checkpoint

    root, drives, _ = world
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"train": {"preset": "smoke", "stride": 4}, "serving": {
        "tracker": {"particles": 200, "sample_step_px": 3}, "map": {"k": 2, "descriptor": "mu"}}}))
    run(["train", root / "ds.h5", "--config", config, "--epochs", 1, "--test-drives", drives[-1].name,
         "--out", tmp_path / "run"])
    checkpoint = tmp_path / "run" / "best.safetensors"
    scores = {kind: score_checkpoint(checkpoint, tmp_path / kind, [drives[-1]], 1.0, 20.0, 1, kind, str(root / "ds.h5"))
              for kind in ("served", "head")}
    # --no-tracker: the served fix is the head refined by the map, as export serves a region the tracker
    # does not help
    untracked = score_checkpoint(checkpoint, tmp_path / "untracked", [drives[-1]], 1.0, 20.0, 1, "served",
                                 str(root / "ds.h5"), tracker=False)
    manifest = json.loads((tmp_path / "untracked" / "manifest.json").read_text())
    assert manifest["latent_map"]["k"] == 2 and manifest.get("tracker") is None
    assert untracked["fixes"] > 100 and untracked["median_m"] != scores["served"]["median_m"]
    served = json.loads((tmp_path / "served" / "manifest.json").read_text())
    with DriveDataset(root / "ds.h5") as data:
        # every training frame is mapped, none of the drive that scores the trial
        assert served["latent_map"]["frames"] == int(np.sum(data.drive != data.drives.index(drives[-1].name)))
    assert served["latent_map"]["descriptor"] == "mu" and served["latent_map"]["radius_scale"] == 1.0
    assert not served["latent_map"]["calibration"].get("drives"), "nothing may be fitted on the scoring drive"
    assert served["tracker"] is not None and not served["tracker"].get("calibration")
    # what the configuration fixed is what is served; the rest keeps its defaults
    assert served["latent_map"]["k"] == 2 and served["latent_map"]["temperature"] == 0.02
    assert (served["tracker"]["particles"], served["tracker"]["sample_step_px"]) == (200, 3)
    head = json.loads((tmp_path / "head" / "manifest.json").read_text())
    assert head.get("latent_map") is None and head.get("tracker") is None
    for score in scores.values():
        assert score["fixes"] > 100 and math.isfinite(score["median_m"]) and 0 <= score["auc"] <= 1
    # the tracker over the map is what is served, and on this world it beats the one-epoch head alone
    assert scores["served"]["median_m"] < scores["head"]["median_m"]

    # strm export calibrates the rest on the run's validation drive and keeps what the configuration fixed
    run(["export", checkpoint, "--out", tmp_path / "exported", "--tracker"])
    exported = json.loads((tmp_path / "exported" / "manifest.json").read_text())
    spec = exported["latent_map"]
    assert spec["calibration"]["drives"] and spec["k"] == 2 and spec["descriptor"] == "mu"
    assert set(spec["calibration"]["tried"]) == {f"k=2 t={t:g}" for t in (0.002, 0.005, 0.02)}
    assert (exported["tracker"]["particles"], exported["tracker"]["sample_step_px"]) == (200, 3)
    assert exported["tracker"]["calibration"]["drives"] == spec["calibration"]["drives"]
    # a robot's camera 1.4 m up: both tracker profiles were fitted on the validation drive, the better one kept
    tried = exported["tracker"]["calibration"]["profiles_auc"]
    assert set(tried) == {"aerial", "street"}
    assert exported["tracker"]["calibration"]["profile"] == max(tried, key=tried.get)

    # the tracker is fitted on the validation drive's video, as a stream sends it (the frames a dataset
    # drops for their RTK too)
    assert exported["tracker"]["calibration"]["streamed_from_video"] == spec["calibration"]["drives"]
    # --map-held-out: the map also holds the held-out (validation) drive, which is fitted against the map less it
    run(["export", checkpoint, "--out", tmp_path / "held", "--no-tracker", "--map-held-out"])
    held = json.loads((tmp_path / "held" / "manifest.json").read_text())["latent_map"]
    with DriveDataset(root / "ds.h5") as data:
        assert held["frames"] == len(data.drive) > spec["frames"]
    assert held["calibration"]["drives"] == spec["calibration"]["drives"] == [drives[-1].name]
    # --fit-drives: fitted on the named days, each against the map less it
    run(["export", checkpoint, "--out", tmp_path / "fitted", "--no-tracker", "--map-held-out", "--fit-drives",
         drives[0].name, drives[-1].name])
    fitted = json.loads((tmp_path / "fitted" / "manifest.json").read_text())["latent_map"]
    assert fitted["calibration"]["drives"] == [drives[0].name, drives[-1].name]
    assert fitted["calibration"]["frames"] > held["calibration"]["frames"]
    wrong = run(["export", checkpoint, "--out", tmp_path / "nofit", "--fit-drives", "drive_999"], ok=False)
    assert wrong.returncode == 2 and "drive_999" in wrong.stderr and not (tmp_path / "nofit").exists()

    # a search of the served fix's settings applies to this model without training it again: each field
    # that --serving names wins, the run's others stay
    best = tmp_path / "best.json"
    best.write_text(json.dumps({"train": {"preset": "smoke"}, "serving": {"tracker": {"particles": 300},
                                                                          "map": {"k": 3}}}))
    run(["export", checkpoint, "--out", tmp_path / "searched", "--tracker", "--serving", best])
    searched = json.loads((tmp_path / "searched" / "manifest.json").read_text())
    assert (searched["latent_map"]["k"], searched["latent_map"]["descriptor"]) == (3, "mu")
    assert (searched["tracker"]["particles"], searched["tracker"]["sample_step_px"]) == (300, 3)
    best.write_text(json.dumps({"serving": {"tracker": {"particles": 3}}}))
    refused = run(["export", checkpoint, "--out", tmp_path / "refused", "--serving", best], ok=False)
    assert refused.returncode == 2 and f"--serving {best}.tracker: particles" in refused.stderr
    assert not (tmp_path / "refused").exists()


def _results(out: Path) -> dict[str, list[dict]]:
    found = {}
    for path in (out / "search").glob("*/result.json"):
        lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        if lines:
            found[path.parent.name] = lines
    return found


def test_an_interrupted_search_resumes_its_trials_from_their_checkpoints(world, tmp_path):
    root, drives, space_all = world
    space = tmp_path / "space.yaml"
    space.write_text("base: {preset: smoke, stride: 4}\nparams:\n  lr: {loguniform: [1.0e-3, 5.0e-3]}\n"
                     "  n_head: {choice: [2, 4]}\n  d_model: 32\n"
                     "initial:\n  - {lr: 2.0e-3, n_head: 4}\n  - {lr: 3.0e-3, n_head: 2}\n")
    out = tmp_path / "tune"
    args = [*tune_args(root, drives, space, out, samples=2, epochs=4), "--score", "head", "--max-concurrent", 1]
    proc = subprocess.Popen([*STRM, *map(str, args)], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:  # interrupt once the first trial is done and the second has reported
            results = _results(out) if (out / "search").is_dir() else {}
            if any(r[-1].get("trial_finished") for r in results.values()) and len(results) == 2 \
                    and all(len(r) >= 1 for r in results.values()):
                break
            assert proc.poll() is None, proc.stdout.read()[-3000:]
            time.sleep(0.1)
        else:
            pytest.fail("the search never reached its second trial")
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    before = _results(out)
    unfinished = [name for name, r in before.items() if not r[-1].get("trial_finished")]
    assert len(unfinished) == 1, {k: [x["training_iteration"] for x in v] for k, v in before.items()}
    interrupted_at = before[unfinished[0]][-1]["training_iteration"]

    again = run([*args[:-2], "--resume"])
    assert "2 completed" in again.stdout
    after = _results(out)
    resumed = after[unfinished[0]]
    last = resumed[-1]
    # the trial went on from its checkpoint: its own epoch count carried on past the interruption
    assert last["trial_finished"] and last["epochs"] == last["training_iteration"] == 4
    assert last["iterations_since_restore"] == 4 - interrupted_at
    assert [r["status"] for r in trial_rows(out)] == ["completed", "completed"]
    assert (out / "best.json").is_file()

    # a finished search folder is not overwritten, --resume wants a search to resume, with the same protocol
    changed = run([*args[:-2], "--resume", "--seeds", 3], ok=False)
    assert changed.returncode == 2 and "seeds differ" in changed.stderr
    assert "already holds a search" in run(args, ok=False).stderr
    missing = run([*tune_args(root, drives, space, tmp_path / "none", 2, 2), "--resume"], ok=False)
    assert missing.returncode == 2 and "holds no search to resume" in missing.stderr
