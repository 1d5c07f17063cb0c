"""``ngif synth``: pose a subject through motions and write one scan per pose.

Output folder (the same "folder of scans" layout the dataset reader takes):

    subject.json              subject, body, scanner settings, motions, the command line
    scans/NNNNNN.ply          the scan (noise, holes, uneven triangles), no correspondence to the body
    scans/NNNNNN.npz          its SMPL parameters: pose (72), betas, trans (3), sequence, frame, t
    gt/NNNNNN.ply             the clean surface, before scanner effects (ground truth for eval)
    summary.json              counts, timings, the scan files in plan order

Every file is written atomically (``runtime.fileio``), the scan last: its presence marks the frame
done, so existing scans are kept (a stopped run resumes) unless ``overwrite``.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from runtime.body import BodyModel
from runtime.fileio import save_json, save_npz
from runtime.poses.frame import PoseSequence
from training.data.meshio import save_mesh
from training.data.scans import DatasetError
from training.data.synth.clothed import ClothedSubject
from training.data.synth.scanner import ScannerConfig, scan
from training.data.synth.subjects import Subject

LAYOUT_VERSION = 1


def plan_frames(sequences: dict[str, PoseSequence], frames: int | None, every: int, start: int = 0
                ) -> list[tuple[str, int]]:
    """(sequence, frame index) pairs: every ``every``-th frame from ``start``, at most ``frames`` per sequence."""
    out = []
    for name, seq in sequences.items():
        idx = list(range(start, seq.num_frames, max(1, every)))
        out += [(name, i) for i in (idx[:frames] if frames else idx)]
    return out


_JOB = None  # what forked workers inherit: (clothed subject, sequences, scanner, out)


def _scan_one(job: tuple[int, str, int]) -> tuple[int, int]:
    """Make and write scan ``k`` (sequence ``name``, frame ``i``); returns (SDF queries, faces)."""
    k, name, i = job
    clothed, sequences, scanner, out = _JOB
    seq, body, subject = sequences[name], clothed.body, clothed.subject
    history = None
    if subject.dynamic:
        from runtime.body import pose_body
        prev = [max(i - 2, 0), max(i - 1, 0)]
        history = list(pose_body(body, seq.poses[prev], clothed.betas, seq.trans[prev], with_vertices=False).joints[:, 0])
    posed = clothed.pose(seq.poses[i], seq.trans[i], history=history, fps=seq.fps)
    res = scan(posed, scanner, frame=k)
    stem = f"{k:06d}"
    save_mesh(out / "gt" / f"{stem}.ply", res.clean.vertices, res.clean.faces)
    save_npz(out / "scans" / f"{stem}.npz", pose=seq.poses[i], betas=clothed.betas, trans=seq.trans[i],
             sequence=np.str_(name), frame=np.int64(i), t=np.float64(i / seq.fps), subject=np.str_(subject.name))
    save_mesh(out / "scans" / f"{stem}.ply", res.scan.vertices, res.scan.faces)  # last: marks the frame done
    return res.queries, len(res.scan.faces)


class SynthResumeError(DatasetError):
    """A folder's scans were made with other settings than this run's (resuming would mix them)."""


def _same_data(meta: dict) -> dict:
    """What decides a folder's scans: the subject, its shape, the scanner (its seed also draws the
    random poses) and each sequence's length and rate (not file paths nor the command line)."""
    return {"layout_version": meta.get("layout_version"), "subject": meta.get("subject"), "betas": meta.get("betas"),
            "scanner": meta.get("scanner"),
            "sequences": {n: (q.get("fps"), q.get("frames")) for n, q in (meta.get("sequences") or {}).items()}}


def _check_resumable(out: Path, meta: dict) -> None:
    """Refuse to resume into a folder whose scans another subject or other settings made: the scans
    kept would be labelled with this run's subject.json (a review relabelled a default subject's
    scans "trousers" so)."""
    try:
        old = json.loads((out / "subject.json").read_text())
    except FileNotFoundError:
        return
    except (OSError, ValueError):
        raise SynthResumeError(f"{out / 'subject.json'}: unreadable; pass --force to make the folder's scans "
                               "again, or --out elsewhere") from None
    was, now = _same_data(old), _same_data(json.loads(json.dumps(meta)))
    if isinstance(was["subject"], dict) and isinstance(now["subject"], dict) and \
            was["subject"].get("name") != now["subject"].get("name"):  # said by its name
        was, now = {"subject": was["subject"].get("name")}, {"subject": now["subject"].get("name")}
    def short(x) -> str:
        text = json.dumps(x)
        return text[:80] + "..." if len(text) > 80 else text
    for key in was:
        if was[key] != now[key]:
            raise SynthResumeError(
                f"{out} holds scans made with another {key} ({short(was[key])}, this run {short(now[key])}): "
                "resuming would mix them; pass --force to make them again, or --out elsewhere")


def synthesize(subject: Subject, body: BodyModel, sequences: dict[str, PoseSequence], out: Path,
               frames: int | None = None, every: int = 1, start: int = 0,
               scanner: ScannerConfig = ScannerConfig(), overwrite: bool = False,
               progress: bool = True, command: str | None = None, workers: int = 1) -> dict:
    """Write scans of ``subject`` for the planned frames (``workers`` processes); returns the summary."""
    from tqdm import tqdm
    out = Path(out)
    (out / "scans").mkdir(parents=True, exist_ok=True)
    (out / "gt").mkdir(parents=True, exist_ok=True)
    clothed = ClothedSubject(subject, body)
    plan = plan_frames(sequences, frames, every, start)
    meta = {
        "layout_version": LAYOUT_VERSION, "subject": subject.to_dict(), "betas": clothed.betas.tolist(),
        "body": body.source, "scanner": asdict(scanner),
        "sequences": {n: {"source": s.source, "fps": s.fps, "frames": s.num_frames} for n, s in sequences.items()},
        "command": command or " ".join(sys.argv),
    }
    if not overwrite:
        _check_resumable(out, meta)
    save_json(out / "subject.json", meta)
    t0 = time.time()
    todo, skipped = [], 0
    for k, (name, i) in enumerate(plan):
        stem = out / "scans" / f"{k:06d}"
        if not overwrite and all(p.exists() for p in (stem.with_suffix(".ply"), stem.with_suffix(".npz"),
                                                      out / "gt" / f"{k:06d}.ply")):
            skipped += 1
        else:
            todo.append((k, name, i))
    global _JOB
    _JOB = (clothed, sequences, scanner, out)
    written, queries, faces = 0, 0, 0
    bar = tqdm(total=len(todo), desc=f"synth {subject.name}", unit="scan", disable=not progress)
    try:
        if workers > 1 and len(todo) > 1:
            from training.workers import default_signals
            with get_context("fork").Pool(min(workers, len(todo)), initializer=default_signals) as pool:
                results = pool.imap_unordered(_scan_one, todo)
                for q, nf in results:
                    written, queries, faces = written + 1, queries + q, faces + nf
                    bar.update()
        else:
            for job in todo:
                q, nf = _scan_one(job)
                written, queries, faces = written + 1, queries + q, faces + nf
                bar.update()
    finally:
        bar.close()
        _JOB = None
    secs = time.time() - t0
    summary = {"out": str(out), "subject": subject.name, "scans": len(plan), "written": written,
               "skipped_existing": skipped, "seconds": round(secs, 2),
               "scans_per_second": round(written / secs, 3) if written and secs > 0 else None,
               "mean_faces": int(faces / written) if written else None,
               "mean_sdf_queries": int(queries / written) if written else None,
               "sequences": sorted(sequences),
               "files": [f"scans/{k:06d}.ply" for k in range(len(plan))]}
    save_json(out / "summary.json", summary)
    return summary
