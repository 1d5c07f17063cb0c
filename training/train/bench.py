"""Training throughput: optimisation steps of each stage on stand-in samples (points around the
default body in random poses), timed in float32 and bf16, so the figures need no dataset."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from runtime.body import BodyModel, load_body_model, pose_body
from training.train.config import TrainConfig
from training.train.data import PointSet, SampleBank, frames_from_params
from training.train.loop import Trainer


def standin_bank(body: BodyModel, scans: int = 8, points: int = 4096, seed: int = 0,
                 shapes: bool = False) -> SampleBank:
    """Scans of the bare body in random poses (and, with ``shapes``, random body shapes): surface =
    body vertices, near points jittered from them. The targets are rough (distance to the nearest
    vertex); the bank only exercises the maths."""
    rng = np.random.default_rng(seed)
    poses = rng.normal(scale=0.2, size=(scans, 72))
    trans = np.zeros((scans, 3))
    betas = rng.normal(scale=1.0, size=(scans, body.num_betas)) if shapes else None
    pb = pose_body(body, poses, betas, trans)
    V = pb.vertices
    t = lambda a, dt=torch.float32: torch.as_tensor(np.ascontiguousarray(a), dtype=dt)  # noqa: E731
    idx = rng.integers(0, body.num_vertices, size=(scans, points))
    surf = np.take_along_axis(V, idx[..., None], 1)
    nrm = np.zeros_like(surf)
    nrm[..., 1] = 1.0
    sets = {"surface": PointSet(t(surf), torch.zeros(surf.shape[:2]), t(nrm), t(idx, torch.int64))}
    for name, sigma in (("near0", 0.01), ("near1", 0.1), ("uniform", 0.5)):
        off = rng.normal(scale=sigma, size=surf.shape)
        sets[name] = PointSet(t(surf + off), t(np.linalg.norm(off, axis=-1)), t(nrm), t(idx, torch.int64))
    return SampleBank(ids=[f"standin:{i}" for i in range(scans)], sequences=["standin"] * scans, sets=sets,
                      body_vertices=t(V), body_weights=t(body.weights),
                      frames=frames_from_params(body, poses, betas, trans), sigmas=(0.01, 0.1), poses=poses)


def bench_training(cfg: TrainConfig, steps: int = 30, warmup: int = 5, precisions: tuple[str, ...] = ("fp32", "bf16"),
                   threads: int = 0, bank: SampleBank | None = None) -> dict:
    """Points per second of every stage of ``cfg`` (forward + backward + Adam), per precision, on
    ``bank`` (default: stand-in samples around the bare body)."""
    import tempfile
    samples = "dataset" if bank is not None else "stand-in"
    if bank is None:
        bank = standin_bank(load_body_model()).with_contact(cfg.model.contact_radius, margin=cfg.model.contact_margin)
    b = cfg.batch
    res: dict = {"batch_points": b.frames * (b.surface + sum(b.near) + b.uniform + b.body),
                 "threads": threads or torch.get_num_threads(), "samples": samples, "scans": bank.num_scans,
                 "stages": {}}
    if cfg.model.contact_radius > 0 and bank.sets["surface"].contact_index is not None:
        # of the bank's points (a batch draws more of them where the errors are: batch.focus)
        has = [ps.contact_index >= 0 for ps in bank.sets.values()]
        res["contact_fraction"] = round(sum(int(h.sum()) for h in has) / sum(h.numel() for h in has), 4)
    for prec in precisions:
        for k, st in enumerate(cfg.stages):
            one = replace(cfg, stages=(replace(st, steps=warmup + steps),), precision=prec, threads=threads,
                          validation=replace(cfg.validation, every=0), checkpoint_every=10 ** 9)
            with tempfile.TemporaryDirectory() as d:
                tr = Trainer(one, bank, None, d)
                for _ in range(warmup):
                    tr.train_step()
                t0 = time.perf_counter()
                for _ in range(steps):
                    tr.train_step()
                dt = time.perf_counter() - t0
            res["stages"].setdefault(st.name, {})[prec] = {"steps_per_s": round(steps / dt, 2),
                                                           "points_per_s": int(res["batch_points"] * steps / dt)}
    return res
