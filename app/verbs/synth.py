"""``ngif synth``: synthetic clothed scans of a named subject, posed by motions."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from app.verbs.common import UsageError, add_json_flag, bounded, emit, image_path


def add_parser(sub) -> None:
    p = sub.add_parser("synth", help="make synthetic clothed scans (the default training data)",
                       description="Pose a synthetic clothed subject through motions and write one scan per "
                                   "pose (mesh + SMPL parameters), with its clean ground truth.")
    p.add_argument("--list", action="store_true", help="list the subjects and exit")
    p.add_argument("--subject", default="default", help="subject name (see --list; default: %(default)s)")
    p.add_argument("--motion", type=Path, action="append", default=None,
                   help="motion file (.bvh/.npz/.pkl) or bundled motion name; repeat for several; default: the bundled CMU "
                        "walk, unless --random is given")
    from app.verbs.motion import add_bvh_arguments
    add_bvh_arguments(p)
    p.add_argument("--random", type=bounded(int, 0, 100_000), default=0, metavar="K",
                   help="K sequences of random poses within joint limits, interpolated: beside the --motion files, "
                        "or alone when no --motion is given (default: 0)")
    p.add_argument("--spread", type=bounded(float, 0.0, 1.0), default=None,
                   help="how far the random poses reach: the fraction of each joint's range (1: the full "
                        "ranges, a hip flexed 90 degrees, a knee 120; default: what the bundled "
                        "profiles were trained on: 0.6)")
    p.add_argument("--out", type=Path, help="output folder")
    p.add_argument("--frames", type=bounded(int, 1), default=None, help="at most N scans per sequence")
    p.add_argument("--every", type=bounded(int, 1), default=1, metavar="K", help="take every K-th frame")
    p.add_argument("--start", type=bounded(int, 0), default=0, help="first frame of each motion (default: 0)")
    p.add_argument("--spacing", "--resolution", dest="resolution", type=bounded(float, 0.5, 100), default=6.0, metavar="MM",
                   help="the scanner's surface grid spacing, mm (--resolution, its older name, elsewhere counts "
                        "grid cells; default: %(default)s)")
    p.add_argument("--noise", type=bounded(float, 0, 50), default=1.0, help="scanner noise sigma, mm (0: off; default: %(default)s)")
    p.add_argument("--no-holes", action="store_true", help="no scanner holes (armpits, soles)")
    p.add_argument("--uneven", type=bounded(float, 0, 0.9), default=0.4,
                   help="uneven triangulation strength 0-0.9 (0: off; default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random poses and the scanner")
    p.add_argument("--force", "--overwrite", dest="overwrite", action="store_true",
                   help="make the folder's scans again, replacing those that exist (default: resume)")
    p.add_argument("--workers", type=bounded(int, 1, 1024), default=min(2, os.cpu_count() or 1),
                   help="processes (default: %(default)s)")
    p.add_argument("--preview", type=image_path(), metavar="SHEET.png", help="render a contact sheet of the scans")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from training.data.synth.subjects import SUBJECTS, get_subject
    if args.list:
        info = {n: s.description for n, s in SUBJECTS.items()}
        emit(info, args.json, "\n".join(f"{n:16s} {d}" for n, d in info.items()))
        return 0
    if args.out is None:
        raise UsageError("--out is required (or --list)")
    try:
        subject = get_subject(args.subject)
    except KeyError as e:
        raise UsageError(f"--subject: {e.args[0]}") from None
    if args.preview is not None:  # before the scans (minutes of work), not after them
        from runtime.fileio import check_writable
        check_writable(args.preview, make_folder=True)
    from runtime.body import load_body_model
    from app.verbs.motion import bvh_options
    from runtime.poses import open_motion
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    from training.data.poses import DEFAULT_SPREAD, default_collection
    from training.data.synth.run import synthesize
    from training.data.synth.scanner import ScannerConfig
    body = load_body_model()
    sequences = {}
    motions = args.motion if args.motion else ([] if args.random else [DEFAULT_MOTION_PATH])
    for m in motions:
        seq = open_motion(m, body=body, **bvh_options(args))
        sequences[Path(seq.source).stem] = seq  # a bundled name ("default") goes by its file's name
    if args.spread is not None and not args.random:
        raise UsageError("--spread: only random poses have a spread; give --random K with it")
    if args.random:
        col = default_collection(None, random_sequences=args.random, seed=args.seed,
                                 spread=DEFAULT_SPREAD if args.spread is None else args.spread)
        sequences.update(col.sequences)
    from training.data.synth.run import plan_frames
    planned = plan_frames(sequences, args.frames, args.every, args.start)
    if not planned:
        longest = max(q.num_frames for q in sequences.values())
        raise UsageError(f"--start {args.start}: past the end of every motion (the longest has {longest} frames); "
                         "nothing to make")
    if not args.json:  # a plain --out DIR makes every frame of the walk: say so before the minutes it takes
        which = "every frame" if args.every == 1 else f"one frame in {args.every}"
        cap = f", at most {args.frames} a sequence" if args.frames else ""
        fewer = "; --every K and --frames N make fewer" if len(planned) > 200 else ""
        print(f"ngif synth: {len(planned)} scans planned ({len(sequences)} sequence{'s' * (len(sequences) != 1)}, "
              f"{which}{cap}; a few seconds each{fewer})", file=sys.stderr)
    scanner = ScannerConfig(resolution=args.resolution / 1000, noise=args.noise / 1000, holes=not args.no_holes,
                            uneven=args.uneven, seed=args.seed)
    summary = synthesize(subject, body, sequences, args.out, frames=args.frames, every=args.every,
                         start=args.start, scanner=scanner, overwrite=args.overwrite,
                         progress=not args.json, command=args.command_line, workers=args.workers)
    if args.preview:
        from app.render.sheet import scan_contact_sheet
        summary["preview"] = str(scan_contact_sheet([args.out / f for f in summary["files"]], args.preview,
                                                    title=f"{args.out}: {len(summary['files'])} scans"))
    emit(summary, args.json, f"{summary['written']} scans written, {summary['skipped_existing']} kept, to "
                             f"{summary['out']} ({summary['seconds']} s)"
                             + (f"; preview {summary['preview']}" if "preview" in summary else ""))
    return 0
