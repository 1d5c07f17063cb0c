"""The staged trainer (Sec. 3.5): one Adam per stage over exactly the networks it trains, cosine
learning rate, a JSONL log of every loss, validation on held-out sequences, atomic safetensors
checkpoints and resume.

A run killed at any moment resumes from its last checkpoint: the model, the optimiser, the step
and the batch generator's state are restored, and the log is cut back to that step, so the
resumed run draws the same batches and continues the same loss curve.
"""
from __future__ import annotations

import hashlib
import json
import dataclasses
import math
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from runtime.fileio import atomic_write
from training.config import differing_fields, flat_dict, to_dict
from training.model.config import saved_model_dict
from training.model.networks import NETWORKS, NeuralGIF
from training.train.config import POINT_WEIGHT_KINDS, StageConfig, TrainConfig
from training.train.data import FOCUS_MAX, Batch, SampleBank
from training.train.distributed import DistInfo, average_gradients, barrier, broadcast_module, mean_values

CHECKPOINT = "checkpoint.safetensors"
LOG = "log.jsonl"
PREVIOUS_CHECKPOINT, PREVIOUS_LOG = "previous.checkpoint.safetensors", "previous.log.jsonl"
"""Where a fresh run (no --resume) sets aside the checkpoint and log of the run before it in the
same work folder: kept, one generation, and never resumed by mistake."""
CHECKPOINT_FORMAT = 1


RANK_SEED = 7919
"""Each process's batch generator is seeded with seed + RANK_SEED * rank."""


class TrainError(ValueError):
    """A configuration or checkpoint that cannot be trained with; the message names the field/file."""


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainError("device: cuda asked for, but torch sees no CUDA GPU")
    if name not in ("cpu", "cuda"):
        raise TrainError(f"device: expected cpu, cuda or auto, got {name!r}")
    return torch.device(name)


BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
"""CPU flags of bf16 matrix instructions, best first: AMX tiles (Intel Sapphire Rapids on), AVX-512
BF16 dot products (AMD Zen 4 and 5, Intel Cooper Lake). Without either, bf16 matrix products are
emulated, and auto keeps float32."""


CPUINFO = Path("/proc/cpuinfo")


def cpu_bf16_units() -> str | None:
    """The best of :data:`BF16_CPU_FLAGS` on the ``flags`` lines of :data:`CPUINFO`, or None: none
    of them, or no such file to read (not Linux)."""
    try:
        cpuinfo = CPUINFO.read_text()
    except OSError:
        return None
    flags: set[str] = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "flags":
            flags.update(value.split())
    return next((f for f in BF16_CPU_FLAGS if f in flags), None)


def pick_precision(name: str, device: torch.device) -> torch.dtype | None:
    """None (float32) or torch.bfloat16 for the networks' matrix products."""
    if name == "fp32":
        return None
    if name == "bf16":
        return torch.bfloat16
    if name != "auto":
        raise TrainError(f"precision: expected fp32, bf16 or auto, got {name!r}")
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    return torch.bfloat16 if cpu_bf16_units() else None


def check_stages(cfg: TrainConfig, model: NeuralGIF) -> None:
    have = model.networks()
    for k, st in enumerate(cfg.stages):
        where = f"stages.{k} ({st.name})"
        _positive_int(st.steps, f"{where}.steps", 0, MAX_STEPS)
        for name in st.train:
            if name not in NETWORKS:
                raise TrainError(f"{where}.train: unknown network {name!r} (known: {', '.join(NETWORKS)})")
            if name not in have:
                raise TrainError(f"{where}.train: this model has no {name!r} network "
                                 f"(skinning={model.cfg.skinning}, displacement={model.cfg.displacement})")
        if not st.train:
            raise TrainError(f"{where}.train: a stage must train at least one network")
        if st.hold_steps < 0:
            raise TrainError(f"{where}.hold_steps: must be >= 0")
        if not (st.hold_lr > 0 and math.isfinite(st.hold_lr)):
            raise TrainError(f"{where}.hold_lr: expected a positive fraction of the stage's learning rate, "
                             f"got {st.hold_lr}")
        for name in st.hold:
            if name not in st.train:
                raise TrainError(f"{where}.hold: {name!r} is not one of the networks this stage trains "
                                 f"({', '.join(st.train)})")
        if st.hold_steps and set(st.train) <= set(st.hold):
            raise TrainError(f"{where}.hold: holds every network the stage trains, so its first "
                             f"{st.hold_steps} steps would train nothing")
        L = st.loss
        if (L.weights_body or L.weights_points) and model.f_w is None:
            raise TrainError(f"{where}.loss: weight losses need f_w (skinning=learned or residual)")
        if not any((L.sdf, L.weights_body, L.weights_points, L.offset, L.normal)):
            raise TrainError(f"{where}.loss: every loss weight is 0")
    if not sum(st.steps for st in cfg.stages):
        raise TrainError("stages: no step to train (every stage's steps are 0, or there is no stage): the profile "
                         "would hold untrained networks")


def check_point_weights(cfg: TrainConfig) -> None:
    pw = cfg.point_weights
    if pw.kind not in POINT_WEIGHT_KINDS:
        raise TrainError(f"point_weights.kind: expected one of {', '.join(POINT_WEIGHT_KINDS)}, got {pw.kind!r}")
    for name in ("spread", "blend"):
        v = getattr(pw, name)
        if not (v > 0 and math.isfinite(v)):
            raise TrainError(f"point_weights.{name}: expected a positive number, got {v!r}")
    for name in ("neighbours", "stride"):
        if getattr(pw, name) < 1:
            raise TrainError(f"point_weights.{name}: expected 1 or more, got {getattr(pw, name)!r}")


def check_model(cfg: TrainConfig) -> NeuralGIF:
    """The model settings as the model itself checks them (kinds, encodings, ranges), and each
    network's width, depth and skips, refused as a TrainError before any sampling instead of when
    the trainer builds (or first runs) the networks. Returns the model it built."""
    for name, net in ((n, getattr(cfg.model, n)) for n in ("weights_net", "deform_net", "sdf_net", "normal_net",
                                                            "modulation_net", "shape_net")):
        if not (isinstance(net.width, int) and 1 <= net.width <= MAX_WIDTH and isinstance(net.depth, int)
                and 1 <= net.depth <= MAX_DEPTH):
            raise TrainError(f"model.{name}: width must be 1 to {MAX_WIDTH} and depth 1 to {MAX_DEPTH}, got "
                             f"width={net.width!r}, depth={net.depth!r}")
        if any(not (0 < k < net.depth) for k in net.skips):
            raise TrainError(f"model.{name}.skips: expected hidden layers 1..{net.depth - 1}, got {list(net.skips)}")
    try:
        return NeuralGIF(cfg.model)
    except ValueError as e:
        raise TrainError(str(e)) from None


MAX_WIDTH, MAX_DEPTH = 16384, 64
"""The largest network a configuration may ask for (the official code's is 960 wide, 4 deep): past
them a run fails building the model or at its first step, as a traceback from torch."""
MAX_BATCH_FRAMES, MAX_BATCH_POINTS = 4096, 1_000_000
"""A batch's scans and each kind of point per scan, at most (the defaults: 8 and 64-256)."""
MAX_SAMPLES = 10_000_000
"""Samples of one kind per scan in the cache, at most (the defaults: 10,000-20,000)."""
MAX_STEPS = 100_000_000


def _positive_int(value, where: str, least: int = 1, most: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < least or (most is not None and value > most):
        span = f"{least} or more" if most is None else f"from {least} to {most}"
        raise TrainError(f"{where}: expected an integer {span}, got {value!r}")


def check_config(cfg: TrainConfig) -> None:
    """Every setting a run could only fail on later (after the sample cache is built, or as a
    traceback deep in torch): refused up front, naming the setting."""
    model = check_model(cfg)
    check_stages(cfg, model)
    check_point_weights(cfg)
    check_focus(cfg)
    if cfg.weights_loss not in ("kl", "l1"):
        raise TrainError(f"weights_loss: expected kl or l1, got {cfg.weights_loss!r}")
    if cfg.precision not in ("fp32", "bf16", "auto"):
        raise TrainError(f"precision: expected fp32, bf16 or auto, got {cfg.precision!r}")
    _positive_int(cfg.seed, "seed", 0, 2 ** 32 - 1)
    _positive_int(cfg.threads, "threads", 0, 4096)
    _positive_int(cfg.checkpoint_every, "checkpoint_every")
    _positive_int(cfg.cache_workers, "cache_workers", 1, 256)
    for k, st in enumerate(cfg.stages):
        where = f"stages.{k} ({st.name})"
        if not (math.isfinite(st.lr) and st.lr > 0 and math.isfinite(st.lr_end) and st.lr_end >= 0):
            raise TrainError(f"{where}: lr and lr_end must be finite, lr above 0 and lr_end 0 or more, got "
                             f"lr={st.lr!r}, lr_end={st.lr_end!r}")
        if not (math.isfinite(st.normal_band) and st.normal_band > 0):
            raise TrainError(f"{where}.normal_band: expected a positive distance in metres, got {st.normal_band!r}")
        for name, w in dataclasses.asdict(st.loss).items():
            if not (math.isfinite(w) and w >= 0):
                raise TrainError(f"{where}.loss.{name}: expected a weight of 0 or more, got {w!r}")
    b = cfg.batch
    _positive_int(b.frames, "batch.frames", 1, MAX_BATCH_FRAMES)
    for name in ("surface", "uniform", "body"):
        _positive_int(getattr(b, name), f"batch.{name}", 0, MAX_BATCH_POINTS)
    for k, n in enumerate(b.near):
        _positive_int(n, f"batch.near.{k}", 0, MAX_BATCH_POINTS)
    if not (b.surface or sum(b.near) or b.uniform):
        raise TrainError("batch: surface, near and uniform are all 0, so a step has no point to learn from")
    if len(b.near) != len(cfg.sampling.sigmas) or len(b.near_weights) != len(b.near):
        raise TrainError(f"batch.near / batch.near_weights: one per sampling sigma ({len(cfg.sampling.sigmas)}), got "
                         f"{len(b.near)} and {len(b.near_weights)}")
    for name, w in (("surface_weight", b.surface_weight), ("uniform_weight", b.uniform_weight),
                    *((f"near_weights.{k}", w) for k, w in enumerate(b.near_weights))):
        if not (math.isfinite(w) and w >= 0):
            raise TrainError(f"batch.{name}: expected a weight of 0 or more, got {w!r}")
    sm = cfg.sampling
    _positive_int(sm.surface, "sampling.surface", 1, MAX_SAMPLES)
    _positive_int(sm.per_sigma, "sampling.per_sigma", 1 if sm.sigmas else 0, MAX_SAMPLES)
    _positive_int(sm.uniform, "sampling.uniform", 0, MAX_SAMPLES)
    _positive_int(sm.seed, "sampling.seed", 0, 2 ** 32 - 1)
    if not all(math.isfinite(x) and 0 < x <= 10 for x in sm.sigmas) or not (math.isfinite(sm.box_padding)
                                                                           and 0 <= sm.box_padding <= 10):
        raise TrainError(f"sampling: sigmas must be above 0 and box_padding 0 or more, both at most 10 metres, got "
                         f"{list(sm.sigmas)} and {sm.box_padding!r}")
    v = cfg.validation
    _positive_int(v.every, "validation.every", 0)
    _positive_int(v.points, "validation.points")
    if not (0.0 <= v.fraction < 1.0):
        raise TrainError(f"validation.fraction: expected a fraction from 0 to under 1, got {v.fraction!r}")


def check_focus(cfg: TrainConfig) -> None:
    b = cfg.batch
    for name in ("focus", "scan_focus"):
        if not (0.0 <= getattr(b, name) <= 1.0):
            raise TrainError(f"batch.{name}: expected a fraction from 0 to 1, got {getattr(b, name)!r}")
    for name in ("focus_floor", "focus_band", "focus_init"):
        v = getattr(b, name)
        if not (0 < v <= FOCUS_MAX):  # the errors are kept in float16
            raise TrainError(f"batch.{name}: expected a positive number of metres (at most {FOCUS_MAX:g}), got {v!r}")


def check_focus_resumable(path: Path, cfg: TrainConfig, meta: dict[str, str], tensors: dict[str, Tensor],
                          tables: dict[str, Tensor], samples: str | None = None) -> None:
    """Refuse to resume a checkpoint whose draws were not this run's: another ``batch.focus`` (a run
    saved before hard-example draws existed drew uniformly), or error tables that do not fit
    ``tables``, the ones to restore, or a checkpoint trained on other samples than ``samples``
    (:func:`focus_fingerprint` of this run's training bank; None: not checked, as on several
    processes, whose shards differ), with hard-example draws or without."""
    batch = checkpoint_config(meta).get("batch")
    if not isinstance(batch, dict):
        return
    for name in ("focus", "scan_focus"):
        saved = batch.get(name, 0.0)  # runs saved before hard-example draws drew uniformly
        if saved != getattr(cfg.batch, name):
            raise TrainError(f"{path}: the checkpoint was trained with batch.{name}={saved}, this run has "
                             f"{getattr(cfg.batch, name)}; resume with --set batch.{name}={saved}")
    for name, e in tables.items():
        t = tensors.get(f"focus.{name}")
        if t is not None and t.shape != e.shape:
            raise TrainError(f"{path}: focus.{name}: the checkpoint's error table is {tuple(t.shape)}, these "
                             f"samples need {tuple(e.shape)} (other scans or another sample cache)")
    # checkpoints saved before it was kept are matched by the tables' shape alone; before 2026-12-25 it
    # was kept only with hard-example draws
    saved_samples = meta.get("focus_samples")
    if samples is not None and saved_samples is not None and saved_samples != samples:
        what = "error tables are for" if tables else "steps drew from"
        raise TrainError(f"{path}: focus_samples: the checkpoint's {what} other samples (other scans or another "
                         "sample cache than this run's" + (", though as many" if tables else "") + "); resume on "
                         "the data it was trained on, or start a new run")


def focus_fingerprint(bank: SampleBank) -> str:
    """What a checkpoint's error tables belong to: the training scans' identities and a strided
    sample of their cached surface points (other scans of the same count and size differ)."""
    h = hashlib.sha256("\n".join(bank.ids).encode())
    h.update(bank.surface_points[:, ::61].contiguous().numpy().tobytes())
    return h.hexdigest()[:32]


@contextmanager
def flush_denormals():
    """Denormals flushed to zero while training (they make LeakyReLU/softplus layers crawl on CPU),
    and the processor's state put back after: it is global, and other code (hypothesis, numerics
    in the same process) may need subnormal numbers."""
    already = 5e-324 * 1.0 == 0.0  # the smallest subnormal reads as zero when flushing is on
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if not already:
            torch.set_flush_denormal(False)


@dataclass
class StepResult:
    loss: float
    terms: dict[str, float]


def read_checkpoint_meta(path: Path) -> dict[str, str]:
    """A checkpoint file's metadata (its header only), its format checked; errors name the file."""
    from safetensors import SafetensorError
    from safetensors.torch import safe_open
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (OSError, SafetensorError) as e:
        raise TrainError(f"{path}: not a readable checkpoint ({e})") from None
    if meta.get("format") != str(CHECKPOINT_FORMAT):
        raise TrainError(f"{path}: checkpoint format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT}")
    return meta


def read_checkpoint(path: Path) -> tuple[dict[str, str], dict[str, Tensor]]:
    """(metadata, tensors) of a checkpoint file, its format checked; errors name the file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    meta = read_checkpoint_meta(path)
    try:
        tensors = load_file(str(path))
    except (OSError, SafetensorError) as e:
        raise TrainError(f"{path}: not a readable checkpoint ({e})") from None
    if "sha256" in meta and meta["sha256"] != tensors_digest(tensors):  # (checkpoints before it have none)
        raise TrainError(f"{path}: damaged (its tensors differ from the checksum written with them: a byte changed "
                         "on disk); the run cannot resume from it: start afresh (--force in place of --resume, "
                         "over a profile the run wrote), or restore the file")
    return meta, tensors


def tensors_digest(tensors: dict[str, Tensor]) -> str:
    """SHA-256 over a checkpoint's tensors (names, dtypes, shapes and bytes, in name order): written
    in its metadata, so a byte changed on disk is refused instead of resumed from silently."""
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().cpu().contiguous()
        h.update(f"{k}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def load_model_state(model: NeuralGIF, tensors: dict[str, Tensor], where: str = "checkpoint") -> None:
    """Load a checkpoint's ``model.*`` tensors into ``model``, strictly."""
    state = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    state.setdefault("bone_radii", model.bone_radii)  # checkpoints older than the bone bound
    try:
        model.load_state_dict(state)
    except RuntimeError as e:  # missing, unexpected or mis-shaped tensors
        raise TrainError(f"{where}: its networks do not fit this model configuration "
                         f"({str(e).splitlines()[0][:200]})") from None


def checkpoint_config(meta: dict[str, str]) -> dict:
    """The training configuration a checkpoint's metadata records (as saved); {} if none or unreadable."""
    try:
        saved = json.loads(meta.get("config", "{}"))
    except json.JSONDecodeError:
        return {}
    return saved if isinstance(saved, dict) else {}


MACHINE_FIELDS = ("device", "threads", "cache_workers")
"""Settings of the machine a run is on, not of the run: ``--resume`` takes them from this invocation."""


def _known_fields(data: Any, schema: Any, where: str, dropped: list[str]) -> Any:
    """``data`` (a saved configuration) with the fields ``schema`` (today's, as ``to_dict`` gives
    it) does not have left out, their paths appended to ``dropped``; lists of objects (stages) by the
    schema's first object."""
    if isinstance(data, dict) and isinstance(schema, dict):
        out = {}
        for k, v in data.items():
            if k in schema:
                out[k] = _known_fields(v, schema[k], f"{where}{k}.", dropped)
            else:
                dropped.append(where + k)
        return out
    if isinstance(data, list) and isinstance(schema, list) and schema and isinstance(schema[0], dict):
        return [_known_fields(v, schema[0], f"{where}{i}.", dropped) for i, v in enumerate(data)]
    return data


def checkpoint_train_config(path: Path) -> tuple[TrainConfig | None, str]:
    """The training configuration checkpoint ``path`` was trained with, as ``--resume`` takes it when
    given no ``--config``: the fields it predates as it was trained where known, else today's
    defaults; fields today's version has not, left out; the machine's settings (``MACHINE_FIELDS``)
    today's defaults, not the checkpoint's (a GPU run resumed on a CPU). With a note for the user
    (what was left out), or None and why it could not be read as one (the settings given are then
    compared with the checkpoint, as before). A checkpoint that cannot be read at all raises
    :class:`TrainError`, as resuming from it would."""
    from training.config import ConfigError, from_dict
    saved = dict(checkpoint_config(read_checkpoint_meta(path)))
    if not saved:
        return None, "it records no settings"
    if isinstance(saved.get("model"), dict):
        saved["model"] = saved_model_dict(saved["model"])
    dropped: list[str] = []
    saved = _known_fields(saved, to_dict(TrainConfig()), "", dropped)
    try:
        cfg = from_dict(TrainConfig, saved, f"{path}: config")
    except (ConfigError, TypeError, ValueError) as e:
        return None, str(e)
    today = TrainConfig()
    cfg = replace(cfg, **{k: getattr(today, k) for k in MACHINE_FIELDS})
    note = f"; left out, unknown to this version: {', '.join(dropped)}" if dropped else ""
    return cfg, note


def checkpoint_model_config(meta: dict[str, str]) -> dict | None:
    """The model configuration a checkpoint was trained with (its metadata), with the fields it
    predates filled as it was trained; None if it records none."""
    saved = checkpoint_config(meta).get("model")
    return saved_model_dict(saved) if isinstance(saved, dict) else None


def check_resumable(path: Path, cfg: TrainConfig, meta: dict[str, str] | None = None) -> None:
    """Refuse to resume checkpoint ``path`` with another model configuration or schedule
    (:func:`check_schedule_resumable`), naming each field that differs and the --set that gives the
    checkpoint's value. ``meta``: its metadata, if read already (else its header is read)."""
    meta = read_checkpoint_meta(path) if meta is None else meta
    saved = checkpoint_model_config(meta)
    if saved is None:
        check_schedule_resumable(path, cfg, meta)
        return
    a, b = flat_dict(saved), flat_dict(to_dict(cfg.model))
    diff = differing_fields(saved, to_dict(cfg.model))
    if diff:
        said = "; ".join(f"model.{k}: checkpoint {json.dumps(a.get(k))}, this run {json.dumps(b.get(k))}"
                         for k in diff[:6])
        more = f"; {len(diff) - 6} more fields differ" if len(diff) > 6 else ""
        sets = " ".join(f"--set model.{k}={json.dumps(a[k], separators=(',', ':'))}" for k in diff if k in a)
        raise TrainError(f"{path}: the checkpoint's model configuration differs from this run's ({said}{more}); "
                         f"resume with the configuration it was trained with: --resume without --config and these "
                         f"--set takes it from the checkpoint (or {sets})")
    check_schedule_resumable(path, cfg, meta)


def schedule_dict(cfg: dict) -> dict:
    """The parts of a saved training configuration (``to_dict``) that decide which batches the steps
    see and how far each stage goes: ``batch.*``, ``stages.K.*``, ``sampling.*``, ``point_weights.*``,
    ``weights_loss`` and ``seed``,
    flattened as ``--set`` takes them."""
    out = {f"batch.{k}": v for k, v in flat_dict(cfg.get("batch") or {}).items()}
    for k, st in enumerate(cfg.get("stages") or ()):
        if isinstance(st, dict):
            out.update({f"stages.{k}.{name}": v for name, v in flat_dict(st).items()})
    out["stages"] = len(cfg.get("stages") or ())
    # the samples the draws come from and the draws' seed: another one is another loss curve (and
    # another sampling rewrites the cache)
    out.update({f"sampling.{k}": v for k, v in flat_dict(cfg.get("sampling") or {}).items()})
    # what f_w is taught and by which distance: another is another loss curve too
    out.update({f"point_weights.{k}": v for k, v in flat_dict(cfg.get("point_weights") or {}).items()})
    for k in ("seed", "weights_loss"):
        if k in cfg:
            out[k] = cfg[k]
    return out


STAGE_HOLD_DEFAULTS = {"hold": [], "hold_steps": 0, "hold_lr": 1.0}
"""What a stage saved before ``StageConfig.hold`` existed did: hold nothing (as ``to_dict`` writes it)."""


def check_schedule_resumable(path: Path, cfg: TrainConfig, meta: dict[str, str]) -> None:
    """Refuse to resume checkpoint ``path`` with another schedule than it was trained with (the
    batch, the stages' steps, learning rates and losses): the resumed run would not continue the
    same loss curve (a checkpoint from before a change of the defaults, resumed with today's). Names
    each field that differs and the --set that gives the checkpoint's value. Fields the checkpoint
    predates are not compared (``batch.focus`` has its own check)."""
    saved = checkpoint_config(meta)
    if not saved.get("stages") and not saved.get("batch"):
        return  # records no schedule
    a, b = schedule_dict(saved), schedule_dict(to_dict(cfg))
    for k in range(a["stages"]):  # a checkpoint from before ``hold`` held nothing
        for name, default in STAGE_HOLD_DEFAULTS.items():
            a.setdefault(f"stages.{k}.{name}", default)
    diff = sorted(k for k in a if k in b and a[k] != b[k] and k not in ("batch.focus", "batch.scan_focus"))
    if diff:
        said = "; ".join(f"{k}: checkpoint {json.dumps(a[k])}, this run {json.dumps(b[k])}" for k in diff[:6])
        if "stages" in diff:
            raise TrainError(f"{path}: the checkpoint was trained with {a['stages']} stages, this run has "
                             f"{b['stages']}; resume with the configuration it was trained with: --resume without "
                             "--config takes it from the checkpoint")
        sets = " ".join(f"--set {k}={json.dumps(a[k], separators=(',', ':'))}" for k in diff)
        more = f"; {len(diff) - 6} more fields differ" if len(diff) > 6 else ""
        raise TrainError(f"{path}: the checkpoint's schedule differs from this run's ({said}{more}); a resumed "
                         f"run continues the same loss curve only on the schedule it was trained with: --resume "
                         f"without --config and these --set takes it from the checkpoint (or {sets})")


class Trainer:
    """Runs ``cfg.stages`` on ``train`` samples; ``work`` holds the checkpoint and the log."""

    def __init__(self, cfg: TrainConfig, train: SampleBank, val: SampleBank | None, work: Path,
                 device: torch.device | None = None, dist: DistInfo | None = None) -> None:
        check_config(cfg)  # (before the seed is set: the check builds a model of its own)
        self.cfg, self.train_bank, self.val_bank = cfg, train, val
        self.dist = dist or DistInfo()
        # Each process draws its share of the global batch (cfg.batch.frames scans) from its own shard.
        self.batch_cfg = cfg.batch
        if self.dist.active:
            if cfg.batch.frames % self.dist.world:
                raise TrainError(f"batch.frames={cfg.batch.frames} does not split over {self.dist.world} processes")
            self.batch_cfg = replace(cfg.batch, frames=cfg.batch.frames // self.dist.world)
        self.work = Path(work)
        self.work.mkdir(parents=True, exist_ok=True)
        self.device = device or pick_device(cfg.device)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.model = NeuralGIF(cfg.model).to(self.device)
        self.model.autocast_dtype = pick_precision(cfg.precision, self.device)
        if cfg.batch.focus or cfg.batch.scan_focus:
            train.start_focus(cfg.batch.focus_init, points=bool(cfg.batch.focus), scans=bool(cfg.batch.scan_focus))
        self.gen = torch.Generator().manual_seed(cfg.seed + RANK_SEED * self.dist.rank)
        broadcast_module(self.model, self.dist)  # the same seed made the same model; make sure
        self.step = 0
        self.optimizer: torch.optim.Optimizer | None = None
        self._opt_stage = -1
        self.train_frames = train.frames.to(self.device)
        self._val_batch = None
        if val is not None and val.num_scans:
            # A quarter of the points on the surface, the rest spread over the near-surface sets.
            n = cfg.validation.points
            k = len(val.sigmas)
            counts = {"surface": n // 4, **{f"near{i}": (3 * n // 4) // k for i in range(k)}}
            self._val_batch = self._to_device(val.fixed(list(range(val.num_scans)), counts))

    # -- schedule -----------------------------------------------------------------------------
    def stage_at(self, step: int) -> tuple[int, StageConfig, int]:
        """(stage index, stage, step within it) of global ``step``."""
        start = 0
        for k, st in enumerate(self.cfg.stages):
            if step < start + st.steps:
                return k, st, step - start
            start += st.steps
        last = len(self.cfg.stages) - 1
        return last, self.cfg.stages[last], self.cfg.stages[last].steps

    @staticmethod
    def lr_at(st: StageConfig, k: int) -> float:
        t = k / max(st.steps - 1, 1)
        return st.lr_end + 0.5 * (st.lr - st.lr_end) * (1 + math.cos(math.pi * t))

    def _begin_stage(self, index: int, st: StageConfig) -> None:
        nets = self.model.networks()
        for name, net in nets.items():
            net.requires_grad_(name in st.train)
        free = [p for name in st.train if name not in st.hold for p in nets[name].parameters()]
        held = [p for name in st.train if name in st.hold for p in nets[name].parameters()]
        groups = [g for g in ({"params": free, "scale": 1.0}, {"params": held, "scale": st.hold_lr}) if g["params"]]
        self.optimizer = torch.optim.Adam(groups, lr=st.lr)
        self._opt_stage = index

    def _hold(self, st: StageConfig, k: int) -> None:
        """Freeze the stage's ``hold`` networks for its first ``hold_steps`` steps: their parameters
        get no gradient, so Adam leaves them (and their moments) untouched until they are released."""
        if not st.hold:
            return
        held = k < st.hold_steps
        nets = self.model.networks()
        for name in st.hold:
            nets[name].requires_grad_(not held)

    _seconds_before = 0.0
    """Training seconds of the pieces before this one (a resumed run's, from its checkpoint)."""
    _run_t0 = 0.0
    """When this piece's steps began (``time.perf_counter``), for the checkpoint's running total."""
    _sdf_error: Tensor | None = None
    """The last step's (F, P) |SDF error| per point (what hard-example draws record)."""

    @property
    def _focus_tables(self) -> dict[str, Tensor]:
        """The hard-example draws' error tables this run keeps by name (the point sets', and
        ``scans`` with ``batch.scan_focus``; none without either)."""
        b = self.train_bank
        tables = dict(b.errors) if self.cfg.batch.focus and b.errors is not None else {}
        if self.cfg.batch.scan_focus and b.scan_errors is not None:
            tables["scans"] = b.scan_errors
        return tables

    @property
    def _focus_samples(self) -> str:
        """:func:`focus_fingerprint` of the training bank, computed once (checkpoints carry it)."""
        if self._fingerprint is None:
            self._fingerprint = focus_fingerprint(self.train_bank)
        return self._fingerprint

    _fingerprint: str | None = None

    # -- losses ---------------------------------------------------------------------------------
    def _to_device(self, b: Batch) -> Batch:
        # every field is a tensor, the frames (which move like one), None or the drawn sets' names
        return Batch(**{f.name: v.to(self.device) if hasattr(v := getattr(b, f.name), "to") else v for f in fields(Batch)})

    def losses(self, st: StageConfig, b: Batch) -> dict[str, Tensor]:
        L, m = st.loss, self.model
        out: dict[str, Tensor] = {}
        learned = m.f_w is not None
        pw = None if learned else b.nearest_weights
        # residual skinning refines the nearest body vertex's weights (a body vertex is its own nearest)
        prior = b.nearest_weights if m.takes_prior else None
        needs_field = bool(L.sdf or L.offset or L.normal or L.weights_points)
        if L.weights_body:
            wb = m.blend_weights(b.body_points, b.frames, b.body_weights if m.takes_prior else None)
            out["weights_body"] = self.weights_distance(wb, b.body_weights)
        if needs_field:
            if L.sdf or L.offset or L.normal:
                kw = dict(point_weights=pw, prior=prior, with_sdf=bool(L.sdf), with_normals=bool(L.normal),
                          displacement=st.displacement)
                # with model.contact_radius, points in contact are skinned twice and keep the smaller distance
                r = m.contact_forward(b.points, b.frames, b.contact, b.contact_weights, **kw)
                w = r["weights"]  # f_w's weights at the nearest-vertex skinning, what weights_points teaches
            else:
                r, w = {}, m.blend_weights(b.points, b.frames, prior)
            if L.weights_points:
                out["weights_points"] = self.weights_distance(w, b.point_targets)
            if L.sdf:
                err = (r["sdf"] - b.sdf).abs()
                self._sdf_error = err.detach()
                out["sdf"] = err.mean() if b.sdf_weight is None else (err * b.sdf_weight).sum() / b.sdf_weight.sum()
            if L.offset:
                off = r["offset"].reshape(-1, 3)
                if "contact_offset" in r:  # the second skinning's offsets are kept small too
                    off = torch.cat([off, r["contact_offset"]])
                out["offset"] = (off ** 2).sum(-1).mean()
                if "shape_offset" in r:  # ||dp_beta||^2 as well: the shape offset stays small too
                    out["offset"] = out["offset"] + (r["shape_offset"] ** 2).sum(-1).mean()
            if L.normal:
                band = (b.sdf.abs() < st.normal_band).float()
                cos = (r["normals"] * b.normals).sum(-1)
                out["normal"] = ((1 - cos) * band).sum() / band.sum().clamp_min(1.0)
        return out

    def weights_distance(self, w: Tensor, target: Tensor) -> Tensor:
        """Mean over points of KL(target || w) or of sum_i |w_i - target_i| (``weights_loss``)."""
        if self.cfg.weights_loss == "kl":
            return (target * (torch.log(target.clamp_min(1e-8)) - torch.log(w.clamp_min(1e-8)))).sum(-1).mean()
        return (w - target).abs().sum(-1).mean()

    def total(self, st: StageConfig, terms: dict[str, Tensor]) -> Tensor:
        w = st.loss
        return sum(getattr(w, k) * v for k, v in terms.items())

    # -- one step, validation -------------------------------------------------------------------
    def train_step(self) -> StepResult:
        with flush_denormals():
            return self._train_step()

    def _train_step(self) -> StepResult:
        index, st, k = self.stage_at(self.step)
        if self._opt_stage != index:
            self._begin_stage(index, st)
        for g in self.optimizer.param_groups:
            g["lr"] = self.lr_at(st, k) * g["scale"]
        self._hold(st, k)
        # hard-example draws, and their errors recorded
        focus = bool((self.cfg.batch.focus or self.cfg.batch.scan_focus) and st.loss.sdf)
        cpu_batch = self.train_bank.sample(self.batch_cfg, self.gen, focus=focus)
        batch = self._to_device(cpu_batch)
        self.model.train()
        terms = self.losses(st, batch)
        loss = self.total(st, terms)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        average_gradients([p for g in self.optimizer.param_groups for p in g["params"]], self.dist)
        self.optimizer.step()
        if focus:  # after the step, so that on a GPU reading the errors back does not hold up backward
            self.train_bank.record_errors(cpu_batch, self._sdf_error, self.cfg.batch.focus_band)
        self.step += 1
        total, *parts = mean_values([float(loss.detach()), *(float(v.detach()) for v in terms.values())], self.dist)
        return StepResult(total, dict(zip(terms, parts)))

    def validate(self) -> dict[str, float]:
        with flush_denormals(), torch.no_grad():
            return self._validate()

    def _validate(self) -> dict[str, float]:
        """Mean |SDF error| (mm) on the held-out scans: at surface points and at near-surface points."""
        if self._val_batch is None:
            return {}
        b = self._val_batch
        m = self.model
        m.eval()
        res: dict[str, float] = {}
        err_sum = {"surface": 0.0, "near": 0.0}
        n_sum = {"surface": 0, "near": 0}
        pw_all = None if m.f_w is not None else b.nearest_weights
        prior_all = b.nearest_weights if m.takes_prior else None
        for f in range(b.points.shape[0]):  # one scan at a time keeps memory flat
            fr = b.frames.index(torch.tensor([f], device=self.device))
            pw = None if pw_all is None else pw_all[f:f + 1]
            one = (lambda t: None if t is None else t[f:f + 1])  # noqa: E731  this scan's rows
            r = m.contact_forward(b.points[f:f + 1], fr, one(b.contact), one(b.contact_weights), point_weights=pw,
                                  prior=one(prior_all))
            err = (r["sdf"] - b.sdf[f:f + 1]).abs()[0]
            surf = b.sdf[f] == 0
            for key, mask in (("surface", surf), ("near", ~surf)):
                err_sum[key] += float(err[mask].sum())
                n_sum[key] += int(mask.sum())
        for key in err_sum:
            if n_sum[key]:
                res[f"val_{key}_mm"] = 1000 * err_sum[key] / n_sum[key]
        return res

    # -- checkpoints ----------------------------------------------------------------------------
    def save_checkpoint(self) -> Path:
        from safetensors.torch import save
        tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        if self.optimizer is not None:
            for i, state in self.optimizer.state_dict()["state"].items():
                for key, v in state.items():
                    if torch.is_tensor(v):
                        tensors[f"optim.{i}.{key}"] = v.detach().cpu().contiguous()
        tensors["rng.batch"] = self.gen.get_state()
        for name, e in self._focus_tables.items():
            tensors[f"focus.{name}"] = e.contiguous()
        meta = {"format": str(CHECKPOINT_FORMAT), "step": str(self.step), "opt_stage": str(self._opt_stage),
                "seconds": f"{self._seconds_before + (time.perf_counter() - self._run_t0 if self._run_t0 else 0.0):.1f}",
                "world": str(self.dist.world), "config": json.dumps(to_dict(self.cfg), sort_keys=True)}
        meta["focus_samples"] = self._focus_samples  # the samples trained on, with hard-example draws or without
        meta["sha256"] = tensors_digest(tensors)
        path = self.work / CHECKPOINT
        with atomic_write(path) as f:
            f.write(save(tensors, metadata=meta))
        return path

    def load_checkpoint(self, path: Path | None = None) -> int:
        """Restore model, optimiser, batch generator and step; returns the step."""
        path = Path(path or self.work / CHECKPOINT)
        meta, tensors = read_checkpoint(path)
        check_resumable(path, self.cfg, meta)
        one_process = self.dist.world == 1 and int(meta.get("world", "1")) == 1
        # the error tables come back on one process only (several processes' shards start afresh)
        check_focus_resumable(path, self.cfg, meta, tensors, self._focus_tables if one_process else {},
                              self._focus_samples if one_process else None)
        load_model_state(self.model, tensors, str(path))
        self.step = int(meta["step"])
        try:
            self._seconds_before = float(meta.get("seconds", 0.0))  # training time before this piece
        except ValueError:
            self._seconds_before = 0.0
        opt_stage = int(meta.get("opt_stage", -1))
        index, st, _ = self.stage_at(self.step)
        if opt_stage == index and opt_stage >= 0:
            self._begin_stage(index, st)
            sd = self.optimizer.state_dict()
            for i in (i for g in sd["param_groups"] for i in g["params"]):
                keys = [k for k in tensors if k.startswith(f"optim.{i}.")]
                if keys:
                    sd["state"][i] = {k.split(".", 2)[2]: tensors[k].to(self.device) for k in keys}
            self.optimizer.load_state_dict(sd)
        else:
            self.optimizer, self._opt_stage = None, -1
        if one_process:
            self.gen.set_state(tensors["rng.batch"])  # the same batches as the run that was stopped
            for name, e in self._focus_tables.items():
                if f"focus.{name}" in tensors:
                    e.copy_(tensors[f"focus.{name}"])
        else:  # several processes (now or then): each rank's own stream, from the step it resumes at
            self.gen.manual_seed(self.cfg.seed + RANK_SEED * self.dist.rank + 104729 * self.step)
        return self.step

    # -- the run --------------------------------------------------------------------------------
    def run(self, progress: bool = True, resume: bool = False, stop_after: int | None = None) -> dict:
        """Train to the end of the last stage (or ``stop_after`` steps, for tests); returns a summary."""
        from tqdm import tqdm
        main = self.dist.is_main
        log_path = self.work / LOG
        if resume and (self.work / CHECKPOINT).exists():
            self.load_checkpoint()
            if main:
                _truncate_log(log_path, self.step)
        elif main:
            # A fresh run in a work folder of another: its checkpoint and log are set aside together
            # (PREVIOUS_*), so a later --resume continues this run, never the other under this log.
            for name, aside in ((CHECKPOINT, PREVIOUS_CHECKPOINT), (LOG, PREVIOUS_LOG)):
                if (self.work / name).exists():
                    os.replace(self.work / name, self.work / aside)
        if main:  # this run's settings, once a resumed checkpoint is known to take them (a refused one keeps its own)
            (self.work / "config.json").write_text(json.dumps(to_dict(self.cfg), indent=1))
        barrier(self.dist)  # no rank starts before rank 0 has settled the log
        total = self.cfg.total_steps
        end = total if stop_after is None else min(total, stop_after)
        # tqdm's own estimate extrapolates the last steps' rate to the whole run, and the stages differ
        # several-fold in speed: the bar shows :func:`remaining_seconds` instead (each stage's mean
        # step time so far, the others at the mean of the stages seen)
        bar = tqdm(total=total, initial=self.step, disable=not (progress and main), unit="step", dynamic_ncols=True,
                   bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}{postfix}]")
        t_start = t_last = self._run_t0 = time.perf_counter()
        rate, steps_done = None, 0
        b = self.cfg.batch  # the global batch: every process's points
        npts = b.frames * (b.surface + sum(b.near) + b.uniform + b.body)
        stage_time: dict[int, list[float]] = {}
        with open(log_path if main else os.devnull, "a") as log:
            while self.step < end:
                index, st, _ = self.stage_at(self.step)
                t0 = time.perf_counter()
                r = self.train_step()
                dt = time.perf_counter() - t0
                rate = npts / dt if rate is None else 0.95 * rate + 0.05 * npts / dt
                steps_done += 1
                row = {"step": self.step, "stage": st.name, "loss": r.loss, **r.terms,
                       "lr": self.optimizer.param_groups[0]["lr"], "points_per_s": round(rate)}
                stage_end = self.stage_at(self.step)[0] != index or self.step == total
                if main and self.cfg.validation.every and (self.step % self.cfg.validation.every == 0 or stage_end):
                    row.update(self.validate())
                log.write(json.dumps(row) + "\n")
                if main and (self.step % self.cfg.checkpoint_every == 0 or stage_end):
                    log.flush()
                    self.save_checkpoint()
                now = time.perf_counter()
                seen = stage_time.setdefault(index, [0.0, 0])
                seen[0] += now - t_last
                seen[1] += 1
                t_last = now
                bar.set_description(f"{st.name} {index + 1}/{len(self.cfg.stages)}")
                post = {"loss": f"{r.loss:.4g}", "pts/s": f"{rate / 1000:.0f}k"}
                left, stage_left = remaining_seconds([s.steps for s in self.cfg.stages], self.step, stage_time)
                post["eta"] = f"{_clock(left)} (stage {_clock(stage_left)})"
                if "val_near_mm" in row:
                    post["val"] = f"{row['val_near_mm']:.2f}mm"
                bar.set_postfix(post, refresh=False)
                bar.update()
        bar.close()
        secs = time.perf_counter() - t_start
        self._seconds_before += secs
        # the whole run's training time over its pieces (a resume adds its own to the checkpoint's);
        # its points a second over that time, validation and checkpoints in it (the progress bar's
        # rate, of the last steps alone, said the normal stage's, and 0 after a resume to export only)
        return {"steps": self.step, "seconds": round(self._seconds_before, 1), "seconds_this_run": round(secs, 1),
                "points_per_second": round(self.step * npts / self._seconds_before) if self._seconds_before > 0 else 0,
                "steps_this_run": steps_done, "precision": "bf16" if self.model.autocast_dtype else "fp32",
                "device": str(self.device), **self.validate()}


def remaining_seconds(stage_steps: list[int], step: int, seen: dict[int, list[float]]) -> tuple[float, float]:
    """Seconds left of the run and of the current stage, after ``step`` steps: each stage's steps
    at its mean step time so far (``seen``: stage index -> [seconds, steps]); stages not started
    yet at the mean step time of those seen."""
    done = [(t / n) for t, n in seen.values() if n]
    fallback = sum(done) / len(done) if done else 0.0
    left = stage_left = 0.0
    start = 0
    for i, n in enumerate(stage_steps):
        todo = min(n, max(0, start + n - step))
        if todo:
            t, c = seen.get(i, (0.0, 0))
            secs = todo * (t / c if c else fallback)
            left += secs
            if start <= step < start + n:
                stage_left = secs
        start += n
    return left, stage_left


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:02d}:{s % 60:02d}"


def _truncate_log(path: Path, step: int) -> None:
    """Keep the log rows up to ``step`` (what the checkpoint holds); later rows will be redone."""
    keep, last = [], 0
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                row_step = json.loads(line)["step"]
                if row_step <= step:
                    keep.append(line)
                    last = max(last, int(row_step))
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                break  # a row cut by the kill: everything after it is redone
        with atomic_write(path, "w") as f:
            f.write("".join(line + "\n" for line in keep))
    if last < step:
        import sys
        print(f"ngif train: {path}: the loss log reaches step {last} of the checkpoint's {step} (a log removed or "
              f"cut by hand): the loss curve has a gap before step {step + 1}", file=sys.stderr)


def read_log(path: Path) -> list[dict]:
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows
