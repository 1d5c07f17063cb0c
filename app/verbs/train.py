"""``ngif train``: scans + SMPL parameters -> a subject profile (staged Neural-GIF training)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.verbs.common import UsageError, add_json_flag, bounded, emit


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train", help="train a subject profile from scans (synthetic or real)",
        description="Train Neural-GIF on a folder of scans with their SMPL parameters (ngif synth output, a scan "
                    "folder, ClothSeq or CAPE): build the sample cache, hold out whole sequences for validation, run "
                    "the staged schedule of the paper's Sec. 3.5 and write a profile (.ngif) with its loss curve "
                    "beside it. Settings: defaults in code, --config FILE (JSON) over them, --set over the file; "
                    "--list-options prints them all.")
    p.add_argument("--data", type=Path, action="append", metavar="DIR", help="dataset folder; repeat for several")
    p.add_argument("--out", type=Path, metavar="PROFILE.ngif", help="the profile to write")
    p.add_argument("--config", default=None, metavar="FILE|PRESET",
                   help="JSON settings over the defaults, or a preset: default (the settings in code: the paper's "
                        "f_w, the bundled default profile's recipe), quick (a few minutes: to try the whole "
                        "pipeline, not for use), ablation-nearest-weights, "
                        "ablation-no-displacement (the paper's Table 2 ablations, same step budget), "
                        "residual-skinning (f_w refines the nearest body vertex's weights: more accurate on the "
                        "default subject, above all on wide poses, slower at run time; the bundled residual "
                        "profile's recipe), residual-contact (the same, and a point where an "
                        "arm touches the body or the clothes is skinned both ways and keeps the smaller distance), "
                        "residual-no-displacement (residual-skinning without f_def: Table 2's (b) for it), "
                        "multi-subject")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                   help="one setting over the file, e.g. --set model.sdf_net.width=256 --set stages.2.steps=8000")
    p.add_argument("--resume", action="store_true",
                   help="continue from the last checkpoint in the work folder, with the settings it was trained with "
                        "(--set over them: the machine's, such as device or threads; the model and schedule must "
                        "stay the run's)")
    p.add_argument("--force", action="store_true",
                   help="train afresh over an existing profile (its work folder's checkpoint and log are set aside "
                        "as previous_*)")
    p.add_argument("--work", type=Path, default=None,
                   help="checkpoints and logs (default: PROFILE.train/ beside the profile)")
    p.add_argument("--cache", type=Path, default=None,
                   help="where training samples are cached (default: DIR/.ngif-cache in each dataset)")
    p.add_argument("--body", type=Path, default=None, help="SMPL-format body of the scans (default: the default body)")
    p.add_argument("--layout", choices=("folder", "clothseq", "cape"), default=None,
                   help="dataset layout (default: detected)")
    p.add_argument("--scale", type=bounded(float, 0, above=True), default=1.0,
                   help="multiply scan vertices by this (e.g. 0.001 for mm)")
    p.add_argument("--shard", default=None, metavar="K/N",
                   help="only build the sample cache, for shard K of N (0-based; every N-th scan from K), and exit: "
                        "split a large collection's sampling over processes and machines; each shard resumes")
    p.add_argument("--list-options", action="store_true", help="print every setting with its default and meaning")
    add_json_flag(p)
    p.set_defaults(func=run)


def _said_interrupted(args: argparse.Namespace, work: Path) -> None:
    """A stopped run's note: the checkpoint it keeps and the command, quoted for a shell, that
    continues it (or, before its first checkpoint, the command that starts it again)."""
    import shlex

    from training.train.loop import CHECKPOINT, read_checkpoint_meta
    try:
        step = read_checkpoint_meta(work / CHECKPOINT).get("step", "?")
    except Exception:  # noqa: BLE001  (none yet, or one being written when the run was stopped)
        step = None
    words = ["ngif", *(getattr(args, "argv", None) or ["train", "--data", str(args.data[0]), "--out", str(args.out)])]
    if step is None:  # as it was typed: a --force run has no checkpoint of its own to resume yet
        print(f"ngif train: interrupted before its first checkpoint (the samples made are kept in the cache); "
              f"`{shlex.join(words)}` starts it again", file=sys.stderr)
    else:  # its own checkpoint now: resumed, not trained afresh over it
        again = [w for w in words if w != "--force"] + ([] if args.resume else ["--resume"])
        print(f"ngif train: interrupted; its checkpoint at step {step} is kept in {work}: `{shlex.join(again)}` "
              "continues from there", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from training.config import describe, load_config
    from training.train.config import PRESETS, TrainConfig
    cfg = load_config(TrainConfig, args.config, args.overrides, presets=PRESETS)
    if args.list_options:
        print("\n".join(describe(cfg)))
        return 0
    if args.shard is not None:
        if not args.data:
            raise UsageError("--data is required with --shard")
        from training.train.run import build_cache_shard
        try:
            k, n = (int(x) for x in args.shard.split("/"))
        except ValueError:
            raise UsageError(f"--shard: expected K/N like 0/4, got {args.shard!r}") from None
        if not (n >= 1 and 0 <= k < n):
            raise UsageError(f"--shard {args.shard}: expected 0 <= K < N")
        r = build_cache_shard(args.data, cfg, k, n, cache=args.cache, body_path=args.body, layout=args.layout,
                              scale=args.scale, progress=not args.json)
        emit(r, args.json, f"shard {k}/{n}: {r['scans']} scans, {r['computed']} sampled now, {r['fresh']} already cached")
        return 0
    if not args.data or args.out is None:
        raise UsageError("--data and --out are required (or --list-options, or --shard)")
    if args.out.exists() and not (args.resume or args.force):  # a training of minutes to hours, not lost by a rerun
        raise UsageError(f"{args.out} exists (--resume to continue the run that made it, --force to train afresh "
                         "over it, or --out elsewhere)")
    from training.train.loop import CHECKPOINT
    from training.train.run import train_profile, work_folder
    work = work_folder(args.out, args.work)
    if args.resume and not args.force and args.out.exists() and not (work / CHECKPOINT).exists():
        # it would train afresh, with whatever settings were typed, over the profile a run made
        raise UsageError(f"--resume: {args.out} exists and {work} holds no checkpoint to continue the run that made "
                         "it (--work names that run's work folder if it was elsewhere; --force trains afresh over "
                         "the profile)")
    if args.resume and args.config is None and (work / CHECKPOINT).exists():
        # --resume continues the run with its own settings, as its checkpoint records them, any --set
        # over them (a run made with several --set had to be given every one again, or was refused)
        from training.config import apply_overrides, from_dict, to_dict
        from training.train.loop import checkpoint_train_config
        own, note = checkpoint_train_config(work / CHECKPOINT)
        if own is not None:  # said with --json too (stderr), as the other notes of a resume
            cfg = from_dict(TrainConfig, apply_overrides(to_dict(own), args.overrides, own), "--set") \
                if args.overrides else own
            print(f"ngif train: --resume: the run's own settings, from {work / CHECKPOINT}"
                  + (", with the --set given" if args.overrides else "") + note, file=sys.stderr)
        else:
            print(f"ngif train: --resume: {work / CHECKPOINT}: its settings cannot be read ({note}); the settings "
                  "given are compared with it", file=sys.stderr)
    try:
        s = train_profile(args.data, args.out, cfg, work=work, resume=args.resume, cache=args.cache,
                          body_path=args.body, layout=args.layout, scale=args.scale, progress=not args.json,
                          command=args.command_line)
    except KeyboardInterrupt:  # Ctrl-C, SIGTERM: say what is kept and how to go on (exit status 130)
        _said_interrupted(args, work)
        raise
    val = ", ".join(f"{k[4:]} {v:.2f}" for k, v in s.items() if k.startswith("val_"))
    if "profile" not in s:  # a process other than rank 0 under torchrun: rank 0 reports
        return 0
    emit(s, args.json, f"wrote {s['profile']} ({s['profile_bytes'] / 1e6:.1f} MB) from {s['train_scans']} scans in "
                       f"{s['total_seconds'] / 60:.1f} min ({s['steps']} steps, {s['precision']}, "
                       + (f"{s['points_per_second']:,} points/s)" if s.get("steps_this_run")
                          else "all of them trained before: resumed to export only)")
                       + (f"; validation on {', '.join(s['validation_sequences'])}: {val}" if val else "")
                       + (f"; loss curve {s['loss_png']}" if s.get("loss_png") else ""))
    return 0
