"""How long does `strm simulate` take for one hour of campus drive at 1 fps, 128x128?

Target (issue 3): <= 120 s on the 2-core dev machine. Runs the real simulator end to end:
world generation, GeoTIFF, rendering, MJPG video, RTK and phone logs.

    .venv/bin/python bench/simulate_speed.py [--duration-s 3600] [--fps 1] [--size 128]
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
        from strm.sim.presets import PRESETS
        from strm.sim.render import Appearance, Camera, Movers
        from strm.sim.world import generate_world
        import numpy as np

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="campus")
    ap.add_argument("--duration-s", type=float, default=3600.0)
    ap.add_argument("--fps", type=float, default=1.0)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--budget-s", type=float, default=120.0)
    args = ap.parse_args()
    print(json.dumps(measure(args.preset, args.duration_s, args.fps, args.size, args.budget_s), indent=2))

if __name__ == "__main__":
    main()
