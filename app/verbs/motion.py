"""``ngif motion``: inspect a motion file, or convert it to an AMASS-style SMPL npz."""
from __future__ import annotations

import argparse
from pathlib import Path

from app.verbs.common import UsageError, add_json_flag, bounded, emit


def _motion_file(arg: str) -> Path:
    from runtime import bundled
    return bundled.resolve(bundled.MOTIONS, arg)


def add_bvh_arguments(p) -> None:
    """How a BVH file is read: --joint-map, --up, --torso (here, and for ``ngif preview``/``ngif record``/``ngif
    synth``'s --motion)."""
    from runtime.poses.frame import UP_AXES
    from runtime.poses.retarget import TORSO_MODES
    p.add_argument("--joint-map", type=Path, default=None, metavar="FILE.json",
                   help="for a BVH file: a JSON file of {BVH joint: SMPL joint} laid over the detected map, when it "
                        "is wrong or finds too little: only the entries to change (null unmaps a BVH joint)")
    p.add_argument("--up", choices=UP_AXES, default="auto",
                   help="the file's up axis; -y / -z for a skeleton that hangs head down along +Y / +Z (write "
                        "--up=-y) (default: auto: a BVH's from its skeleton's rest pose, head down included, an "
                        ".npz's from its 'up' key, else Z as AMASS)")
    p.add_argument("--torso", choices=TORSO_MODES, default="rest",
                   help="for a BVH file: 'rest' turns SMPL's pelvis, spine, neck and collars by the rig's torso "
                        "rotation from its rest pose, so a rig standing in its rest pose gives SMPL's own upright "
                        "torso whatever its proportions; 'directions' matches the torso's bone directions like "
                        "the limbs' (before 2026-12-23: a rig of other proportions leans) (default: %(default)s)")


def add_playback_arguments(p) -> None:
    """How a motion file is played (``ngif preview``, ``ngif record``, ``ngif send``)."""
    p.add_argument("--keep-calibration", action="store_true",
                   help="play the calibration pose a motion file may open with (the rig's T-pose held for a frame "
                        "or a few, then a jump into the motion, as the bundled CMU walk's frame 0), which is skipped "
                        "by default: it shows as a pop at the start and on every loop")


def playable(seq, keep: bool = False, verb: str = "ngif", quiet: bool = False):
    """``seq`` without the calibration frames it opens with (:func:`runtime.poses.frame.calibration_frames`)
    unless ``keep``, saying so on stderr; the frames after it keep their times from the new start."""
    from runtime.poses.frame import calibration_frames
    k = 0 if keep else calibration_frames(seq)
    if not k:
        return seq
    if not quiet:
        import sys
        which = "frame 0" if k == 1 else f"frames 0-{k - 1}"
        print(f"{verb}: {Path(seq.source).name}: skipping {which}, a calibration pose before the motion "
              "(--keep-calibration plays it)", file=sys.stderr)
    return seq.slice(k)


def bvh_options(args: argparse.Namespace) -> dict:
    """The keyword arguments of ``runtime.poses.open_motion`` that --joint-map, --up and --torso give (for
    any motion file: the .npz reader refuses a joint map, reads --up and has no torso to retarget)."""
    return dict(joint_map=args.joint_map, up=args.up, torso=args.torso)


def _source_options(p) -> None:
    p.add_argument("file", type=_motion_file, metavar="FILE|NAME",
                   help="motion file: .bvh (any skeleton), AMASS-style .npz or an AIST++ .pkl, or a bundled motion by name "
                        "('default' is the bundled CMU walk)")
    add_bvh_arguments(p)
    p.add_argument("--body", default=None, metavar="FILE|NAME",
                   help="SMPL-format body to retarget onto, or a bundled body by name (default: default)")


def add_parser(sub) -> None:
    p = sub.add_parser("motion", help="inspect or convert motion files (BVH, AMASS)",
                       description="Inspect or convert motion files; BVH skeletons are retargeted onto SMPL.")
    msub = p.add_subparsers(dest="motion_cmd", required=True, metavar="{inspect,convert,listen}")
    ip = msub.add_parser("inspect", help="frames, fps, duration, detected convention, joint map",
                         description="Frames, fps, duration, detected convention, joint map, missing joints.")
    _source_options(ip)
    add_json_flag(ip)
    ip.set_defaults(func=run_inspect)
    cp = msub.add_parser("convert", help="to an AMASS npz (poses (N,156) SMPL+H, betas, trans, mocap_framerate)",
                         description="Convert to AMASS's own npz layout, which AMASS's tools read: poses (N, 156) "
                                     "SMPL+H (the fingers zero), betas (16,), dmpls, trans (N, 3), mocap_framerate, "
                                     "gender, Z up; beside them poses_smpl (N, 72), the SMPL pose whole (SMPL's two "
                                     "hand joints too), which ngif reads back. Without --fps every source frame is kept.")
    _source_options(cp)
    cp.add_argument("--out", type=Path, required=True, help="output .npz")
    cp.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    cp.add_argument("--fps", type=bounded(float, 0, 1e6, above=True), default=None,
                    help="resample to this frame rate (default: keep the source's frames)")
    cp.add_argument("--with-joints", action="store_true",
                    help="also store joints (N, 24, 3): posed SMPL joints of the body, Y-up metres")
    add_json_flag(cp)
    cp.set_defaults(func=run_convert)
    lp = msub.add_parser("listen", help="receive a live pose stream and report what arrives",
                         description="Listen for live poses (native protocol over TCP/UDP, or VMC) and print "
                                     "the rate, the newest pose and the dropped-message counters once a second.")
    lp.add_argument("url", nargs="?", default="tcp://127.0.0.1:9750",
                    help="tcp://HOST:PORT, udp://HOST:PORT or vmc://HOST:PORT (default: %(default)s)")
    lp.add_argument("--seconds", type=bounded(float, 0, 1e7), default=None, help="stop after this long (default: until Ctrl-C)")
    add_json_flag(lp)
    lp.set_defaults(func=run_listen)


def _open(args, fps=None):
    from runtime.body import load_body_model
    from runtime.poses import open_motion
    body = load_body_model(args.body)
    return body, open_motion(args.file, body=body, fps=fps, **bvh_options(args))


def _open_bvh(args):
    """The parsed BVH as well as its retarget, parsing the file once."""
    from runtime.body import load_body_model
    from runtime.poses.bvh import load_bvh
    from runtime.poses.retarget import retarget_with_map_file
    if not args.file.exists():
        from runtime.poses.frame import PoseSourceError
        raise PoseSourceError(f"{args.file}: no such file")
    body = load_body_model(args.body)
    motion = load_bvh(args.file)
    return body, motion, retarget_with_map_file(motion, body, args.joint_map, up=args.up, torso=args.torso)


def _summary(seq) -> dict:
    m = seq.meta
    info = {"file": seq.source, "frames": seq.num_frames, "fps": round(seq.fps, 6),
            "duration_s": round(seq.duration, 4)}
    for k in ("convention", "joint_map", "missing_smpl_joints", "folded_bvh_joints", "scale_m_per_unit",
              "up", "up_from", "rest_up", "rest_stands", "torso", "layout", "gender", "up_in_file"):
        if k in m:
            info[k] = m[k]
    return info


def run_inspect(args: argparse.Namespace) -> int:
    is_bvh = args.file.suffix.lower() == ".bvh"
    if is_bvh:
        body, motion, seq = _open_bvh(args)
    else:
        body, seq = _open(args)
    info = _summary(seq)
    if is_bvh:
        import numpy as np
        from runtime.poses.retarget import CHECK_JOINTS, LIMB_ROOT, pair_errors
        # the limbs from their roots, and the torso (pelvis to neck), which the limbs' figure cannot
        # see lying down: one pass of forward kinematics over the motion
        torso = ("neck", "pelvis")
        errs = pair_errors(seq, motion, body, [(j, LIMB_ROOT[j]) for j in CHECK_JOINTS] + [torso])
        for key, got in (("limb", [e for p, e in errs.items() if p != torso]), ("torso", [errs.get(torso)])):
            got = [e for e in got if e is not None]
            info[f"retarget_{key}_direction_error_deg"] = round(float(np.mean(got)), 3) if got else None
    from runtime.poses.frame import calibration_frames
    info["calibration_frames"] = calibration_frames(seq)
    lines = [f"{info['file']}: {info['frames']} frame{'' if info['frames'] == 1 else 's'} at {info['fps']:g} fps ({info['duration_s']:.2f} s)"]
    if info["calibration_frames"]:
        k = info["calibration_frames"]
        lines.append(f"  calibration pose: {'frame 0' if k == 1 else f'frames 0-{k - 1}'} (the players start at "
                     f"frame {k}; --keep-calibration plays it)")
    if "convention" in info:
        conv = info["convention"]
        extra = [said for w, said in ((" mirrored", "left and right from the skeleton"),
                                      (" + tree", "the rest read from the skeleton's shape")) if w in conv]
        how = ("read from the skeleton's shape" if conv == "tree" else
               ", ".join(["joint names", *extra]) if extra else "detected from joint names")
        lines.append(f"  convention: {info['convention']} ({how})"
                     if args.joint_map is None else f"  joint map: {args.joint_map} ({info['convention']})")
        lines.append("  joint map: " + ", ".join(f"{k}->{v}" for k, v in info["joint_map"].items()))
        lines.append(f"  SMPL joints missing (identity): {', '.join(info['missing_smpl_joints']) or 'none'}")
        lines.append(f"  BVH joints folded into their parent: {', '.join(info['folded_bvh_joints']) or 'none'}")
        rest = info.get("rest_up", info["up"])
        lines.append(f"  up axis: {info['up']} ({info['up_from']})"
                     + (f"; the rest pose's: {rest} (its own)" if rest != info["up"] else ""))
        if info.get("rest_stands") is False:
            lines.append("  rest pose: does not stand (every rotation zero, its legs and spine point the same way: "
                         "bones laid along their parents' X axes, as LAFAN1 and the Bandai Namco dataset lay them); "
                         "the torso follows its bone directions and each joint's turn is calibrated on the motion")
        err, terr = info["retarget_limb_direction_error_deg"], info["retarget_torso_direction_error_deg"]
        lines.append(f"  scale: {info['scale_m_per_unit']:.5f} m per file unit; direction error: limbs "
                     + ("n/a (no limbs mapped)" if err is None else f"{err:.2f} deg")
                     + ", torso " + ("n/a" if terr is None else f"{terr:.2f} deg"))
    if "layout" in info:
        lines.append(f"  layout: {info['layout']}  gender: {info.get('gender')}  up in file: {info['up_in_file']}"
                     + (f" ({info['up_from']})" if info.get("up_from") else ""))
    emit(info, args.json, "\n".join(lines))
    return 0


def run_convert(args: argparse.Namespace) -> int:
    import numpy as np
    from runtime.body.lbs import pose_body
    from runtime.poses.amass import save_amass
    if args.out.suffix.lower() != ".npz":
        raise UsageError(f"--out {args.out}: expected a .npz file (an AMASS-style archive)")
    if args.out.is_file() and not args.force:  # what is not a file is refused by name when written
        raise UsageError(f"{args.out} exists (--force to overwrite, or --out elsewhere)")
    body, seq = _open(args, fps=args.fps)
    joints = None
    if args.with_joints:  # a few thousand frames at a time: the memory is that of the joints
        joints = np.concatenate([pose_body(body, seq.poses[s:s + 4096], seq.betas, seq.trans[s:s + 4096],
                                           with_vertices=False).joints for s in range(0, seq.num_frames, 4096)])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_amass(seq, args.out, body=body, joints=joints)
    info = {**_summary(seq), "out": str(args.out), "with_joints": bool(args.with_joints)}
    emit(info, args.json, f"wrote {args.out}: {seq.num_frames} frame{'' if seq.num_frames == 1 else 's'} at {seq.fps:g} fps"
                          + (" with joints" if args.with_joints else ""))
    return 0


def open_live(url: str):
    """A started live source for ``url`` (tcp://, udp:// native protocol; vmc:// VMC over UDP)."""
    from runtime.poses.frame import PoseSourceError
    from runtime.poses.socket_source import SocketConfig, SocketPoseSource, parse_url
    scheme = url.partition("://")[0].lower() if "://" in url else ""  # as parse_url reads it: TCP:// is tcp://
    if scheme not in ("tcp", "udp", "vmc"):
        raise PoseSourceError(f"{url}: expected tcp://HOST:PORT, udp://HOST:PORT or vmc://HOST:PORT")
    if scheme == "vmc":
        from runtime.poses.vmc import DEFAULT_VMC_PORT, VmcConfig, VmcPoseSource
        _, host, port = parse_url(url, ("vmc",), default_port=DEFAULT_VMC_PORT)
        return VmcPoseSource(VmcConfig(host=host, port=port)).start()
    return SocketPoseSource(SocketConfig(url)).start()


def listening_at(src, url: str) -> str:
    """``url`` with the address ``src`` is bound to (the port the system picked for port 0)."""
    addr = getattr(src, "address", None)
    if not (isinstance(addr, tuple) and len(addr) >= 2):
        return url
    host = f"[{addr[0]}]" if ":" in str(addr[0]) else addr[0]
    return f"{url.partition('://')[0].lower()}://{host}:{addr[1]}"


def run_listen(args: argparse.Namespace) -> int:
    import sys
    import time
    src = open_live(args.url)
    print(f"listening on {listening_at(src, args.url)} (Ctrl-C to stop)", file=sys.stderr)
    t0 = last = time.monotonic()
    count = 0
    try:
        while args.seconds is None or time.monotonic() - t0 < args.seconds:
            time.sleep(0.1)
            count += len(src.drain())
            now = time.monotonic()
            if now - last >= 1.0 and not args.json:
                f, st = src.latest(), src.stats()
                pose = "none yet" if f is None else f"t={f.t:.3f} trans=({f.trans[0]:.2f}, {f.trans[1]:.2f}, {f.trans[2]:.2f})"
                print(f"{count / (now - last):6.1f} poses/s  newest {pose}  dropped {st['dropped']} "
                      f"(malformed {st['malformed']}, NaN {st['non_finite']}, oversized {st['oversized']}, "
                      f"stale {st['stale']}, overflow {st['overflow']}, over the rate {st['over_rate']})"
                      + (f"  {st['senders']} senders at once: send from one (the newest pose of any wins)"
                         if st.get("senders", 0) > 1 else ""), flush=True)
                count, last = 0, now
    except KeyboardInterrupt:
        pass
    finally:
        st = src.stats()
        src.close()
    emit(st, args.json, f"received {st['received']}, delivered {st['delivered']}, dropped {st['dropped']}")
    return 0
