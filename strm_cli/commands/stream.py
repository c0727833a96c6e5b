"""strm stream VIDEO --server HOST:PORT: stream a video over gRPC, show live fixes, write the track.

VIDEO is a video file, a drive folder (its video and the capture times of frames.csv) or a
camera index. Built on the client library (clients/python, `strm_client`): the stream reconnects
and resumes its session on UNAVAILABLE; several comma-separated servers are tried in turn.
"""

from __future__ import annotations

import argparse
import sys


def _latlon(text: str) -> tuple[float, float]:
    try:
        lat, lon = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"{text!r} is not a WGS84 position")
    return lat, lon


def register(subparsers) -> None:
    p = subparsers.add_parser("stream", help="stream a video to the service over gRPC; live fixes, GPX/GeoJSON track",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("video", metavar="VIDEO", help="video file, drive folder, or camera index")
    p.add_argument("--server", required=True, help="HOST:PORT of the gRPC listener (several: comma-separated)")
    p.add_argument("--prior", type=_latlon, help="LAT,LON that picks the first model")
    p.add_argument("--model", help="pin a model: name, name@version or name@alias")
    p.add_argument("--gpx", metavar="OUT.gpx", help="write the track as GPX")
    p.add_argument("--geojson", metavar="OUT.json", help="write the track as GeoJSON")
    p.add_argument("--every-s", type=float, default=1.0,
                   help="stream the frame nearest each multiple of this many seconds from the first (default 1; 0 = all)")
    p.add_argument("--start-time", type=float, help="unix time of the video's first frame (default: now)")
    p.add_argument("--api-key", help="API key (default: $STRM_API_KEY)")
    p.add_argument("--print-every", type=int, default=0, metavar="N", help="also print every N-th fix as a line")
    p.add_argument("--quiet", action="store_true", help="no live display")
    p.set_defaults(handler=run)


def frame_source(video: str, every_s: float | None, start_time: float | None):
    """(frames iterator, expected count or None) for a file, a drive folder or a camera index."""
    from pathlib import Path

    from strm_client.frames import camera_frames, video_frame_count, video_frames

    if video.isdigit() and not Path(video).exists():
        return camera_frames(int(video), every_s), None
    path = Path(video)
    if path.is_dir():
        return drive_frames(path, every_s)
    n = video_frame_count(path)
    if n and every_s:
        import cv2

        cap = cv2.VideoCapture(str(path))
        fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        cap.release()
        n = int(n / fps / every_s) + 1 if fps > 0 else None
    return video_frames(path, every_s, start_time), n


def drive_frames(folder, every_s: float | None):
    """(frames, their count): a drive folder's video with its recorded capture times
    (docs/data-format.md), from the video and frames.csv (or video.json); its RTK and phone logs
    are not needed."""
    import numpy as np

    from strm.data.drive import find_video, iter_frames, video_frame_times
    from strm_client.frames import Frame, encode_rgb, nearest_to_grid

    video = find_video(folder)
    times, note = video_frame_times(folder, video)
    if note:
        print(f"strm stream: warning: {note}", file=sys.stderr)
    keep = [i for _, i in nearest_to_grid(((float(t), i) for i, t in enumerate(times)), every_s)]

    def frames():
        for i, rgb in iter_frames(video, np.asarray(keep)):
            data, enc, w, h = encode_rgb(rgb)
            yield Frame(float(times[i]), data, enc, w, h)
    return frames(), len(keep)


def started(frames, source: str):
    """The same frames, the first one read now: opening the source (and its errors) comes first."""
    import itertools

    first = next(frames, None)
    if first is None:
        raise ValueError(f"{source}: no frames to stream")
    return itertools.chain([first], frames)


def stream_with_display(results, total: int | None, quiet: bool, print_every: int = 0, console=None):
    """Consume a FixStream with a rich progress display; returns the list of results."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = console or Console(stderr=True)
    out = []
    progress = Progress(TextColumn("[bold]stream"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                        TextColumn("{task.description}"), console=console, disable=quiet, transient=False)
    told = False  # why frames this sparse never leave warm-up: said once
    with progress:
        task = progress.add_task("", total=total)
        for r in results:
            out.append(r)
            if r.warming_reason and not told:
                progress.console.print(f"[yellow]warming[/yellow]: {r.warming_reason}", highlight=False)
                told = True
            if r.ok:
                desc = (f"#{r.sequence} {r.fix.lat:.6f}, {r.fix.lon:.6f} ±{r.fix.horizontal_accuracy_m:.1f} m "
                        f"{r.model}{' warming' if r.warming else ''}")
            else:
                desc = f"#{r.sequence} [red]error {r.code}: {r.message}[/red]"
            progress.update(task, advance=1, description=desc)
            if print_every and len(out) % print_every == 0:
                progress.console.print(desc, highlight=False)
        progress.update(task, total=len(out))  # the count was an estimate from the container's header
    return out


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from strm_client import Client
    from strm_client.tracks import write_geojson, write_gpx

    console = Console(stderr=True)
    every = args.every_s or None
    frames, total = frame_source(args.video, every, args.start_time)
    frames = started(frames, args.video)  # a missing or unreadable source fails here, before any connection

    def on_event(kind, info):
        console.print(f"[yellow]{kind}[/yellow]: {info['code']} from {info['from']}; resuming session "
                      f"{info['session_id']} on {info['to']} ({info['unanswered']} frames to resend)")

    with Client(args.server.split(","), api_key=args.api_key) as client:
        stream = client.stream(frames, prior=args.prior, model=args.model, on_event=on_event)
        results = stream_with_display(stream, total, args.quiet, args.print_every, console)
    ok = [r for r in results if r.ok]
    console.print(f"{len(results)} frames, {len(ok)} fixes, session {stream.session_id}, "
                  f"{stream.reconnects} reconnects")
    if args.gpx:
        console.print(f"GPX: {write_gpx(args.gpx, results)}")
    if args.geojson:
        console.print(f"GeoJSON: {write_geojson(args.geojson, results)}")
    return 0 if ok or not results else 1
