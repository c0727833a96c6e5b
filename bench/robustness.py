"""The served fix under each thing a real flight adds, alone and all together (issue 30's robustness table).

    .venv/bin/python bench/robustness.py --ortho ORTHO --centre LAT,LON --bundles B0,B1 --out DIR \\
        [--base-world WORLD] [--factors none,terrain,...,all] [--seed 0] [--fps 2] [--duration-s 1200]

For each factor, the validation and test drives (drive_006, drive_007) of the world are rendered again
with that factor alone (`strm simulate --ortho ... --first-drive 6 --drives 2` and the factor's flags;
the same seed gives the same routes, days and traffic), so each row differs from the closed loop ("none")
by one thing. "all" is --real-flight, the world the bundles were trained on (its own drives 006 and 007
when --base-world is given). Each bundle (one per training seed) then gets that world's tracker: its
ground map from the world's region image, its DEM when it has one, the camera of its camera.json, and
the radius fitted on drive_006 (strm.export.tracker_builder.add_tracker; the STRM's graphs and latent map are
the bundle's own). drive_007 is streamed as `strm evaluate` streams it. Writes DIR/robustness.json and
DIR/robustness.md: per factor and seed, and pooled over the seeds, the served fix's median, AUC at 20 m,
p90 and the share within 1x and 2x its radius, beside the phone's (the simulator's error model).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

FACTORS = {
    "none": [],
    "terrain": ["--relief-m", "8"],
    "altitude": ["--altitude-error-m", "3", "--altitude-wander-m", "1"],
    "lens": ["--lens=-0.12,0.03,0.0005,-0.0005,0"],  # "=": the value starts with a minus sign
    "mount": ["--mount-roll-deg", "3", "--mount-yaw-deg", "15"],
    "gimbal": ["--gimbal-noise-deg", "1"],
    "speed": ["--speed-mps", "4,20"],
    "map": ["--another-map"],
    "all": ["--real-flight"],
}
DRIVES = ("drive_006", "drive_007")


def render(world: Path, factor: str, args) -> Path:
    from strm_cli.main import main as cli

    if (world / "world.json").is_file():
        return world
    cmd = ["simulate", str(world), "--ortho", args.ortho, "--drives", "2", "--first-drive", "6", "--seed", str(args.seed),
           "--fps", str(args.fps), "--duration-s", str(args.duration_s), "--quiet", *FACTORS[factor]]
    if args.centre:
        cmd += ["--centre", args.centre]
    if cli(cmd) != 0:
        raise SystemExit(f"strm {' '.join(cmd)} failed")
    return world


def dataset(world: Path) -> Path:
    from strm_cli.main import main as cli

    out = world / "ds.h5"
    if not out.is_file():
        drives = [str(world / "drives" / d) for d in DRIVES]
        if cli(["dataset", "build", str(world / "region"), *drives, "--out", str(out), "--fpp-size", "64",
                "--gmp-size", "64", "--quiet"]) != 0:
            raise SystemExit(f"dataset build of {world} failed")
    return out


def variant(bundle: Path, world: Path, data: Path, out: Path) -> Path:
    from strm.data.geo import region_dem
    from strm.export.tracker_builder import add_tracker

    if (out / "manifest.json").is_file():
        return out
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(bundle, tmp)
    for stale in ("ground_map.npz", "terrain.npz"):
        (tmp / stale).unlink(missing_ok=True)
    from strm.bundle.manifest import read_manifest, write_manifest

    m = read_manifest(tmp)
    write_manifest(tmp, m.model_copy(update={
        "tracker": None, "ground_map": None, "terrain": None,
        "files": {k: v for k, v in m.files.items() if k not in ("ground_map.npz", "terrain.npz")}}))
    add_tracker(tmp, data, world / "region", exclude_drives=list(DRIVES), calibration_drives=[DRIVES[0]],
                dem=region_dem(world / "region"))
    os.replace(tmp, out)
    return out


def evaluate(bundles: list[Path], drive: Path) -> dict:
    from strm.evaluation.evaluate import ModelSource, environment_diagonal_m, evaluate_models, pooled
    from strm.evaluation.report import method_summaries

    models = {"served": [ModelSource(str(b), Path(b), {}) for b in bundles]}
    runs = evaluate_models(models, [drive], retrieval=False, progress=False)
    diagonal = environment_diagonal_m(runs[0].results)
    summaries = method_summaries(runs, diagonal, 20.0)
    lost = [float(sum(int(r.lost[r.scored].sum()) for r in run.results) / max(1, sum(int(r.scored.sum()) for r in run.results)))
            for run in runs if run.label == "served"]
    return {"summaries": summaries, "diagonal_m": diagonal, "lost_share": lost,
            "frames": int(sum(len(pooled(r.results)) for r in runs[:1]))}


def row(name: str, s: dict) -> str:
    p = s["pooled"]
    per = ", ".join(f"{r['median_m']:.2f} / {r['auc']:.3f}" for r in s["per_run"]) or "-"
    cal = "-" if p["within_1x_accuracy"] is None else f"{100 * p['within_1x_accuracy']:.0f} % / {100 * p['within_2x_accuracy']:.0f} %"
    return f"| {name} | {p['median_m']:.2f} | {p['auc']:.3f} | {p['p90_m']:.1f} | {cal} | {per} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ortho", required=True)
    ap.add_argument("--centre")
    ap.add_argument("--bundles", required=True, help="comma-separated bundle dirs (one per training seed)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--base-world", help="the world the bundles were trained on: its drive_006/007 are the 'all' row")
    ap.add_argument("--factors", default=",".join(FACTORS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fps", type=float, default=2.0)
    ap.add_argument("--duration-s", type=float, default=1200.0)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bundles = [Path(b) for b in args.bundles.split(",")]
    results = json.loads((out / "robustness.json").read_text()) if (out / "robustness.json").is_file() else {}
    for factor in args.factors.split(","):
        if factor not in FACTORS:
            raise SystemExit(f"unknown factor {factor!r}; choose from {', '.join(FACTORS)}")
        world = Path(args.base_world) if factor == "all" and args.base_world else out / "worlds" / factor
        if world != Path(args.base_world or ""):
            render(world, factor, args)
        data = dataset(world) if world != Path(args.base_world or "") else _base_dataset(world, out)
        variants = [variant(b, world, data, out / "bundles" / f"{factor}-{b.name}") for b in bundles]
        results[factor] = {"flags": FACTORS[factor], **evaluate(variants, world / "drives" / DRIVES[1])}
        (out / "robustness.json").write_text(json.dumps(results, indent=2, default=float))
        print(f"{factor}: " + row("served", results[factor]["summaries"]["served"]), flush=True)
    lines = ["| factor | median m | AUC (20 m) | p90 m | within 1x / 2x radius | per seed: median m / AUC |",
             "| --- | ---: | ---: | ---: | ---: | --- |"]
    for factor, r in results.items():
        lines.append(row(factor, r["summaries"]["served"]))
    phone = next((k for k in next(iter(results.values()))["summaries"] if k.startswith("phone")), None)
    if phone:
        lines.append(row(f"{phone} (drive_007 of 'none')", results.get("none", next(iter(results.values())))["summaries"][phone]))
    (out / "robustness.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _base_dataset(world: Path, out: Path) -> Path:
    """A dataset of the base world's drive_006 and drive_007 alone (the camera and frames to fit on)."""
    from strm_cli.main import main as cli

    path = out / "base-ds.h5"
    if not path.is_file():
        drives = [str(world / "drives" / d) for d in DRIVES]
        if cli(["dataset", "build", str(world / "region"), *drives, "--out", str(path), "--fpp-size", "64",
                "--gmp-size", "64", "--quiet"]) != 0:
            raise SystemExit(f"dataset build of {world} failed")
    return path


if __name__ == "__main__":
    main()
