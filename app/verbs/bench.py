"""``ngif bench``: the project's benchmarks. Figures that matter come from here, not from tests."""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

from app.verbs.common import add_json_flag, emit


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: synthetic scans, point sampling",
                       description="Benchmarks that report speed on this machine.")
    bsub = p.add_subparsers(dest="bench_cmd", required=True, metavar="{synth,sampling}")
    s = bsub.add_parser("synth", help="synthetic scans per second", description="Time ngif synth on the bundled walk.")
    s.add_argument("--scans", type=int, default=4, help="scans to make")
    s.add_argument("--resolution", type=float, default=6.0, help="grid spacing, mm")
    s.add_argument("--subject", default="default")
    s.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    add_json_flag(s)
    s.set_defaults(func=run_synth)
    m = bsub.add_parser("sampling", help="scans and points per second of training-sample generation",
                        description="Time point sampling (surface, near-surface SDF, normals, body targets).")
    m.add_argument("dataset", nargs="?", type=Path, default=None,
                   help="scan folder (default: make --scans synthetic scans first)")
    m.add_argument("--scans", type=int, default=4, help="synthetic scans to make when no dataset is given")
    m.add_argument("--points", type=int, default=20000, help="points per set (surface and each sigma)")
    m.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    add_json_flag(m)
    m.set_defaults(func=run_sampling)


def _machine() -> dict:
    return {"cpu_count": os.cpu_count(), "python": platform.python_version(), "machine": platform.machine()}


def _make_scans(n: int, out: Path, resolution_mm: float, subject: str = "default", workers: int = 1) -> dict:
    from runtime.body import load_body_model
    from runtime.poses import open_motion
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    from training.data.synth.run import synthesize
    from training.data.synth.scanner import ScannerConfig
    from training.data.synth.subjects import get_subject
    body = load_body_model()
    seq = open_motion(DEFAULT_MOTION_PATH, body=body)
    every = max(1, seq.num_frames // max(n, 1))
    return synthesize(get_subject(subject), body, {"walk": seq}, out, frames=n, every=every,
                      scanner=ScannerConfig(resolution=resolution_mm / 1000), progress=False, command="ngif bench",
                      workers=workers)


def run_synth(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory() as d:
        s = _make_scans(args.scans, Path(d), args.resolution, args.subject, args.workers)
    res = {"bench": "synth", "subject": args.subject, "resolution_mm": args.resolution, "workers": args.workers,
           "scans": s["written"],
           "seconds": s["seconds"], "scans_per_second": s["scans_per_second"], "mean_faces": s["mean_faces"],
           "mean_sdf_queries": s["mean_sdf_queries"], **_machine()}
    emit(res, args.json, f"synth: {res['scans']} scans at {args.resolution} mm in {res['seconds']} s = "
                         f"{res['scans_per_second']} scans/s ({res['mean_faces']} faces, "
                         f"{res['mean_sdf_queries']} SDF queries per scan)")
    return 0


def run_sampling(args: argparse.Namespace) -> int:
    from training.data.cache import build_cache
    from training.data.sampling import SamplingConfig
    from training.data.scans import open_dataset
    with tempfile.TemporaryDirectory() as d:
        root = args.dataset
        if root is None:
            root = Path(d) / "scans"
            _make_scans(args.scans, root, 6.0, workers=args.workers)
        records = open_dataset(root)
        cfg = SamplingConfig(surface=args.points, per_sigma=args.points)
        t = time.perf_counter()
        r = build_cache(records, Path(d) / "cache", cfg, workers=args.workers, progress=False)
        secs = time.perf_counter() - t
    pts = len(records) * (cfg.surface + cfg.per_sigma * len(cfg.sigmas))
    res = {"bench": "sampling", "scans": len(records), "points_per_scan": pts // len(records),
           "workers": args.workers, "seconds": round(secs, 3), "scans_per_second": round(len(records) / secs, 3),
           "points_per_second": int(pts / secs), "computed": r["computed"], **_machine()}
    emit(res, args.json, f"sampling: {res['scans']} scans, {res['points_per_scan']} points each, {args.workers} workers: "
                         f"{res['scans_per_second']} scans/s, {res['points_per_second']:,} points/s")
    return 0
