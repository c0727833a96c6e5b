"""The bundle as served with its tracker, for the benchmarks: a world rendered from the committed
orthophoto crop (tests/fixtures/autzen_crop.tif: a real flight over relief, with its DEM), a dataset
of its drives, and an untrained tiny STRM whose latent map and ground-map tracker hold all but the
last drive, which is the one streamed. Built with the `strm` commands and the builders the test
suite's tracked bundle uses (tests/tracker_fixtures.py), cached under artifacts/ by its recipe.

    tracked_bundle(cache) -> Tracked(bundle, untracked, jpegs, times, rgb)
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["CROP", "Tracked", "tracked_bundle", "without_tracker"]

REPO = Path(__file__).resolve().parents[1]
CROP = REPO / "tests" / "fixtures" / "autzen_crop.tif"
# The test suite's world (three days, 64 px frames at 5 fps over a 100 m square), streamed a frame a second.
SIMULATE = ["--drives", "3", "--seed", "11", "--duration-s", "240", "--fps", "5", "--size", "64", "--extent-m", "100",
            "--spacing-m", "25", "--real-flight", "--speed-mps", "4,8"]
STREAMED = "drive_002"
EVERY = 5  # every 5th frame: one a second
RECIPE = "1"  # bump when the recipe changes (a cached world is rebuilt)


class Tracked(NamedTuple):
    bundle: Path  # with its latent map and tracker
    untracked: Path  # the same bundle less its tracker (the head and the latent map alone)
    jpegs: list[bytes]  # the streamed drive's frames as the wire carries them
    times: list[float]  # their capture times, s
    rgb: list[np.ndarray]  # the same frames decoded from those JPEGs, as a session sees them


def tracked_bundle(cache: Path) -> Tracked:
    """Build (or reuse) the world, dataset and bundles under `cache`."""
    key = hashlib.sha256((" ".join(SIMULATE) + RECIPE + hashlib.sha256(CROP.read_bytes()).hexdigest()).encode())
    root = Path(cache) / f"tracked-{key.hexdigest()[:12]}"
    bundle, untracked = root / "bundle", root / "untracked"
    if not (untracked / "manifest.json").exists():
        shutil.rmtree(root, ignore_errors=True)
        _build(root)
    from service import images
    from strm.data.drive import iter_frames, load_drive
    from support import jpeg

    drive = load_drive(root / "world" / "drives" / STREAMED)
    idx = np.arange(0, len(drive.frame_times), EVERY)
    jpegs = [jpeg(rgb) for _, rgb in iter_frames(drive.video, idx)]
    rgb = [images.decode(f, images.probe(f, None, images.Limits())) for f in jpegs]
    return Tracked(bundle, untracked, jpegs, [float(t) for t in drive.frame_times[idx]], rgb)


def _build(root: Path) -> None:
    from strm.data.dataset import open_dataset
    from strm.export.map_builder import add_latent_map
    from strm.export.testing import make_tiny_bundle
    from strm.export.tracker_builder import add_tracker
    from strm_cli.main import main as cli

    print("building the tracked bundle over the orthophoto crop (once: cached)", flush=True)
    world, data = root / "world", root / "ds.h5"
    assert cli(["simulate", str(world), "--ortho", str(CROP), *SIMULATE, "--quiet"]) == 0
    drives = sorted(str(p) for p in (world / "drives").iterdir())
    assert cli(["dataset", "build", str(world / "region"), *drives, "--out", str(data), "--fpp-size", "64",
                "--gmp-size", "32", "--quiet"]) == 0
    with open_dataset(data) as ds:
        box = tuple(ds.info.norm_bbox)
    bundle = make_tiny_bundle(root / "bundle", name="autzen", norm_bbox=box, region_bbox=box, fpp_size=(64, 64))
    add_latent_map(bundle, data, exclude_drives=[STREAMED], descriptor="thumbnail")
    add_tracker(bundle, data, exclude_drives=[STREAMED], dem=world / "region" / "dem.tif")
    without_tracker(bundle, root / "untracked")


def without_tracker(bundle: Path, out: Path) -> Path:
    """A copy of `bundle` less its tracker (its ground map and terrain go too): what the same model
    serves without it."""
    from strm.bundle.manifest import read_manifest, write_manifest
    from strm.export.tracker_builder import GROUND_MAP_FILE, TERRAIN_FILE

    shutil.copytree(bundle, out)
    for name in (GROUND_MAP_FILE, TERRAIN_FILE):
        (out / name).unlink(missing_ok=True)
    m = read_manifest(out)
    files = {k: v for k, v in m.files.items() if k not in (GROUND_MAP_FILE, TERRAIN_FILE)}
    write_manifest(out, m.model_copy(update={"tracker": None, "ground_map": None, "terrain": None, "files": files}))
    return out
