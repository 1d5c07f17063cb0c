"""On-disk cache of per-scan training samples: parallel, resumable, invalidated by its inputs.

``cache_dir/<sequence>__<frame>__<stem>.npz`` holds :func:`training.data.sampling.sample_scan`'s
arrays plus ``key``, a hash of everything the samples depend on (the scan file's bytes, its SMPL
parameters, the sampling settings, the body model file, the sampler version). A file whose key
does not match is recomputed; files are written to a temporary name and renamed, so a killed run
leaves only whole files and the next run picks up where it stopped.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from runtime.body import BodyModel, load_body_model
from runtime.fileio import read_npz, remove_partials, save_json, save_npz, why
from training.data.meshio import READER_VERSIONS, MeshFileError
from training.data.sampling import (SamplingConfig, SurfaceError, WindingError, one_thread, rewound, sample_scan,
                                    winding_consistent)
from training.data.scans import DatasetError, DatasetWarning, ScanRecord, check_scan_alignment, check_scan_scale, warn_guessed

SAMPLER_VERSION = 2
"""In every record's key. 2 (2026-12-25): each scan's samples are drawn from a seed of its own key
(:func:`sample_seed`), where 1 seeded them by the scan's place in the list being cached, so a
cache made in shards, or before a scan was added or removed, held other samples under the same
keys and one seed trained differently from one cache to the next."""


def sample_seed(key: str) -> int:
    """The seed of a record's samples (beside ``SamplingConfig.seed``): its key's first 60 bits, so
    the samples depend on the scan, its parameters and the settings alone, whatever else is cached
    with it and in whichever order or shard."""
    return int(key[:15], 16)


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def record_key(rec: ScanRecord, cfg: SamplingConfig, body_hash: str) -> str:
    h = hashlib.sha256()
    h.update(_file_hash(rec.scan).encode())
    for a in (rec.pose, rec.trans, rec.betas if rec.betas is not None else np.zeros(0)):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    stamp = {"cfg": asdict(cfg), "scale": rec.scale, "v": SAMPLER_VERSION, "body": body_hash}
    reader = READER_VERSIONS.get(rec.scan.suffix.lower())
    if reader is not None:  # a format whose reading changed: its samples made before are made again
        stamp["reader"] = reader
    h.update(json.dumps(stamp, sort_keys=True).encode())
    return h.hexdigest()


def cache_path(root: Path, rec: ScanRecord) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in rec.sequence) or "scan"
    return Path(root) / f"{safe}__{rec.frame:06d}__{rec.scan.stem}.npz"


def stored_key(path: Path) -> str | None:
    """The key a cache file was made with; None when it has none or cannot be read (recompute it)."""
    return _stored(path)[0]


def _stored(path: Path) -> tuple[str | None, float]:
    """A cache file's key (as :func:`stored_key`) and the share of its scan's faces re-wound before
    sampling (0 where none were, or in a file made before the share was kept)."""
    try:
        z = read_npz(path, DatasetError, keys=["key", "rewound"])
    except DatasetError:  # e.g. truncated by a crash outside our atomic write
        return None, 0.0
    key, share = z.get("key"), z.get("rewound")
    try:
        share = float(share) if share is not None and np.size(share) == 1 else 0.0
    except (TypeError, ValueError):
        share = 0.0
    return (None if key is None else str(key)), share


def _work(args) -> tuple[str, str, str, float]:
    rec, cfg, body_path, key, out, seed = args
    body = load_body_model(body_path)
    v, f = rec.load(body)
    check_scan_scale(rec, v, body)  # before the sampling; whether the scan covers its body, within it

    def covers(index: np.ndarray, body_sdf: np.ndarray) -> None:
        check_scan_alignment(rec, v, body, body_sdf=body_sdf, body_index=index)
    faces = f
    if not winding_consistent(f):  # a patch of faces flipped (an edited scan): wound as its neighbours
        faces = rewound(v, f)
        faces = f if faces is None else faces
    try:
        try:
            arrays = sample_scan(v, faces, rec.pose, rec.betas, rec.trans, body, cfg, seed=seed, check=covers)
        except WindingError as e:  # parts wound apart, each consistent: each turned to face out, once
            again = rewound(v, faces) if faces is f else None
            if again is None:
                raise
            faces = again
            try:
                arrays = sample_scan(v, faces, rec.pose, rec.betas, rec.trans, body, cfg, seed=seed, check=covers)
            except SurfaceError as e2:
                raise SurfaceError(f"{e} (and with its faces re-wound consistently: {e2})") from None
    except SurfaceError as e:
        raise MeshFileError(f"{rec.scan}: {e}") from None
    share = 0.0 if faces is f else float(np.mean(np.any(faces != f, axis=1)))
    # the share is kept so that a run reading these samples from the cache warns of the scan again
    save_npz(out, key=np.str_(key), rewound=np.float64(share), **arrays)
    return str(out), "computed" if faces is f else "rewound", str(rec.scan), share


def _said(path: str, status: str, scan: str, flipped: float) -> int:
    """Warn of a scan whose faces were re-wound before sampling (now, or when its cached samples
    were made); 1 if so. ``path``, the cache file, is what :func:`_work` returns first."""
    if status != "rewound":
        return 0
    import warnings
    warnings.warn(f"{scan}: its faces wound both ways: {flipped:.1%} of them re-wound (each as its neighbours, each "
                  "part facing out) before sampling; check the scan (MeshLab's Re-Orient all faces coherently)",
                  DatasetWarning, stacklevel=3)
    return 1


def _worker_start() -> None:
    """A sampling worker's start: the system's default signals (``training.workers``), one thread."""
    from training.workers import default_signals
    default_signals()
    one_thread()


def build_cache(records: list[ScanRecord], root: Path, cfg: SamplingConfig = SamplingConfig(),
                body: BodyModel | None = None, workers: int = 2, progress: bool = True,
                shared: bool = False) -> dict:
    """Make sure every record has current samples in ``root``; returns counts and the file list.
    ``shared``: other processes (shards, training ranks) may be writing into ``root`` now, so only
    temporaries older than an hour count as a killed run's leftovers."""
    from tqdm import tqdm
    root = Path(root)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a read-only dataset (a mounted release, a shared folder)
        raise DatasetError(f"{root}: the samples cannot be cached there ({e.strerror or why(e)}); pass "
                           "--cache DIR to keep them elsewhere") from None
    body_path = Path(body.source) if body is not None and Path(body.source).exists() else None
    body_hash = _file_hash(body_path) if body_path else "default"
    jobs, files, fresh, rewound_before = [], [], 0, []
    for rec in records:
        out = cache_path(root, rec)
        key = record_key(rec, cfg, body_hash)
        files.append(out)
        stored, share = _stored(out) if out.exists() else (None, 0.0)
        if stored == key:
            fresh += 1
            if share > 0:  # said again on every run that trains on its samples
                rewound_before.append((str(out), "rewound", str(rec.scan), share))
            continue
        jobs.append((rec, cfg, body_path, key, out, sample_seed(key)))
    remove_partials(root, older_than=3600.0 if shared else 0.0)  # leftovers of a killed run
    done = 0
    rewinds = sum(_said(*c) for c in rewound_before)
    bar = tqdm(total=len(jobs), desc="sampling", unit="scan", disable=not progress)
    if workers > 1 and len(jobs) > 1:
        # one process per core, each on one thread (sampling.one_thread)
        with get_context("fork").Pool(min(workers, len(jobs)), initializer=_worker_start) as pool:
            for res in pool.imap_unordered(_work, jobs):
                done += 1
                rewinds += _said(*res)
                bar.update()
    else:
        for j in jobs:
            rewinds += _said(*_work(j))
            done += 1
            bar.update()
    bar.close()
    manifest = {"sampler_version": SAMPLER_VERSION, "config": asdict(cfg), "body": str(body_path or "default"),
                "files": [p.name for p in files]}
    try:
        old = json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError):
        old = None
    if old != json.loads(json.dumps(manifest)):  # (a record for people: nothing reads it; a complete cache may be read-only)
        save_json(root / "manifest.json", manifest)
    warn_guessed(records)
    return {"computed": done, "up_to_date": fresh, "files": files, "rewound": rewinds}
