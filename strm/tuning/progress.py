"""A rich live table of the trials while a search runs (a Ray Tune callback, in the driver)."""

from __future__ import annotations

from ray.tune import Callback
from rich.console import Console
from rich.live import Live
from rich.table import Table


def _cell(value, fmt: str = "{:.3g}") -> str:
    if value is None:
        return "-"
    return fmt.format(value) if isinstance(value, float) else str(value)


class TrialTable(Callback):
    """One row per trial: its status, parameters, epochs, validation loss and the objective so far."""

    def __init__(self, params: list[str], metric: str, total: int):
        self.params, self.metric, self.total = params, metric, total
        self.latest: dict[str, dict] = {}
        self.live: Live | None = None

    def __getstate__(self) -> dict:  # Ray pickles the callbacks with the experiment (for --resume)
        return {**self.__dict__, "live": None}

    def setup(self, stop=None, num_samples=None, total_num_samples=None, **info) -> None:
        console = Console(stderr=True)
        if not console.is_terminal:  # a log file: the whole table, not one cut to 80 columns
            console = Console(stderr=True, width=240)
        self.live = Live(self._table([]), console=console, refresh_per_second=2, transient=False)
        self.live.start()

    def _refresh(self, trials) -> None:
        if self.live is not None:
            self.live.update(self._table(trials))

    def on_trial_result(self, iteration, trials, trial, result, **info) -> None:
        self.latest[trial.trial_id] = result
        self._refresh(trials)

    def on_trial_start(self, iteration, trials, trial, **info) -> None:
        self._refresh(trials)

    def on_trial_complete(self, iteration, trials, trial, **info) -> None:
        self._refresh(trials)

    def on_trial_error(self, iteration, trials, trial, **info) -> None:
        self._refresh(trials)

    def on_experiment_end(self, trials, **info) -> None:
        self._refresh(trials)
        if self.live is not None:
            self.live.stop()
            self.live = None

    def _table(self, trials) -> Table:
        done = sum(t.status in ("TERMINATED", "ERROR") for t in trials)
        table = Table(title=f"strm tune: {done} of {self.total} configurations done", title_justify="left")
        for name in ["trial", "status", *self.params, "epochs", "val loss", self.metric]:
            table.add_column(name, justify="left" if name in ("trial", "status") else "right")
        for trial in trials:
            result = self.latest.get(trial.trial_id, {})
            spread = result.get(f"{self.metric}_std")
            objective = result.get(self.metric)
            shown = "-" if objective is None else f"{objective:.3g} ± {spread:.2g}"
            table.add_row(trial.trial_id, trial.status.lower(), *[_cell(trial.config.get(p)) for p in self.params],
                          _cell(result.get("epochs")), _cell(result.get("val_loss"), "{:.4f}"), shown)
        return table
