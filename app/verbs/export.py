"""``ngif export``: a training run's networks -> a subject profile, again (new graphs, same model)."""
from __future__ import annotations

import argparse
from pathlib import Path

from app.verbs.common import UsageError, add_json_flag, emit


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="export a training run to a profile again (e.g. after an exporter update)",
                       description="Write a profile from a training run's work folder (PROFILE.train/: its "
                                   "config.json and last checkpoint), keeping the metadata of the profile that run "
                                   "wrote (bounds, evaluation figures, the commands, the training poses). ngif train "
                                   "exports by itself; this is for exporting the same networks again.")
    p.add_argument("--run", type=Path, required=True, metavar="DIR", help="the training work folder")
    p.add_argument("--like", required=True, metavar="PROFILE",
                   help="the profile the run wrote (its metadata is kept), a file or bundled name")
    p.add_argument("--out", type=Path, required=True, metavar="PROFILE.ngif", help="the profile to write")
    p.add_argument("--body", type=Path, default=None, metavar="FILE",
                   help="the body model the run was trained on (default: the default body); refused if it is "
                        "not the one the profile names")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.out.exists() and not args.force:
        raise UsageError(f"{args.out} exists (--force to overwrite, or --out elsewhere)")
    from training.export.profile import ExportError, reexport_profile
    try:
        r = reexport_profile(args.run, args.like, args.out, command=args.command_line, body_path=args.body)
    except ExportError as e:
        raise UsageError(str(e)) from None
    diffs = ", ".join(f"{g} {d:.1e}" for g, d in r["export_max_abs_diff"].items())
    emit(r, args.json, f"wrote {r['profile']} ({r['bytes'] / 1e6:.1f} MB); onnxruntime vs torch max difference: {diffs}")
    return 0
