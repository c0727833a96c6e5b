"""A finished (or stopped) search's outputs: every configuration's table, best.json for
`strm train --config`, the plots and report.md."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import NamedTuple

from strm.tuning.search import MODES
from strm.tuning.space import SearchSpace, best_config_document


class TrialRow(NamedTuple):
    trial_id: str
    status: str  # "completed", "stopped by ASHA", "cut by the budget" or "error"
    params: dict
    metrics: dict  # the last report: mean and spread over the seeds
    history: list[tuple[float, float]]  # (seconds since the search began, objective) per report
    error: str
    path: str


STOPPED = ("stopped by ASHA", "cut by the budget")  # a trial that did not finish, and why


def rows_from_results(results, metric: str, asha_stopped: dict[str, int] | None = None) -> list[TrialRow]:
    """One row per trial. `asha_stopped`: the trials the scheduler stopped (strm.tuning.scheduler's
    record); any other unfinished trial was cut by the search's time budget (or a stop by hand)."""
    asha_stopped = asha_stopped or {}
    rows = []
    starts = []
    for result in results:
        frame = result.metrics_dataframe
        if frame is not None and len(frame) and "timestamp" in frame:
            first_iteration_s = float(frame["time_this_iter_s"].iloc[0]) if "time_this_iter_s" in frame else 0.0
            starts.append(float(frame["timestamp"].min()) - first_iteration_s)
    t0 = min(starts) if starts else 0.0
    for result in results:
        metrics = dict(result.metrics or {})
        frame = result.metrics_dataframe
        history = []
        if frame is not None and len(frame) and metric in frame:
            history = [(float(t) - t0, float(v)) for t, v in zip(frame["timestamp"], frame[metric])]
        trial_id = metrics.get("trial_id") or Path(str(result.path)).name
        if result.error is not None:
            status = "error"
        elif metrics.get("trial_finished"):
            status = "completed"
        else:
            status = STOPPED[0] if str(trial_id) in asha_stopped else STOPPED[1]
        error = "" if result.error is None else str(result.error).strip().splitlines()[-1][:300]
        rows.append(TrialRow(str(trial_id), status, dict(result.config or _params_file(result.path)), metrics, history,
                             error, str(result.path)))
    return rows


def _params_file(trial_dir) -> dict:
    """The configuration Ray wrote when the trial started: all there is of a trial that never reported."""
    path = Path(str(trial_dir)) / "params.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def best_row(rows: list[TrialRow], metric: str) -> TrialRow | None:
    """The best completed configuration by its mean over the seeds (stopped trials never win)."""
    done = [r for r in rows if r.status == "completed" and _finite(r.metrics.get(metric))]
    if not done:
        return None
    sign = 1.0 if MODES[metric] == "min" else -1.0
    return min(done, key=lambda r: sign * r.metrics[metric])


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _fmt(value, spread=None, digits: int = 3) -> str:
    if not _finite(value):
        return "-"
    text = f"{value:.{digits}g}"
    return text + (f" ± {spread:.2g}" if _finite(spread) else "")


def write_outputs(out: str | Path, rows: list[TrialRow], space: SearchSpace, metric: str, subsample: dict,
                  settings: dict) -> dict:
    """TUNE_DIR/best.json, trials.csv, trials.md, metric_vs_params.png, progress.png, report.md."""
    out = Path(out)
    names = [p.name for p in space.params if p.kind != "fixed"]
    best = best_row(rows, metric)
    if best is not None:
        doc = best_config_document(space, best.params)
        doc["search"] = {"metric": metric, "mode": MODES[metric], "trial": best.trial_id,
                         "score": best.metrics[metric], "spread": best.metrics.get(f"{metric}_std"),
                         "median_m": best.metrics.get("median_m"), "auc": best.metrics.get("auc"),
                         "seeds": best.metrics.get("seeds"), "subsample": subsample["fraction"],
                         "checkpoint_dir": best.path}
        (out / "best.json").write_text(json.dumps(doc, indent=2))
    with open(out / "trials.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["trial", "status", *names, "median_m", "median_m_std", "auc", "auc_std", "val_loss",
                         "val_loss_std", "epochs", "wall_s", "parameters", "error"])
        for r in rows:
            m = r.metrics
            writer.writerow([r.trial_id, r.status, *[r.params.get(n) for n in names], m.get("median_m"),
                             m.get("median_m_std"), m.get("auc"), m.get("auc_std"), m.get("val_loss"),
                             m.get("val_loss_std"), m.get("epochs"), m.get("wall_s"), m.get("parameters"), r.error])
    sign = 1.0 if MODES[metric] == "min" else -1.0
    ordered = sorted(rows, key=lambda r: (r.status != "completed",
                                          sign * r.metrics[metric] if _finite(r.metrics.get(metric)) else math.inf))
    lines = ["| trial | status | " + " | ".join(names) + " | median m | AUC | val loss | epochs | wall s |",
             "|" + "---|" * (len(names) + 7)]
    for r in ordered:
        m = r.metrics
        status = r.status + (f": {r.error}" if r.error else "")
        lines.append(f"| {r.trial_id}{' **best**' if best is r else ''} | {status} | "
                     + " | ".join(_fmt(r.params.get(n)) if isinstance(r.params.get(n), float) else str(r.params.get(n))
                                  for n in names)
                     + f" | {_fmt(m.get('median_m'), m.get('median_m_std'))} | {_fmt(m.get('auc'), m.get('auc_std'))}"
                       f" | {_fmt(m.get('val_loss'), m.get('val_loss_std'), 4)} | {m.get('epochs', '-')} |"
                       f" {_fmt(m.get('wall_s'), digits=4)} |")
    table = "\n".join(lines)
    (out / "trials.md").write_text(table + "\n")
    plots = _plots(out, rows, names, metric)
    _report(out, rows, best, table, plots, metric, subsample, settings)
    return {"best": None if best is None else best.trial_id, "trials": len(rows),
            "completed": sum(r.status == "completed" for r in rows), "errors": sum(r.status == "error" for r in rows)}


def _plots(out: Path, rows: list[TrialRow], names: list[str], metric: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scored = [r for r in rows if _finite(r.metrics.get(metric))]
    written = []
    if names:
        cols = min(3, len(names))
        nrows = math.ceil(len(names) / cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 3 * nrows), squeeze=False)
        for ax, name in zip(axes.ravel(), names):
            for status, marker in (("completed", "o"), (STOPPED[0], "x"), (STOPPED[1], "+")):
                pts = [r for r in scored if r.status == status]
                values = [r.params.get(name) for r in pts]
                x = values if all(isinstance(v, (int, float)) for v in values) else [str(v) for v in values]
                ax.errorbar(x, [r.metrics[metric] for r in pts], yerr=[r.metrics.get(f"{metric}_std", 0) for r in pts],
                            fmt=marker, label=status, alpha=0.8)
            if name == "lr":
                ax.set_xscale("log")
            ax.set_xlabel(name)
            ax.set_ylabel(metric)
        for ax in axes.ravel()[len(names):]:
            ax.axis("off")
        axes[0, 0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "metric_vs_params.png", dpi=90)
        plt.close(fig)
        written.append("metric_vs_params.png")
    points = sorted((t, v) for r in scored for t, v in r.history if _finite(v))
    if points:
        better = min if MODES[metric] == "min" else max
        best_so_far, running = [], None
        for _, v in points:
            running = v if running is None else better(running, v)
            best_so_far.append(running)
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot([t / 60 for t, _ in points], [v for _, v in points], ".", alpha=0.4, label="each report")
        ax.step([t / 60 for t, _ in points], best_so_far, where="post", label="best so far")
        ax.set_xlabel("minutes since the search began")
        ax.set_ylabel(f"{metric} (mean over seeds)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "progress.png", dpi=90)
        plt.close(fig)
        written.append("progress.png")
    return written


def _scored(settings: dict) -> str:
    if settings.get("score", "served") == "head":
        return "the head's own fix: head-only bundles"
    return ("the served fix: each seed's bundle with the latent map of the training frames outside the held-out "
            "drives, and the tracker where the dataset has a camera, at the settings the configuration fixes "
            "(its map.NAME and tracker.NAME parameters) and otherwise the defaults, with nothing fitted")


def _report(out: Path, rows, best, table: str, plots: list[str], metric: str, subsample: dict, settings: dict) -> None:
    kept, total = subsample["kept_frames"], subsample["training_frames"]
    lines = [
        "# strm tune report", "",
        f"Dataset `{settings['dataset']}`; configurations scored on the validation drives "
        f"{', '.join(Path(d).name for d in settings['val_drive_dirs'])} streamed through strm.runtime "
        f"({_scored(settings)}, one frame every {settings['stream_interval_s']} s). Objective: **{metric}** "
        f"({MODES[metric]}), the mean over {settings['seeds']} seeds per configuration (± their standard deviation).",
        "",
        f"Subsample: {kept} of {total} training frames ({100 * kept / max(total, 1):.1f} %, asked "
        f"{100 * subsample['fraction']:.0f} %), stratified by drive and {subsample['cell_m']:g} m cell, seed "
        f"{subsample['seed']}; held out of every trial: {', '.join(subsample['held_out_drives']) or 'none'} "
        "(`subsample.json` lists the frames).", "",
        f"Trials: {len(rows)}, completed {sum(r.status == 'completed' for r in rows)}, stopped by ASHA "
        f"{sum(r.status == STOPPED[0] for r in rows)}, cut by the budget {sum(r.status == STOPPED[1] for r in rows)}, "
        f"failed {sum(r.status == 'error' for r in rows)}.", "",
    ]
    if best is not None:
        lines += [f"**Best:** trial {best.trial_id}: {metric} {_fmt(best.metrics[metric], best.metrics.get(metric + '_std'))}"
                  f" with {json.dumps(best.params)}. `strm train DATASET --config best.json --out RUN` trains it.", ""]
    else:
        lines += ["**No configuration completed**, so there is no best.json.", ""]
    lines += ["## Every configuration", "", table, ""]
    lines += [f"![{p}]({p})" for p in plots]
    (out / "report.md").write_text("\n".join(lines) + "\n")
