"""``ngif train`` end to end: datasets -> split by sequence -> sample cache -> staged training ->
profile, with the loss curve beside it.

    PROFILE.ngif          the subject profile (runtime.profile)
    PROFILE.loss.png      every loss term and the validation error against the step
    PROFILE.train/        config.json, log.jsonl (every loss), checkpoint.safetensors, summary.json
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.body import BodyModel, load_body_model
from runtime.fileio import check_writable, remove_partials
from training.config import to_dict
from training.data.cache import build_cache
from training.data.scans import DatasetError, DatasetWarning, ScanRecord, dataset_names, open_dataset
from training.export.profile import ExportError, export_profile, pose_identity
from training.model.networks import fit_bone_radii
from training.train.config import TrainConfig
from training.train.data import SampleBank, SampleError, split_sequences
from training.train.loop import (CHECKPOINT, Trainer, TrainError, check_config, check_resumable,
                                 pick_device)

CACHE_DIRNAME = ".ngif-cache"


@dataclass(frozen=True)
class Dataset:
    """One dataset folder's scans, with sequence names qualified when several folders are used."""

    root: Path
    records: list[ScanRecord]
    sequences: list[str]
    name: str = ""
    """The folder's name among the others (:func:`training.data.scans.dataset_names`): its cache folder
    under ``--cache``."""


def open_datasets(roots: list[Path], body: BodyModel, layout: str | None = None, scale: float = 1.0) -> list[Dataset]:
    """Every folder's records; sequences become ``name/sequence`` when there are several folders
    (``name`` made unique where two folders share one)."""
    out = []
    names = dataset_names(roots)
    for root, name in zip(roots, names):
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: " + ("a file, not a dataset folder" if root.exists() else "no such dataset folder"))
        recs = open_dataset(root, body, layout, scale)
        seqs = [f"{name}/{r.sequence}" if len(roots) > 1 else r.sequence for r in recs]
        out.append(Dataset(root, recs, seqs, name))
    return out


def cache_root(data: Path, override: Path | None, name: str | None = None) -> Path:
    """Where a dataset's samples are cached: ``override/<name>`` (``name``: the folder's, made unique
    among the run's datasets by :func:`open_datasets`), else ``<folder>/.ngif-cache``."""
    if override is not None:
        return Path(override) / (name or Path(data).resolve().name)
    return Path(data) / CACHE_DIRNAME


def garment_margin(bank: SampleBank, safety: float = 0.03) -> float:
    """How far (metres) any scan's surface reaches beyond the box of its posed joints, plus ``safety``."""
    j = bank.frames.joints.numpy()
    p = bank.sets["surface"].points.numpy()
    lo, hi = j.min(1, keepdims=True), j.max(1, keepdims=True)
    beyond = np.maximum(lo - p, p - hi).max()
    return float(max(beyond, 0.0) + safety)


def fit_bone_radii_to(bank: SampleBank):
    """The bone bound's radii from the bank's surface points, each owned by the dominant joint of its
    nearest body vertex."""
    surf = bank.sets["surface"]
    owner = bank.body_weights.argmax(-1)[surf.body_index]
    return fit_bone_radii(surf.points, bank.frames.joints, owner)


def _synth_meta(root: Path) -> dict:
    """A folder's subject.json (what ``ngif synth`` records of a dataset), or {} if it has none."""
    try:
        meta = json.loads((Path(root) / "subject.json").read_text())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def subject_info(roots: list[Path]) -> dict:
    """What the synth folders say of their subject (name, description, betas), if they say anything;
    with several subjects (a multi-subject model), the first, and ``subjects`` lists them all."""
    found: list[dict] = []
    for r in roots:
        s = _synth_meta(r)
        try:
            info = {"name": s["subject"]["name"], "description": s["subject"].get("description", ""),
                    "betas": s.get("betas")}
        except (KeyError, TypeError, AttributeError):
            continue
        if all(f["name"] != info["name"] for f in found):
            found.append(info)
    if not found:
        return {}
    return {**found[0], "subjects": found} if len(found) > 1 else found[0]


def dataset_commands(roots: list[Path]) -> dict[str, str]:
    """The command that wrote each dataset folder (``ngif synth`` records it in subject.json), so a
    profile's metadata says how to remake its data as well as itself."""
    cmds = {str(r): _synth_meta(r).get("command") for r in roots}
    return {r: c for r, c in cmds.items() if isinstance(c, str) and c}


def _all_betas(records: list[ScanRecord]) -> np.ndarray:
    """(N, n) the scans' betas, padded with zeros to the longest."""
    bs = [np.zeros(0) if r.betas is None else np.asarray(r.betas, float).reshape(-1) for r in records]
    n = max(len(b) for b in bs)
    return np.stack([np.pad(b, (0, n - len(b))) for b in bs])


def mean_betas(records: list[ScanRecord]) -> np.ndarray:
    """The mean shape of the scans (betas padded with zeros to the longest)."""
    return _all_betas(records).mean(axis=0)


SAME_SUBJECT_JOINTS = 0.01
"""Metres: scans whose betas differ but whose rest joints all lie this close to those of their mean
shape are one subject (SMPL fitted to each frame on its own, as ClothSeq's registrations are), and
a single-subject model takes the mean; farther apart, they are several subjects."""


def common_betas(records: list[ScanRecord], body=None) -> np.ndarray | None:
    """The subject's betas; a single-subject model needs every scan to share them, or to differ
    only as per-frame fits of one person do (rest joints within :data:`SAME_SUBJECT_JOINTS` of the
    mean shape's: the mean is taken, with a warning; each scan still trains with its own)."""
    first = records[0].betas
    # compared padded with zeros to the longest: 16 betas zero past the tenth are the same 10
    every = _all_betas(records)
    same = np.all(np.isclose(every, every[0], atol=1e-6), axis=1)
    if same.all():
        return first
    differ = records[int(np.argmin(same))]
    spread = None
    if body is not None:
        from runtime.body import shape_body
        mean, rows = every.mean(axis=0), np.unique(every, axis=0)
        J0 = shape_body(body, mean)[1][0]
        spread = 0.0
        for k in range(0, len(rows), 32):  # the shaped bodies 32 at a time (each is the whole mesh)
            J = shape_body(body, rows[k:k + 32])[1]
            spread = max(spread, float(np.linalg.norm(J - J0, axis=-1).max()))
        if spread <= SAME_SUBJECT_JOINTS:
            import warnings
            warnings.warn(f"the scans' betas differ (per-frame fits of one subject: {len(rows)} shapes whose rest "
                          f"joints lie within {1000 * spread:.1f} mm of their mean's); the profile takes the mean "
                          "shape, and each scan trains with its own", DatasetWarning, stacklevel=2)
            return mean
    far = "" if spread is None else f" (their rest joints lie up to {100 * spread:.1f} cm from their mean shape's)"
    raise DatasetError(f"{differ.scan}: betas differ from {records[0].scan}'s{far}; a single-subject model needs "
                       "one body shape (train several subjects with --config multi-subject)")


def _warn_pose_correctives(cfg: TrainConfig, body) -> None:
    """Models that take the nearest body vertex's weights, on a body with pose correctives: the sample
    cache finds that vertex with them, the runtime (``runtime.skin``) without them."""
    if cfg.model.skinning != "learned" and body.has_posedirs:
        import warnings
        warnings.warn(f"model.skinning={cfg.model.skinning} with {body.source}, which has pose correctives: the "
                      "sample cache's nearest body vertices are found with them, the runtime's without them, so "
                      "near the joints the two can differ (the default body has none)", stacklevel=3)


def build_cache_shard(data: list[Path], cfg: TrainConfig, k: int, n: int, cache: Path | None = None,
                      body_path: Path | None = None, layout: str | None = None, scale: float = 1.0,
                      progress: bool = True) -> dict:
    """Sample shard ``k`` of ``n`` of the scans in ``data`` into the cache (every n-th scan from k):
    the sampling of a large collection split over processes or machines that share the cache folder.
    A shard resumes where it stopped (finished scans are kept); ``ngif train`` then finds every scan
    cached."""
    from training.train.distributed import DistInfo
    body = load_body_model(body_path)
    _warn_pose_correctives(cfg, body)
    sets = open_datasets(data, body, layout, scale)
    scans, computed = _sample_shard(sets, cfg, DistInfo(rank=k, world=n), body, cache, progress)
    return {"shard": f"{k}/{n}", "scans": scans, "computed": computed, "fresh": scans - computed}


def _sample_shard(sets, cfg: TrainConfig, info, body, cache: Path | None, progress: bool) -> tuple[int, int]:
    """Sample ``info``'s shard (every world-th scan from its rank) of each dataset into the cache,
    which other shards may be writing into now; returns (scans in the shard, scans sampled now)."""
    from training.train.distributed import shard
    scans = computed = 0
    for s in sets:
        recs = [s.records[i] for i in shard(len(s.records), info)]
        computed += build_cache(recs, cache_root(s.root, cache, s.name), cfg.sampling, body=body,
                                workers=cfg.cache_workers, progress=progress, shared=True)["computed"]
        scans += len(recs)
    return scans, computed


def cache_sets(sets: list[Dataset], cfg: TrainConfig, body: BodyModel, cache: Path | None, progress: bool,
               shared: bool = False) -> tuple[list[Path], int]:
    """Every scan's sample cache of ``sets``, made where missing: the files (in the sets' record
    order) and how many were computed now; ``shared`` as :func:`build_cache` takes it."""
    files: list[Path] = []
    computed = 0
    for st in sets:
        r = build_cache(st.records, cache_root(st.root, cache, st.name), cfg.sampling, body=body,
                        workers=cfg.cache_workers, progress=progress, shared=shared)
        files += r["files"]
        computed += r["computed"]
    return files, computed


def dataset_bank(data: list[Path], cfg: TrainConfig, scans: int = 0, cache: Path | None = None,
                 body_path: Path | None = None, progress: bool = False) -> SampleBank:
    """The sample bank ``ngif train`` would train on (every scan's cache, sampled where missing;
    ``scans`` > 0: that many, evenly spaced), with the f_w targets and second skinnings ``cfg`` asks
    for: what ``ngif bench train --data`` times."""
    body = load_body_model(body_path)
    sets = open_datasets(data, body, None, 1.0)
    files = cache_sets(sets, cfg, body, cache, progress)[0]
    seqs = [q for st in sets for q in st.sequences]
    keep = np.linspace(0, len(files) - 1, scans).round().astype(int) if scans and scans < len(files) else None
    if keep is not None:
        files, seqs = [files[i] for i in keep], [seqs[i] for i in keep]

    def resample():
        again = cache_sets(sets, cfg, body, cache, progress)[0]
        return again if keep is None else [again[i] for i in keep]
    return prepared_bank(load_cached_bank(files, seqs, body, resample), cfg, progress)


def load_cached_bank(files: list[Path], seqs: list[str], body, resample=None) -> SampleBank:
    """:meth:`SampleBank.load`, where a damaged cache file (a byte flipped in an array, a member cut:
    the freshness check reads only its key) is removed and sampled again by ``resample()``, which
    returns the files anew, instead of refused on every run; without ``resample`` (several processes
    share the cache) the refusal says to delete it."""
    seen: set[Path] = set()
    while True:
        try:
            return SampleBank.load(files, seqs, body)
        except SampleError as e:
            bad = getattr(e, "path", None)
            if bad is None:
                raise
            if resample is None or bad in seen or not bad.exists():
                raise SampleError(f"{e}; delete {bad} and run again to sample it afresh") from None
            seen.add(bad)
            print(f"ngif train: {bad}: damaged ({e}); sampling it again", file=sys.stderr)
            bad.unlink()
            files = resample()


def prepared_bank(bank: SampleBank, cfg: TrainConfig, progress: bool = False) -> SampleBank:
    """``bank`` with what ``cfg`` trains on beside the cached samples, made once a run: f_w's point
    targets (when a stage teaches them) and each point's second skinning (``model.contact_radius``)."""
    if any(st.loss.weights_points for st in cfg.stages) and cfg.model.skinning != "nearest_body":
        bank = bank.with_point_weights(cfg.point_weights, progress=progress)
    return bank.with_contact(cfg.model.contact_radius, progress=progress, margin=cfg.model.contact_margin)


def work_folder(out: Path, work: Path | None = None) -> Path:
    """Where a run's checkpoints and logs go: ``work``, else PROFILE.train/ beside the profile."""
    return Path(work) if work is not None else Path(out).with_name(Path(out).stem + ".train")


def train_profile(data: list[Path], out: Path, cfg: TrainConfig, work: Path | None = None, resume: bool = False,
                  cache: Path | None = None, body_path: Path | None = None, layout: str | None = None,
                  scale: float = 1.0, progress: bool = True, command: str = "") -> dict:
    """Train on ``data`` and write the profile ``out``; returns the summary (also in work/summary.json)."""
    t0 = time.perf_counter()
    out = Path(out)
    work = work_folder(out, work)
    check_config(cfg)  # before the sampling and the work folder, not after them
    device = pick_device(cfg.device)  # a GPU asked for and absent, refused before anything is made
    check_writable(out, make_folder=True)  # before the training, not when the profile is written
    if cache is not None and Path(cache).exists() and not Path(cache).is_dir():
        raise TrainError(f"--cache {cache}: a file, not a folder")  # before the work folder is made
    if resume and (work / CHECKPOINT).exists():  # before config.json is rewritten with this run's settings
        check_resumable(work / CHECKPOINT, cfg)
    elif resume:  # said with --json too (stderr): the run is not what was asked for
        print(f"ngif train: --resume: no checkpoint in {work}; starting afresh", file=sys.stderr)
    body = load_body_model(body_path)
    _warn_pose_correctives(cfg, body)
    sets = open_datasets(data, body, layout, scale)
    records = [r for s in sets for r in s.records]
    # one subject: its betas; several (a multi-subject model): their mean is the profile's default shape
    betas = common_betas(records, body) if not cfg.model.num_betas else mean_betas(records)
    seqs = [q for s in sets for q in s.sequences]
    train_seqs, val_seqs = split_sequences(seqs, cfg.validation.sequences, cfg.validation.fraction, cfg.seed,
                                           folders=len(sets) > 1)  # names folder/sequence (open_datasets)
    if not val_seqs and len(train_seqs) == 1 and cfg.validation.fraction > 0:
        import warnings
        warnings.warn(f"all {len(records)} scans are in one sequence ({train_seqs[0]}): nothing is held out for "
                      "validation. To hold out data, give each take its own 'sequence' in its parameter files, or "
                      "pass each take as its own --data folder (then --set validation.sequences=NAME picks one)",
                      DatasetWarning, stacklevel=2)

    t_cache = time.perf_counter()
    computed = 0
    from training.train.distributed import barrier, init, shard
    dist = init(device)
    main = dist.is_main
    if dist.active:  # each process samples its share of the scans first; then every file is there
        computed += _sample_shard(sets, cfg, dist, body, cache, progress and main)[1]
        barrier(dist)
    files, now = cache_sets(sets, cfg, body, cache, progress and main, shared=dist.active)
    computed += now
    cache_secs = time.perf_counter() - t_cache

    resampled = [0]

    def resample():  # a damaged cache file, removed: sampled again (one process only)
        again, now = cache_sets(sets, cfg, body, cache, progress and main)
        resampled[0] += now
        return again
    bank = prepared_bank(load_cached_bank(files, seqs, body, None if dist.active else resample), cfg, progress and main)
    computed += resampled[0]
    tr = [i for i, q in enumerate(seqs) if q in train_seqs]
    va = [i for i, q in enumerate(seqs) if q in val_seqs]
    train_bank, val_bank = bank.subset(tr), (bank.subset(va) if va else None)
    # the work folder once the samples are made and read: a run refused before (its data, its
    # cache) leaves nothing behind but the samples it made, which the next run takes
    work.mkdir(parents=True, exist_ok=True)  # (the trainer writes config.json once a resume is accepted)
    if main:  # a checkpoint or log a killed run was writing (other ranks' writers are this run's)
        remove_partials(work)
    # every process trains on its shard of the training scans (rank 0 validates and writes)
    trainer = Trainer(cfg, train_bank.subset(shard(train_bank.num_scans, dist)), val_bank, work, dist=dist)
    result = trainer.run(progress=progress and main, resume=resume)
    if not main:  # rank 0 fits the bound, exports and writes the summary
        barrier(dist)
        return {"rank": dist.rank, "world": dist.world, "steps": result["steps"]}

    trainer.model.bone_radii.copy_(fit_bone_radii_to(train_bank))
    meta = {
        "name": out.stem,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": command,
        "subject": subject_info(data),
        "model": to_dict(cfg.model),
        "train": to_dict(cfg),
        "skinning": cfg.model.skinning,
        "bounds": {"margin": round(garment_margin(train_bank), 4),
                   # exactly the float32 radii the graphs hold, so `ngif export` rebuilds the same SDF graph
                   "bone_radii": [float(r) for r in trainer.model.bone_radii]},
        "data": {"folders": [str(d) for d in data], "made_by": dataset_commands(data), "train_sequences": train_seqs, "validation_sequences": val_seqs,
                 "train_scans": train_bank.num_scans, "validation_scans": len(va)},
        "training_poses": sorted({pose_identity(p) for p in train_bank.poses}),
        "validation": {k: round(v, 4) for k, v in result.items() if k.startswith("val_")},
        "training": {k: result[k] for k in ("steps", "seconds", "points_per_second", "precision", "device")},
    }
    try:
        exported = export_profile(trainer.model, out, body, betas, meta)
    except ExportError as e:  # the training is not lost: the last checkpoint holds it
        raise TrainError(f"{out}: not written: {e}. The trained networks are kept in {work}: the same "
                         "ngif train command with --resume exports them without training again") from None
    png = None
    try:
        from training.train.plot import plot_losses
        png = plot_losses(work / "log.jsonl", out.with_name(out.stem + ".loss.png"), cfg,
                          title=f"{out.name}: {train_bank.num_scans} scans, {result['steps']} steps")
    except ImportError:  # matplotlib is optional; the JSONL log holds every figure
        pass
    summary = {"profile": str(out), "loss_png": None if png is None else str(png), "work": str(work),
               "scans": len(records), "train_scans": train_bank.num_scans, "validation_scans": len(va),
               "validation_sequences": val_seqs, "cache_computed": computed, "cache_seconds": round(cache_secs, 1),
               **{k: v for k, v in result.items()}, "profile_bytes": exported["bytes"],
               "export_max_abs_diff": exported["export_max_abs_diff"],
               "total_seconds": round(time.perf_counter() - t0, 1)}
    summary["processes"] = dist.world
    (work / "summary.json").write_text(json.dumps(summary, indent=1))
    barrier(dist)
    return summary
