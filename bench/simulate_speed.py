"""How long does `strm simulate` take for one hour of campus drive at 1 fps, 128x128?
And how many frames per second does `strm simulate --ortho` render at 256x256?

Targets: <= 120 s for the campus hour (issue 3); >= 100 rendered frames/s for the orthophoto
world (issue 13), on the 2-core dev machine. Runs the real simulator end to end: world (or
orthophoto), GeoTIFF, rendering, MJPG video, RTK and phone logs.

    .venv/bin/python bench/simulate_speed.py [--duration-s 3600] [--fps 1] [--size 128]
    .venv/bin/python bench/simulate_speed.py --ortho ../shared/orthophotos/autzen.tif [--duration-s 120]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from strm.sim.simulate import SimConfig, simulate


def measure(preset: str = "campus", duration_s: float = 3600.0, fps: float = 1.0, size: int = 128,
            budget_s: float = 120.0) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = SimConfig(preset=preset, drives=1, seed=0, duration_s=duration_s, fps=fps,
                        size=(size, size), progress=False)
        start = time.perf_counter()
        meta = simulate(Path(tmp) / "world", cfg)
        seconds = time.perf_counter() - start
        frames = meta["drives"][0]["frames"]
        # Render-only share, from a separate short timing (no I/O).
        import numpy as np

        from strm.sim.presets import PRESETS
        from strm.sim.render import Appearance, Camera, Movers
        from strm.sim.world import generate_world

        world = generate_world(PRESETS[preset], 0)
        cam = Camera(world, size, size)
        rng = np.random.default_rng(0)
        look, movers = Appearance.random(rng), Movers.random(world, rng)
        x0 = float(world.nodes[0])
        t = time.perf_counter()
        for i in range(200):
            cam.render(x0 + 1.5, x0 + 0.3 * i, 0.0, look, movers, float(i), rng)
        render_ms = (time.perf_counter() - t) / 200 * 1000
    return {"preset": preset, "duration_s": duration_s, "fps": fps, "size": size,
            "frames": frames, "seconds": round(seconds, 1), "frames_per_s": round(frames / seconds, 1),
            "render_ms_per_frame": round(render_ms, 2), "budget_s": budget_s,
            "within_budget": seconds <= budget_s}


def measure_ortho(ortho: str, duration_s: float = 120.0, fps: float = 5.0, size: int = 256,
                  target_fps: float = 100.0) -> dict:
    """One drive over the orthophoto, end to end; and the renderer alone (no video, no logs)."""
    import numpy as np

    from strm.sim.aerial import AerialDay, AerialMovers, AerialRenderer
    from strm.sim.ortho import Flight, OrthoSimConfig, simulate_ortho
    from strm.sim.ortho_region import load_ortho
    from strm.sim.raycast import Lens
    from strm.sim.routes import grid_graph
    from strm.sim.terrain import procedural_terrain

    with tempfile.TemporaryDirectory() as tmp:
        cfg = OrthoSimConfig(ortho=ortho, drives=1, duration_s=duration_s, fps=fps, size=(size, size), progress=False,
                             flight=Flight.real())
        start = time.perf_counter()
        meta = simulate_ortho(Path(tmp) / "world", cfg)
        seconds = time.perf_counter() - start
    region = load_ortho(ortho, None, cfg.extent_m, cfg.view_margin_m)
    mask, cell = region.open_mask()
    rng = np.random.default_rng(0)
    graph = grid_graph(mask, cell, region.top_left_m, region.extent_m, cfg.spacing_m, rng)
    terrain = procedural_terrain(region, 8.0, rng)
    lens = Lens.from_fov(size, size, cfg.hfov_deg, k1=-0.12, k2=0.03)
    renderer = AerialRenderer(region.rgb, region.res_m, region.top_left_m, lens, AerialDay.random(rng),
                              AerialMovers.random(graph, region.extent_m, rng), rng, terrain)
    x, y = graph.nodes[len(graph.nodes) // 2]
    t = time.perf_counter()
    for i in range(300):
        renderer.render(float(x), float(y + 0.8 * i), 25.0 + float(terrain.height(x, y)), 30.0, 40.0, 2.0, 0.2 * i)
    render_fps = 300 / (time.perf_counter() - t)
    frames = meta["drives"][0]["frames"]
    return {"ortho": Path(ortho).name, "duration_s": duration_s, "fps": fps, "size": size, "frames": frames,
            "seconds": round(seconds, 1), "frames_per_s_end_to_end": round(frames / seconds, 1),
            "render_frames_per_s": round(render_fps, 1), "target_frames_per_s": target_fps,
            "meets_target": render_fps >= target_fps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="campus")
    ap.add_argument("--duration-s", type=float, default=None, help="default 3600 (120 with --ortho)")
    ap.add_argument("--fps", type=float, default=1.0)
    ap.add_argument("--size", type=int, default=None, help="default 128 (256 with --ortho)")
    ap.add_argument("--budget-s", type=float, default=120.0)
    ap.add_argument("--ortho", metavar="GEOTIFF", help="measure `strm simulate --ortho` over this image instead")
    args = ap.parse_args()
    if args.ortho:
        result = measure_ortho(args.ortho, duration_s=args.duration_s or 120.0, size=args.size or 256)
    else:
        result = measure(args.preset, args.duration_s or 3600.0, args.fps, args.size or 128, args.budget_s)
    print(json.dumps(result, indent=2))

if __name__ == "__main__":
    main()
