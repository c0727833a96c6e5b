"""ASHA that writes down the trials it stops, so that a report can tell them from trials the
search's time budget cut (Ray Tune ends both as TERMINATED)."""

from __future__ import annotations

import json
from pathlib import Path

from ray.tune.schedulers import ASHAScheduler, TrialScheduler

STOPPED_FILE = "asha_stopped.json"


class RecordingASHA(ASHAScheduler):
    """ASHAScheduler; each trial it stops goes into `record` (JSON: trial id -> the epoch it stopped at),
    rewritten at once, so the file holds every decision made before a crash or a resume."""

    def __init__(self, record: str | Path, **kwargs):
        super().__init__(**kwargs)
        self.record = str(record)

    def on_trial_result(self, tune_controller, trial, result: dict) -> str:
        decision = super().on_trial_result(tune_controller, trial, result)
        # ASHA also says STOP to a trial at max_t, which has finished anyway: not a decision to record.
        if decision == TrialScheduler.STOP and not result.get("trial_finished"):
            stopped = read_stopped(self.record)
            stopped[trial.trial_id] = int(result.get("training_iteration", 0))
            Path(self.record).write_text(json.dumps(stopped, indent=1))
        return decision


def read_stopped(path: str | Path) -> dict[str, int]:
    """The trials ASHA stopped, from the record (empty if it stopped none)."""
    path = Path(path)
    return json.loads(path.read_text()) if path.is_file() else {}
