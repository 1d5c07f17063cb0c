"""``ngif preview``: the live preview window, fed by a motion file (looping) or a live source."""
from __future__ import annotations

import argparse
from pathlib import Path

from app.verbs.common import UsageError, bounded


def add_source_arguments(p: argparse.ArgumentParser) -> None:
    """--profile and the pose source, shared with ``ngif demo``."""
    p.add_argument("--profile", default="default", help="profile file or bundled name (default: %(default)s)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--motion", default=None, metavar="FILE|NAME",
                     help="BVH, AMASS .npz or AIST++ .pkl motion, played at its own rate and looped (default: the bundled walk)")
    src.add_argument("--listen", default=None, metavar="URL",
                     help="a live pose stream: tcp://HOST:PORT or udp://HOST:PORT (the native protocol; "
                          "`ngif send` speaks it)")
    src.add_argument("--vmc", nargs="?", const=-1, type=bounded(int, 0, 65535), default=None, metavar="PORT",
                     help="a VMC (Virtual Motion Capture) stream over UDP (default port 39539)")
    from app.verbs.motion import add_bvh_arguments, add_playback_arguments
    add_bvh_arguments(p)
    add_playback_arguments(p)


def add_parser(sub) -> None:
    from app.window.preview import KEYS, MOUSE_HELP
    keys = "; ".join(f"{b.label}: {b.help}" for b in KEYS if b.label)
    mouse = "; ".join(f"{k}: {v}" for k, v in MOUSE_HELP)
    p = sub.add_parser("preview", help="live preview window of a profile animated by a motion file or a stream",
                       description="Open a window that draws the subject as the runtime meshes it, pose after pose. "
                                   f"Keys: {keys}. Mouse: {mouse}.")
    add_source_arguments(p)
    p.add_argument("--resolution", type=int, choices=(64, 128, 256), default=128,
                   help="grid resolution at start (default: %(default)s)")
    p.add_argument("--size", default="1280x720", help="window size WxH (default: %(default)s)")
    p.add_argument("--speed", type=bounded(float, 0, 1000, above=True), default=1.0, help="playback speed of --motion (default: %(default)s)")
    p.add_argument("--skeleton", action="store_true", help="draw the skeleton at start (key K)")
    p.add_argument("--betas", default=None, metavar="B0,B1,...",
                   help="body shape of a multi-subject profile (keys B, Z, X change it live); default: the "
                        "source's betas when it has them (a stream's, or a file's of the default body's own shape; "
                        "an AMASS file's SMPL+H betas are not the default body's), else the profile's")
    p.add_argument("--seconds", type=bounded(float, 0, 1e7), default=None, help="close by itself after this long (scripts, tests)")
    p.add_argument("--out-dir", type=Path, default=Path("."), help="where screenshots and recordings go")
    p.add_argument("--hud", choices=("auto", "full", "compact", "off"), default="auto",
                   help="the figures panel: full, compact (the mesh rate and the source), off, or auto: full in a "
                        "window 1100 pixels wide or more, compact in a smaller one (key I cycles them; default: "
                        "%(default)s)")
    p.add_argument("--max-fps", type=bounded(float, 0, 1000), default=30.0,
                   help="redraws per second at most (0: redraw every refresh, even when nothing changed)")
    p.add_argument("--json", action="store_true",
                   help="at the end, the run's rates as JSON: redraws and draw time (render), meshes per second, "
                        "latency and ms per stage (field)")
    p.set_defaults(func=run)


def open_source(args: argparse.Namespace, speed: float = 1.0):
    """(source, label, parents of the retargeted body) for --motion/--listen/--vmc (the walk by default)."""
    if args.listen:
        from app.verbs.motion import listening_at, open_live
        src = open_live(args.listen)
        return src, listening_at(src, args.listen)
    if args.vmc is not None:
        from app.verbs.motion import listening_at, open_live
        url = "vmc://127.0.0.1" + ("" if args.vmc < 0 else f":{args.vmc}")
        src = open_live(url)
        return src, listening_at(src, url)
    from runtime import bundled
    from runtime.poses import open_motion
    from runtime.stream import SequencePlayer
    path = bundled.resolve(bundled.MOTIONS, args.motion or "default")
    from app.verbs.motion import bvh_options, playable
    seq = playable(open_motion(path, **bvh_options(args)), getattr(args, "keep_calibration", False), "ngif preview")
    return SequencePlayer(seq, speed=speed, loop=True).start(), Path(path).name


def parse_betas(text: str | None, what: str = "--betas"):
    """``"0.5,-1,2"`` -> array, or None; errors name the option."""
    import numpy as np
    if text is None:
        return None
    try:
        b = np.array([float(x) for x in text.split(",") if x.strip()], dtype=float)
    except ValueError:
        raise UsageError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if not (len(b) and np.all(np.isfinite(b)) and np.all(np.abs(b) <= 10)):
        raise UsageError(f"{what}: expected one or more finite values within +-10, got {text!r}")
    return b


class BetasHolder:
    """The body shape the window asks for (None: the source's or the profile's), read by the producer."""

    def __init__(self, betas=None) -> None:
        self.betas = betas


def make_producer_factory(profile, holder: BetasHolder | None = None):
    from runtime.field import FieldConfig, SubjectField
    from runtime.poses.frame import PoseFrame
    from runtime.stream import surface_producer
    from runtime.surface import SurfaceConfig, SurfaceExtractor
    # No spinning: the window's drawing (a software renderer, often) needs the cores between calls.
    fld = SubjectField(profile, FieldConfig(spin=False))

    def make(res: int):
        produce = surface_producer(SurfaceExtractor(fld, SurfaceConfig(resolution=res)))
        if holder is None:
            return produce

        def with_betas(frame: PoseFrame):
            if holder.betas is not None:
                frame = PoseFrame(pose=frame.pose, trans=frame.trans, t=frame.t, betas=holder.betas)
            return produce(frame)
        return with_betas
    make.close = fld.close  # the app calls it when it closes: the field's worker threads stop
    return make


def open_preview(prof, source, label: str, cfg, betas=None):
    """The window for profile ``prof`` fed by ``source`` (owned from here on: closed if the window
    cannot open); ``betas`` for a multi-subject profile (keys B/Z/X then change them)."""
    from app.window.preview import PreviewApp
    holder = BetasHolder(betas)
    try:
        app = PreviewApp(source, make_producer_factory(prof, holder), cfg, parents=prof.parents, source_label=label)
    except BaseException:
        source.close()
        raise
    app.rest_joints = prof.rest_joints
    seq = getattr(source, "seq", None)
    if seq is not None and not prof.takes_betas:  # a file: the ground where the body's feet stand over it
        from app.record import motion_floor
        app.ground = motion_floor(prof, seq)
    if prof.takes_betas:
        app.enable_betas(holder, prof.betas)
    return app


def run(args: argparse.Namespace) -> int:
    from runtime.fileio import check_writable
    from runtime.profile import load_profile
    from app.window.preview import PreviewConfig
    from app.record import RecordError, parse_size
    try:
        size = parse_size(args.size, even=False)  # a window may be odd-sized (recordings crop to even)
    except RecordError as e:
        raise UsageError(f"--size: {e}") from None
    prof = load_profile(args.profile)
    betas = parse_betas(args.betas)
    if betas is not None and not prof.takes_betas:
        raise UsageError(f"--betas: {prof.path} is a single-subject profile (its shape is fixed)")
    try:  # screenshots and recordings go there: refused now, not when P is pressed
        check_writable(args.out_dir / "ngif-preview.png", make_folder=True)
    except OSError as e:
        raise UsageError(f"--out-dir: {e.filename}: {e.strerror}") from None
    source, label = open_source(args, args.speed)
    cfg = PreviewConfig(size=size, resolution=args.resolution, skeleton=args.skeleton, screenshot_dir=args.out_dir,
                        hud=args.hud,
                        max_fps=args.max_fps)
    try:
        app = open_preview(prof, source, label, cfg, betas)
    except RuntimeError as e:  # no display, or no OpenGL 3.3 window on it: say so in one line
        raise UsageError(str(e)) from None
    if args.max_fps == 0:
        app.always_redraw = True
    st = app.run(args.seconds)
    from app.verbs.common import emit
    emit(st, args.json, f"preview: {st['draws_per_s']} redraws/s ({st['draw_ms_mean']} ms each), "
                        f"{st['meshes_per_s']} meshes/s at grid {st['resolution']}")
    return 0
