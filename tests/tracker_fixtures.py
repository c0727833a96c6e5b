"""A tracked bundle over a world rendered from a real orthophoto (a crop of Autzen), shared by
the tracker and service tests: three days of a real flight (relief with its DEM, camera.json's
height off by up to 3 m, lens distortion, mount offsets, gimbal noise, the map as another year's
survey, shifted a metre), a dataset of all, maps of the first two."""

from __future__ import annotations

from pathlib import Path

from strm.data.dataset import open_dataset
from strm.export.map_builder import add_latent_map
from strm.export.tracker_builder import add_tracker
from strm_cli.main import main as cli

FIXTURE = Path(__file__).parent / "fixtures" / "autzen_crop.tif"


def simulate_crop_world(world: Path, drives: int, seed: int, duration_s: float, extent_m: float, spacing_m: float,
                        *extra: str) -> Path:
    """`strm simulate --ortho` over the test crop: 64 px frames at 5 fps."""
    assert cli(["simulate", str(world), "--ortho", str(FIXTURE), "--drives", str(drives), "--seed", str(seed),
                "--duration-s", str(duration_s), "--fps", "5", "--size", "64", "--extent-m", str(extent_m),
                "--spacing-m", str(spacing_m), "--quiet", *extra]) == 0
    return world


def make_tracked(root: Path):
    """A world of three days, a dataset of all, and a bundle whose maps hold the first two, under
    `root`: -> (world, dataset, bundle). conftest.py's session fixture `tracked` builds it once."""
    from strm.export.testing import make_tiny_bundle

    world = simulate_crop_world(root / "world", 3, 11, 240, 100, 25, "--real-flight", "--speed-mps", "4,8")
    data = root / "ds.h5"
    drives = sorted(str(p) for p in (world / "drives").iterdir())
    assert cli(["dataset", "build", str(world / "region"), *drives, "--out", str(data), "--fpp-size", "64",
                "--gmp-size", "32", "--quiet"]) == 0
    with open_dataset(data) as ds:
        box = tuple(ds.info.norm_bbox)
    bundle = make_tiny_bundle(root / "bundle", name="autzen", norm_bbox=box, region_bbox=box, fpp_size=(64, 64))
    add_latent_map(bundle, data, exclude_drives=["drive_002"], descriptor="thumbnail")
    add_tracker(bundle, data, exclude_drives=["drive_002"], dem=world / "region" / "dem.tif")
    return world, data, bundle


