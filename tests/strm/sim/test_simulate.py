"""The simulator: its worlds, sensors and the raw files it writes, end to end through
`strm simulate` -> `strm dataset build` on a tiny world."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest
from pyproj import Geod

from strm.data.dataset import open_dataset
from strm.sim import sensors
from strm.sim.presets import PRESETS
from strm.sim.render import Appearance, Camera
from strm.sim.simulate import SimConfig, simulate
from strm.sim.world import BUILDING, LANDMARK, TREE, generate_world
from strm_cli.commands import dataset as dataset_cmd
from strm_cli.commands import simulate as simulate_cmd

pytestmark = pytest.mark.slow  # a simulated world


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="strm")
    sub = parser.add_subparsers(dest="command")
    simulate_cmd.register(sub)
    dataset_cmd.register(sub)
    args = parser.parse_args(argv)
    return args.handler(args)


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    world = root / "world"
    assert cli(["simulate", str(world), "--preset", "tiny", "--drives", "2", "--seed", "5",
                "--duration-s", "90", "--fps", "2", "--quiet"]) == 0
    out = root / "ds.h5"
    drives = sorted(str(p) for p in (world / "drives").iterdir())
    assert cli(["dataset", "build", str(world / "region"), *drives, "--out", str(out), "--quiet"]) == 0
    return world, out


def test_simulate_writes_the_documented_raw_formats(tiny_world):
    world, _ = tiny_world
    assert (world / "region" / "base.tif").is_file()
    d0, d1 = world / "drives" / "drive_000", world / "drives" / "drive_001"
    assert {p.name for p in d0.iterdir()} == {"video.avi", "frames.csv", "rtk.csv", "phone.csv", "camera.json"}
    assert {p.name for p in d1.iterdir()} == {"video.avi", "frames.csv", "rtk.nmea", "phone.gpx", "camera.json"}
    import cv2
    cap = cv2.VideoCapture(str(d0 / "video.avi"))
    n = 0
    while cap.grab():
        n += 1
    assert n == 180 == len((d0 / "frames.csv").read_text().splitlines()) - 1
    meta = json.loads((world / "world.json").read_text())
    assert meta["crs"] == "EPSG:32633"
    # Different days: start times a day apart (plus a random hour).
    t0 = [d["t_start_unix_s"] for d in meta["drives"]]
    assert 86400 <= t0[1] - t0[0] < 2 * 86400


def test_simulate_then_build(tiny_world):
    _, out = tiny_world
    with open_dataset(out) as ds:
        assert ds.drives == ("drive_000", "drive_001")
        assert 100 < len(ds) < 180  # bad RTK stretches and the outage are dropped
        assert (ds.h_acc <= 5.0).all()
        assert ds.info.gmp_size == (128, 128) and ds.info.gmp_m_per_px == 0.5
        b = ds.info.region_bbox
        assert b.min_lat < 48.2 < b.max_lat and b.min_lon < 16.37 < b.max_lon
        phone_err = Geod(ellps="WGS84").inv(ds.lon, ds.lat, ds.phone_lon, ds.phone_lat)[2]
        assert np.isfinite(phone_err).mean() > 0.9
        assert 1.0 < np.nanmedian(phone_err) < 5.0
        # Street view, not a map: sky on top (bluish, bright), ground below (grey/dark).
        fpp = ds.fpp(np.arange(0, len(ds), 10)).astype(float)
        top, bottom = fpp[:, :20].mean(axis=(0, 1, 2)), fpp[:, -30:].mean(axis=(0, 1, 2))
        assert top[2] > top[0] and top.mean() > bottom.mean() + 20
        # GMP differs between frames (the crop follows the fix).
        g = ds.gmp([0, len(ds) - 1]).astype(float)
        assert np.abs(g[0] - g[1]).mean() > 5
    import torch  # noqa: F401  (the DataLoader-facing part)

    from strm.data.torch_dataset import make_splits
    train, val, test, split = make_splits(out, ["drive_001"], seq_len=4, frame_interval_s=3.0)
    assert len(train) > 0 and len(test) > 0
    item = train[0]
    assert item["fpp"].shape == (4, 3, 128, 128) and item["gmp"].shape == (4, 3, 128, 128)
    assert 0.0 <= float(item["fpp"].min()) and float(item["fpp"].max()) <= 1.0
    assert item["coords"].shape == (4, 2) and bool(((item["coords"] >= 0) & (item["coords"] <= 1)).all())
    assert int(test[0]["drive"]) == 1 and all(int(train[i]["drive"]) == 0 for i in range(len(train)))


def test_simulation_is_deterministic(tmp_path):
    cfg = SimConfig(preset="tiny", drives=1, seed=3, duration_s=8, fps=1, size=(32, 32), progress=False)
    simulate(tmp_path / "a", cfg)
    simulate(tmp_path / "b", cfg)
    simulate(tmp_path / "c", SimConfig(**{**cfg.__dict__, "seed": 4}))

    def rtk(w):
        return (w / "drives" / "drive_000" / "rtk.csv").read_text()

    assert rtk(tmp_path / "a") == rtk(tmp_path / "b") != rtk(tmp_path / "c")
    with pytest.raises(FileExistsError):
        simulate(tmp_path / "a", cfg)


def test_drives_rendered_in_parallel_are_the_drives_rendered_one_at_a_time(tmp_path):
    cfg = SimConfig(preset="tiny", drives=2, seed=3, duration_s=6, fps=1, size=(32, 32), progress=False)
    simulate(tmp_path / "serial", cfg)
    simulate(tmp_path / "parallel", SimConfig(**{**cfg.__dict__, "workers": 2}))
    for name in ("drive_000/rtk.csv", "drive_000/frames.csv", "drive_001/rtk.nmea", "drive_001/phone.gpx"):
        assert (tmp_path / "serial" / "drives" / name).read_bytes() == (tmp_path / "parallel" / "drives" / name).read_bytes()
    serial, parallel = (cv2.VideoCapture(str(tmp_path / w / "drives" / "drive_001" / "video.avi"))
                        for w in ("serial", "parallel"))
    frames = 0
    while True:
        ok_a, a = serial.read()
        ok_b, b = parallel.read()
        assert ok_a == ok_b
        if not ok_a:
            break
        np.testing.assert_array_equal(a, b)
        frames += 1
    assert frames == 6


def test_rtk_has_cm_noise_and_bad_stretches():
    rng = np.random.default_rng(0)
    t = np.arange(0, 900, 0.2)
    m = sensors.rtk(rng, t, np.zeros(len(t)), np.zeros(len(t)))
    good = m.keep & (m.h_acc < 1)
    err = np.hypot(m.x, m.y)
    assert np.median(err[good]) < 0.05
    assert 0.02 < np.mean(m.h_acc[m.keep] > 5) < 0.3
    assert np.median(err[m.keep & (m.h_acc > 5)]) > 1.0
    assert (~m.keep).sum() >= 15  # one outage of 3-6 s at 5 Hz


def test_phone_error_model_median_and_outliers():
    world = generate_world(PRESETS["campus"], 0)
    errs = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        t = np.arange(0, 1800.0)
        x = np.full(len(t), world.nodes[2]) + 0.5 * t % 100
        y = np.full(len(t), world.nodes[1])
        m = sensors.phone(rng, t, x, y, sensors.canyon_height(world, x, y))
        e = np.hypot(m.x - x, m.y - y)
        errs.append(e)
        # Bias varies slowly: away from outliers, consecutive errors are strongly correlated.
        ok = (e[:-1] < 10) & (e[1:] < 10)
        ex = m.x - x
        assert np.corrcoef(ex[:-1][ok], ex[1:][ok])[0, 1] > 0.6
    e = np.concatenate(errs)
    assert 2.0 <= np.median(e) <= 4.0
    assert 0.005 < np.mean(e > 10.0) < 0.15  # urban-canyon outliers


def test_presets_match_the_paper_scale():
    assert PRESETS["campus"].extent_m * np.sqrt(2) == pytest.approx(170, rel=0.05)
    assert PRESETS["downtown"].extent_m * np.sqrt(2) == pytest.approx(1300, rel=0.05)
    assert PRESETS["campus"].speed_mps == 0.66 and PRESETS["downtown"].speed_mps == 3.6


def test_world_is_informative_and_views_depend_on_place():
    world = generate_world(PRESETS["tiny"], 1)
    kinds = {int(k) for k in np.unique(world.kind)}
    assert {BUILDING, TREE, LANDMARK} <= kinds
    facades = world.facade[world.kind == BUILDING].reshape(-1, 3)
    assert len(np.unique(facades // 16, axis=0)) >= 5  # distinct facades
    cam = Camera(world, 64, 64)
    n = world.nodes
    places = [(n[0] + 1.2, n[0] + 6, 0.0), (n[-1] - 1.2, n[1] + 6, 180.0), (n[1] + 6, n[-1] + 1.2, 90.0)]
    days = [Appearance.random(np.random.default_rng(s)) for s in (1, 2)]
    def render(p, d):
        img = cam.render(*places[p], days[d], None, 0.0, np.random.default_rng(0)).astype(float)
        return (img - img.mean(axis=(0, 1))) / (img.std(axis=(0, 1)) + 1e-6)  # remove global light

    imgs = {(p, d): render(p, d) for p in range(3) for d in range(2)}
    same_place = np.mean([np.abs(imgs[(p, 0)] - imgs[(p, 1)]).mean() for p in range(3)])
    other_place = np.mean([np.abs(imgs[(p, 0)] - imgs[(q, 0)]).mean() for p in range(3) for q in range(3) if p != q])
    raw = cam.render(*places[0], days[0], None, 0.0, np.random.default_rng(0))
    assert raw.std() > 10  # not a flat image
    # Another day changes the image, but less than moving to another street does.
    assert same_place > 0.01 and other_place > 2 * same_place
