"""``ngif demo``: the main job. The bundled default subject animated by the bundled CMU walk: the
live preview window when there is a display, else a short turntable video (``demo.mp4``)."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from app.verbs.common import UsageError, bounded, emit


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="the default subject walking: a live window, or demo.mp4 without a display",
                       description="Animate the bundled default profile with the bundled CMU walk. With a display "
                                   "(DISPLAY or WAYLAND_DISPLAY set and a window can be opened) this is `ngif "
                                   "preview`; without one, `ngif record` writes a short turntable to --out and says "
                                   "where it is. Nothing to download or train.")
    p.add_argument("--out", type=Path, default=None,
                   help="the video (default: demo.mp4 without a display); given, the video is recorded even with a "
                        "display, as with --headless")
    p.add_argument("--seconds", type=bounded(float, 0, 86400, above=True), default=None,
                   help="length of the video (default: 4); in the live window, close it after this long")
    p.add_argument("--resolution", type=bounded(int, 16, 1024), default=128, help="grid resolution (default: %(default)s)")
    p.add_argument("--size", default="960x540", help="video frame size WxH (default: %(default)s)")
    p.add_argument("--headless", action="store_true", help="record the video even when there is a display")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    p.add_argument("--json", action="store_true",
                   help="machine-readable summary (the video's path; in the live window, its redraw and mesh rates)")
    p.set_defaults(func=run)


def has_display() -> bool:
    """A display a window could open on (glfw is the judge; this only looks for one first)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def run(args: argparse.Namespace) -> int:
    # an --out given asks for the video: the window opened instead and left it unwritten, saying nothing
    window = not args.headless and args.out is None and has_display()
    args.out = Path("demo.mp4") if args.out is None else args.out
    if window:
        try:
            return _window(args)
        except RuntimeError as e:  # glfw could not open a window here: fall back to the video
            print(f"ngif demo: no window ({e}); recording {args.out} instead", file=sys.stderr)
    from app.record import RecordError, parse_size, record, summary_text
    try:
        size = parse_size(args.size)
    except RecordError as e:
        raise UsageError(f"--size: {e}") from None
    out = args.out
    if out.is_dir():
        raise UsageError(f"{out}: a folder, not a video file (--out elsewhere)")
    if out.exists() and not args.force:
        raise UsageError(f"{out} exists (--force to overwrite, or --out elsewhere)")
    res = record(profile="default", motion="default", out=out, seconds=args.seconds or 4.0, fps=24.0, size=size,
                 resolution=args.resolution, turntable=True, elevation=10.0, force=args.force, preset="veryfast",
                 zoom=1.3,
                 progress=not args.json, command=args.command_line)
    emit(res, args.json, summary_text(res) + f"\nthe demo video is {Path(res['out']).resolve()}"
         if res.get("out") else summary_text(res))
    return 130 if res.get("interrupted") else 0


def _window(args: argparse.Namespace) -> int:
    from app.verbs.preview import open_preview
    from app.window.preview import PreviewConfig
    from runtime.poses import open_motion
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    from runtime.profile import load_profile
    from runtime.stream import SequencePlayer
    from app.verbs.motion import playable
    player = SequencePlayer(playable(open_motion(DEFAULT_MOTION_PATH), quiet=True), loop=True).start()
    app = open_preview(load_profile("default"), player, "CMU walk", PreviewConfig(resolution=args.resolution))
    print("ngif demo: the live preview (H: keys, Esc: quit; --out FILE records the video instead)", file=sys.stderr)
    st = app.run(args.seconds)
    emit(st, args.json, f"demo: {st['draws_per_s']} redraws/s, {st['meshes_per_s']} meshes/s at grid {st['resolution']}")
    return 0
