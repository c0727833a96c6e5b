"""The evaluation report folder: metrics.json, predictions.csv, report.md and PNG plots."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from strm.data.geo import CREDIT_FILE
from strm.evaluation.evaluate import ModelRun, environment_diagonal_m, pooled, pooled_baseline
from strm.evaluation.metrics import DEFAULT_T_MAX_M, lpc_curve, summarise


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# The baselines that ride on the first model's stream: (label, key in DriveResult.baselines, LPC line style).
BASELINES = (("phone GPS", "phone", "--"), ("retrieval", "retrieval", ":"),
             ("retrieval (k-average)", "retrieval_k", "-."),
             ("retrieval (place descriptor)", "retrieval_place", (0, (3, 1))), ("thumbnail NN", "thumbnail", (0, (1, 3))),
             ("thumbnail NN (below the top quarter)", "thumbnail_ground", (0, (5, 2, 1, 2))))


SIMULATED_PHONE = "phone GPS (simulated error model)"


def baselines_of(runs: Sequence[ModelRun]) -> tuple:
    """BASELINES, with the phone row labelled as what it is when the drives' phone track was simulated."""
    simulated = bool(runs) and any(r.simulated for r in runs[0].results)
    return tuple((SIMULATED_PHONE if key == "phone" and simulated else label, key, style)
                 for label, key, style in BASELINES)


def method_summaries(runs: Sequence[ModelRun], diagonal_m: float, t_max_m: float) -> dict[str, dict]:
    """Per method: each run's summary, and the summary of all its runs pooled."""
    out: dict[str, dict] = {}
    for label in dict.fromkeys(r.label for r in runs):
        group = [r for r in runs if r.label == label]
        per_run = [summarise(pooled(r.results), diagonal_m, t_max_m, pooled(r.results, "reported_m"))._asdict()
                   for r in group]
        all_errors = np.concatenate([pooled(r.results) for r in group])
        all_reported = np.concatenate([pooled(r.results, "reported_m") for r in group])
        out[label] = {"runs": [r.path for r in group], "per_run": per_run,
                      "pooled": summarise(all_errors, diagonal_m, t_max_m, all_reported)._asdict()}
    for label, key, _ in baselines_of(runs):
        errors = pooled_baseline(runs[0].results, key)
        if np.isfinite(errors).any():
            out[label] = {"runs": [] if key == "phone" else [runs[0].path], "per_run": [],
                          "pooled": summarise(errors, diagonal_m, t_max_m)._asdict()}
    return out


def write_predictions(path: Path, runs: Sequence[ModelRun]) -> None:
    def opt(a: np.ndarray | None, i: int) -> str:  # a baseline's coordinate: blank where it has none
        return "" if a is None or not np.isfinite(a[i]) else f"{a[i]:.8f}"

    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "run", "drive", "t_unix_s", "rtk_lat", "rtk_lon", "rtk_h_acc_m", "scored",
                    "pred_lat", "pred_lon", "error_m", "reported_accuracy_m", "warming",
                    *(f"{key}_{axis}" for _, key, _ in BASELINES for axis in ("lat", "lon"))])
        for run in runs:
            for r in run.results:
                tracks = [r.baselines.get(key) for _, key, _ in BASELINES]
                columns = [a for tr in tracks for a in ((None, None) if tr is None else (tr.lat, tr.lon))]
                for i in range(len(r.t)):
                    w.writerow([run.label, run.path, r.drive, f"{r.t[i]:.3f}", f"{r.rtk_lat[i]:.8f}",
                                f"{r.rtk_lon[i]:.8f}", f"{r.rtk_h_acc[i]:.3f}", int(r.scored[i]),
                                f"{r.pred_lat[i]:.8f}", f"{r.pred_lon[i]:.8f}",
                                "" if not np.isfinite(r.error_m[i]) else f"{r.error_m[i]:.3f}",
                                f"{r.reported_m[i]:.3f}", int(r.warming[i]),
                                *(opt(a, i) for a in columns)])


def plot_lpc(path: Path, runs: Sequence[ModelRun], summaries: dict, t_max_m: float) -> None:
    plt = _mpl()
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for label in dict.fromkeys(r.label for r in runs):
        curves = []
        for run in (r for r in runs if r.label == label):
            th, share = lpc_curve(pooled(run.results)[np.isfinite(pooled(run.results))], t_max_m)
            curves.append(share)
        shares = np.array(curves)
        auc = summaries[label]["pooled"]["auc"]
        line, = ax.plot(th, shares.mean(0), label=f"{label} (AUC {auc:.3f}, n={len(shares)})")
        if len(shares) > 1:
            ax.fill_between(th, shares.min(0), shares.max(0), color=line.get_color(), alpha=0.2)
    for label, key, style in baselines_of(runs):
        if label in summaries:
            e = pooled_baseline(runs[0].results, key)
            th, share = lpc_curve(e[np.isfinite(e)], t_max_m)
            ax.plot(th, share, linestyle=style, label=f"{label} (AUC {summaries[label]['pooled']['auc']:.3f})")
    ax.set(xlabel="deviation threshold (m)", ylabel="share of fixes within threshold",
           title=f"LPC curve (AUC over [0, {t_max_m:g} m])", xlim=(0, t_max_m), ylim=(0, 1.01))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def first_run_per_method(runs: Sequence[ModelRun]) -> list[ModelRun]:
    """One run per method for per-drive plots, where a band of seeds would be unreadable."""
    return list({run.label: run for run in reversed(runs)}.values())[::-1]


def plot_deviation_over_time(path: Path, runs: Sequence[ModelRun]) -> None:
    plt = _mpl()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for run in first_run_per_method(runs):
        r = run.results[0]
        ax.plot(r.t - r.t[0], r.error_m, lw=0.8, label=f"{run.label} error")
        if run is runs[0]:
            ax.plot(r.t - r.t[0], r.reported_m, lw=0.6, alpha=0.7, label=f"{run.label} reported accuracy")
    r0 = runs[0].results[0]
    if "phone" in r0.baselines:
        phone = SIMULATED_PHONE if r0.simulated else "phone GPS"
        ax.plot(r0.t - r0.t[0], r0.baselines["phone"].error_m, lw=0.6, alpha=0.8, label=f"{phone} error")
    ax.set(xlabel=f"time in drive {r0.drive} (s)", ylabel="deviation (m)", title="Deviation over time")
    ax.set_ylim(0, max(5.0, float(np.nanpercentile(np.concatenate([pooled(r.results[:1]) for r in runs]), 98)) * 1.2))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def region_credit(region_dir: str | Path) -> str | None:
    path = Path(region_dir) / CREDIT_FILE
    return path.read_text().strip() or None if path.is_file() else None


def plot_tracks(path: Path, runs: Sequence[ModelRun], region_dir: str | Path) -> None:
    from strm.data.geo import load_base_image

    plt = _mpl()
    base = load_base_image(region_dir)
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    credit = region_credit(region_dir)
    if credit:
        fig.text(0.01, 0.005, f"Imagery: {credit}", fontsize=6)
    ax.imshow(base.rgb)
    r0 = runs[0].results[0]
    col, row = base.to_pixel(r0.rtk_lat, r0.rtk_lon)
    # Unscored fixes (worse than the accuracy filter) break the line instead of drawing their
    # metres of noise as if the vehicle had driven there.
    col, row = np.where(r0.scored, col, np.nan), np.where(r0.scored, row, np.nan)
    ax.plot(col, row, "-", color="white", lw=2.0, label="RTK (scored fixes)")
    for run in first_run_per_method(runs):
        r = run.results[0]
        c, w = base.to_pixel(r.pred_lat, r.pred_lon)
        ax.plot(c, w, ".", ms=2.5, label=run.label)
    if "phone" in r0.baselines:
        c, w = base.to_pixel(r0.baselines["phone"].lat, r0.baselines["phone"].lon)
        ax.plot(c, w, ".", ms=1.5, alpha=0.6, label=SIMULATED_PHONE if r0.simulated else "phone GPS")
    ax.set_title(f"Tracks over the satellite image, drive {r0.drive}")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_gmp_grid(path: Path, run: ModelRun, region_dir: str | Path) -> bool:
    from strm.data.geo import load_base_image
    from strm.runtime import Runtime

    samples = [s for r in run.results for s in r.samples]
    if not samples:
        return False
    manifest = Runtime(run.bundle, verify=False).manifest
    ground_m = manifest.gmp.meters_per_pixel * manifest.gmp.width
    base = load_base_image(region_dir)
    plt = _mpl()
    fig, axes = plt.subplots(len(samples), 3, figsize=(7.2, 2.4 * len(samples)), squeeze=False)
    for row, (_t, fpp, recon, lat, lon) in zip(axes, samples):
        truth = base.crop(lat, lon, ground_m, manifest.gmp.width)
        for ax, img, title in zip(row, (fpp, truth, recon), ("FPP input", "GMP truth", "GMP reconstruction")):
            if img is not None:
                ax.imshow(img)
            ax.set_title(title, fontsize=8)
            ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _row(label: str, s: dict) -> str:
    def f(v, fmt: str) -> str:
        return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)

    return (f"| {label} | {f(s['median_m'], '.2f')} | {f(s['median_pct_diagonal'], '.2f')} | {f(s['auc'], '.3f')} | "
            f"{f(s['p90_m'], '.2f')} | {f(s['mean_m'], '.2f')} | {f(s['within_1x_accuracy'], '.2f')} | "
            f"{f(s['within_2x_accuracy'], '.2f')} | {s['n']} |")


def table(summaries: dict, t_max_m: float) -> str:
    lines = [f"| method | median m | median % diag | AUC (T_max {t_max_m:g} m) | p90 m | mean m | "
             f"within 1x reported | within 2x reported | fixes |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    lines += [_row(label, s["pooled"]) for label, s in summaries.items()]
    return "\n".join(lines)


# (key, name, better when higher): the three numbers a verdict reads.
VERDICT_METRICS = (("median_m", "median", False), ("auc", "AUC", True), ("p90_m", "p90", False))


def _figure(key: str, value: float) -> str:
    return f"{value:.3f}" if key == "auc" else f"{value:.2f} m"


def verdict(summaries: dict, method: str, reference: str) -> str:
    """One line that reads the median, the AUC and the p90 of `method` against `reference` (the phone,
    say), and names any other row that beats `method` on the AUC: a median alone flatters a method
    whose bad fixes are far off."""
    mine, theirs = summaries[method]["pooled"], summaries[reference]["pooled"]
    wins: list[str] = []
    losses: list[str] = []
    for key, name, higher in VERDICT_METRICS:
        a, b = mine.get(key), theirs.get(key)
        if a is None or b is None or not (np.isfinite(a) and np.isfinite(b)):
            continue
        (wins if (a > b if higher else a < b) else losses).append(f"{name} ({_figure(key, a)} vs {_figure(key, b)})")
    if not wins and not losses:
        return f"verdict: {method} and {reference} cannot be compared (no scored fixes)"
    if not losses:
        text = f"{method} beats {reference} on all of " + ", ".join(wins)
    elif not wins:
        text = f"{method} is worse than {reference} on all of " + ", ".join(losses)
    else:
        text = f"{method} beats {reference} on {', '.join(wins)} but loses on {', '.join(losses)}"
        if any(w.startswith("median") for w in wins):
            text += ": usually closer, but its bad fixes are further off"
    auc = mine.get("auc")
    better = [f"{label} ({s['pooled']['auc']:.3f})" for label, s in summaries.items()
              if label not in (method, reference) and auc is not None and s["pooled"].get("auc") is not None
              and s["pooled"]["auc"] > auc]
    if better:
        text += "; better AUC than it: " + ", ".join(better)
    return "verdict: " + text


def seed_lines(summaries: dict) -> list[str]:
    """One line per method of several runs (seeds): each run's median and AUC beside the pooled row."""
    lines = []
    for label, entry in summaries.items():
        if len(entry["per_run"]) > 1:
            runs = ", ".join(f"{Path(path).name} {r['median_m']:.2f} m / AUC {r['auc']:.3f}"
                             for path, r in zip(entry["runs"], entry["per_run"]))
            lines.append(f"- {label}: {len(entry['per_run'])} runs pooled in the row above; per run: {runs}.")
    return lines + [""] if lines else []


def map_lines(runs: Sequence[ModelRun]) -> list[str]:
    """What "(head only)" and "(no tracker)" mean, when a method's bundle carries a latent map or a tracker."""
    lines = []
    if any(r.label.endswith(" (no tracker)") for r in runs):
        lines += ["A method with a tracker is served as the particle filter's fix: each frame's rays, through the "
                  "camera model and its lens, met with the ground (the bundle's terrain, else flat) and the frame "
                  "correlated with the region's own image (the bundle's `ground_map.npz`) around pose hypotheses, "
                  "which a search of the whole map and the latent map's most similar frames re-seed (and, where the "
                  "tracker's appearance gain is set, weighted by how much the frame looks like the frames mapped "
                  "near each hypothesis); its \"(no tracker)\" row scores the fixes before the tracker (head + "
                  "latent map) from the same stream.", ""]
    if any(r.label.endswith(" (head only)") for r in runs):
        lines += ["A method with a latent map is served as the sequence head's fix refined by the training frames "
                  "mapped near it (the bundle's `latent_map.npz`); its \"(head only)\" row scores the head's own "
                  "fixes from the same stream. \"retrieval\" searches the same training frames with no prior: the "
                  "most similar frame anywhere in the region; \"retrieval (k-average)\" averages the k best anywhere, "
                  "with the map's own k and temperature, so the gain of the head's prior shows apart from that of the "
                  "averaging. \"retrieval (place descriptor)\" looks the frame up by the bundle's place descriptor "
                  "(trained for place recognition, strm.models.place), when it has one. \"thumbnail NN\" answers the position "
                  "of the training frame whose 32-pixel grey thumbnail correlates best, of the whole frame or of the "
                  "frame below its top quarter (sky and haze).",
                  ""]
    return lines


def write_report(out_dir: str | Path, runs: Sequence[ModelRun], region_dir: str | Path,
                 t_max_m: float = DEFAULT_T_MAX_M, extra: dict | None = None) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    diagonal = environment_diagonal_m([r for run in runs for r in run.results])
    summaries = method_summaries(runs, diagonal, t_max_m)
    write_predictions(out / "predictions.csv", runs)
    plot_lpc(out / "lpc.png", runs, summaries, t_max_m)
    plot_deviation_over_time(out / "deviation.png", runs)
    plot_tracks(out / "tracks.png", runs, region_dir)
    has_grid = plot_gmp_grid(out / "gmp_grid.png", runs[0], region_dir)
    metrics = {
        "created_at": datetime.now(UTC).isoformat(),
        "auc_t_max_m": t_max_m,
        "environment_diagonal_m": diagonal,
        "drives": [r.drive for r in runs[0].results],
        "methods": summaries,
        **(extra or {}),
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
    md = [
        "# STRM evaluation report", "",
        f"Stream mode: each held-out drive's video fed frame by frame through `strm.runtime`. "
        f"Drives: {', '.join(metrics['drives'])}. Environment diagonal (RTK extent): {diagonal:.1f} m. "
        f"AUC is the area under the LPC curve over [0, {t_max_m:g} m] divided by {t_max_m:g} m.", "",
        table(summaries, t_max_m), "",
        *seed_lines(summaries),
        *map_lines(runs),
        "Accuracy calibration: the share of fixes whose error lies within the reported radius "
        "(target about 0.68) and within twice it.", "",
        "![LPC curves](lpc.png)", "", "![Deviation over time](deviation.png)", "",
        "![Tracks over the satellite image](tracks.png)", "",
    ]
    if has_grid:
        md += ["![FPP input, GMP truth, GMP reconstruction](gmp_grid.png)", ""]
    credit = region_credit(region_dir)
    if credit:
        md += [f"Imagery of the region (in the plots, and behind the frames): {credit}.", ""]
    (out / "report.md").write_text("\n".join(md))
    return metrics
