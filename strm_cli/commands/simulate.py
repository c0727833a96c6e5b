"""`strm simulate WORLD_DIR`: write a synthetic region and raw drives (docs/data-format.md)."""

from __future__ import annotations

import argparse


def _size(text: str) -> tuple[int, int]:
    """'128' -> (128, 128); '160x120' -> (160, 120) as (width, height)."""
    try:
        parts = [int(p) for p in text.lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or WxH, got {text!r}") from None
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or min(parts) < 8:
        raise argparse.ArgumentTypeError(f"expected N or WxH with sides >= 8, got {text!r}")
    return parts[0], parts[1]


def _pair(text: str) -> tuple[float, float]:
    """'44.05,-123.07' -> (44.05, -123.07)."""
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two comma-separated numbers, got {text!r}") from None
    return a, b


def _floats(n: int):
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}") from None
        if len(values) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
        return values
    return parse


def _speed(text: str) -> tuple[float, float]:
    """'4' -> (4, 4); '4,20' -> (4, 20): each drive's cruise speed is drawn from the range."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected V or MIN,MAX in m/s, got {text!r}") from None
    if len(values) == 1:
        values *= 2
    if len(values) != 2 or not 0 < values[0] <= values[1] <= 60:
        raise argparse.ArgumentTypeError(f"expected V or MIN,MAX with 0 < MIN <= MAX <= 60 m/s, got {text!r}")
    return values[0], values[1]


# --real-flight's values, each of which its own flag overrides (strm.sim.ortho.Flight.real).
_FLIGHT_FLAGS = {"relief_m": "terrain_relief_m", "dem": "dem", "altitude_error_m": "altitude_error_m",
                 "altitude_wander_m": "altitude_wander_m", "lens": "lens", "mount_roll_deg": "mount_roll_deg",
                 "mount_yaw_deg": "mount_yaw_deg", "gimbal_noise_deg": "gimbal_noise_deg",
                 "speed_mps": "speed_mps", "another_map": "another_map", "map_shift_m": "map_shift_m"}


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="simulate a world: region GeoTIFF + raw drives (needs the [data] extra)",
                              description=__doc__)
    p.add_argument("world_dir", metavar="WORLD_DIR")
    p.add_argument("--preset", choices=["campus", "downtown", "tiny"], default="campus")
    p.add_argument("--drives", type=int, default=4, help="number of drives (one per simulated day)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration-s", type=float, default=None, help="seconds per drive (default: preset)")
    p.add_argument("--fps", type=float, default=None, help="video frame rate (default: preset)")
    p.add_argument("--size", type=_size, default=None,
                   help="render size N or WxH (default 128; 256 with --ortho)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing region/ and drives/")
    p.add_argument("--workers", type=int, default=1,
                   help="drives rendered at once, one process each (the same world as one at a time; procedural only)")
    o = p.add_argument_group("a world from a real orthophoto (--ortho)")
    o.add_argument("--ortho", metavar="GEOTIFF", help="render the drives from this georeferenced image, any CRS, "
                                                      "with an oblique aerial camera (ignores --preset)")
    o.add_argument("--centre", type=_pair, metavar="LAT,LON", help="centre of the driven square (default: the image's)")
    o.add_argument("--extent-m", type=float, default=500.0, help="side of the driven square, metres (default 500)")
    o.add_argument("--altitude-m", type=float, default=25.0, help="camera height above the ground (default 25)")
    o.add_argument("--pitch-deg", type=_pair, default=(35.0, 45.0), metavar="MIN,MAX",
                   help="each drive's camera pitch below the horizon is drawn from this range (default 35,45)")
    o.add_argument("--hfov-deg", type=float, default=90.0, help="horizontal field of view (default 90)")
    o.add_argument("--speed-mps", type=_speed, default=None, metavar="V|MIN,MAX",
                   help="cruise speed, or a range each drive draws its own from (default 4; --real-flight 4,20); "
                        "slowed for turns")
    o.add_argument("--spacing-m", type=float, default=50.0, help="waypoint spacing of the route graph (default 50)")
    o.add_argument("--route", metavar="GEOJSON", help="fly along these LineStrings instead of a graph over the open area")
    o.add_argument("--no-traffic", action="store_true", help="no cars or people")
    o.add_argument("--credit", help="the image's attribution, kept as region/CREDIT.txt and printed by reports")
    o.add_argument("--first-drive", type=int, default=0, metavar="N",
                   help="number the drives from N: with the same seed and flags, drive N alone is re-rendered "
                        "as the full world renders it")
    r = p.add_argument_group("what a real flight adds (each off by default; --real-flight switches all on)")
    r.add_argument("--real-flight", action="store_true",
                   help="all of the below at typical values: 8 m of relief, camera.json's height off by up to 3 m, "
                        "mild barrel distortion, mount roll 3 and yaw 15 degrees, 1 degree gimbal noise, 4-20 m/s, "
                        "and the map as another year's survey")
    r.add_argument("--dem", metavar="GEOTIFF", default=None,
                   help="the ground's heights (any CRS, metres); written as region/dem.tif as a survey gives it")
    r.add_argument("--relief-m", type=float, default=None, help="procedural rolling relief, lowest to highest, metres")
    r.add_argument("--altitude-error-m", type=float, default=None,
                   help="the camera's true altitude is off camera.json's height by up to this (a barometric error)")
    r.add_argument("--altitude-wander-m", type=float, default=None, help="slow wander of the altitude (std, metres)")
    r.add_argument("--lens", type=_floats(5), default=None, metavar="K1,K2,P1,P2,K3",
                   help="OpenCV distortion coefficients of the lens (written to camera.json); a value that starts "
                        "with a minus sign needs '=': --lens=-0.12,0.03,0,0,0")
    r.add_argument("--mount-roll-deg", type=float, default=None, help="each drive's mount roll, within +- this")
    r.add_argument("--mount-yaw-deg", type=float, default=None,
                   help="each drive's camera heading off the direction of travel, within +- this")
    r.add_argument("--gimbal-noise-deg", type=float, default=None, help="attitude noise on yaw, pitch and roll (std)")
    r.add_argument("--another-map", action=argparse.BooleanOptionalAction, default=None,
                   help="region/base.tif as another year's survey: season, shadows, parked cars, another CRS and "
                        "resolution, a shifted georeference")
    r.add_argument("--map-shift-m", type=float, default=None, help="that survey's georeferencing error, metres")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from strm.bundle.errors import DataFormatError

    if args.drives < 1:
        raise SystemExit("strm simulate: --drives must be >= 1")
    try:
        meta = _simulate_ortho(args) if args.ortho else _simulate_procedural(args)
    except (FileExistsError, DataFormatError, ValueError) as exc:
        raise SystemExit(f"strm simulate: {exc}") from None
    for d in meta["drives"]:
        print(f"{d['name']}: {d['frames']} frames, {d['duration_s']:.0f} s, {d['rtk']} + {d['phone']}, "
              f"RTK h_acc>5 m {100 * d['rtk_bad_fraction']:.0f} %, phone median error "
              f"{d['phone_median_error_m']:.1f} m")
    print(f"wrote {args.world_dir}/region and {len(meta['drives'])} drives in {meta['seconds']:.1f} s")
    return 0


def _simulate_procedural(args: argparse.Namespace) -> dict:
    from strm.sim.simulate import SimConfig, simulate

    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    cfg = SimConfig(preset=args.preset, drives=args.drives, seed=args.seed, duration_s=args.duration_s,
                    fps=args.fps, size=args.size or (128, 128), progress=not args.quiet,
                    another_map=bool(args.another_map or args.real_flight), workers=args.workers)
    return simulate(args.world_dir, cfg, overwrite=args.overwrite)


def _simulate_ortho(args: argparse.Namespace) -> dict:
    import dataclasses

    from strm.sim.ortho import Flight, OrthoSimConfig, simulate_ortho

    if args.pitch_deg[0] > args.pitch_deg[1]:
        raise ValueError(f"--pitch-deg MIN,MAX needs MIN <= MAX, got {args.pitch_deg}")
    defaults = OrthoSimConfig(ortho=args.ortho)
    flight = Flight.real() if args.real_flight else Flight()
    overrides = {field: getattr(args, flag) for flag, field in _FLIGHT_FLAGS.items() if getattr(args, flag) is not None}
    flight = dataclasses.replace(flight, **overrides)
    speed = flight.speed_mps or (defaults.speed_mps, defaults.speed_mps)
    cfg = OrthoSimConfig(
        ortho=args.ortho, drives=args.drives, seed=args.seed, duration_s=args.duration_s or defaults.duration_s,
        fps=args.fps or defaults.fps, size=args.size or defaults.size,
        centre=args.centre, extent_m=args.extent_m, altitude_m=args.altitude_m, pitch_deg=args.pitch_deg,
        hfov_deg=args.hfov_deg, speed_mps=speed[0], spacing_m=args.spacing_m, route_geojson=args.route,
        traffic=not args.no_traffic, credit=args.credit, progress=not args.quiet, flight=flight,
        first_drive=args.first_drive)
    return simulate_ortho(args.world_dir, cfg, overwrite=args.overwrite)
