"""A small data-parallel run for the test (and for trying a launcher): stand-in scans, a tiny model,
a fixed number of steps; prints the loss curve's end and the validation error as JSON on rank 0.

    python -m training.train.ddp_check --steps 40                                  # one process
    torchrun --standalone --nproc_per_node=2 -m training.train.ddp_check --steps 40  # two, same global batch
"""
from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--frames", type=int, default=4, help="scans in the global batch")
    p.add_argument("--work", default=None, help="work folder (default: a temporary one)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--stop-after", type=int, default=None, help="stop at this step (to resume later)")
    a = p.parse_args(argv)
    import torch

    from runtime.body import load_body_model
    from training.model.config import MLPConfig, ModelConfig
    from training.train.bench import standin_bank
    from training.train.config import BatchConfig, TrainConfig, ValidationConfig
    from training.train.distributed import init, shard
    from training.train.loop import Trainer
    torch.set_num_threads(1)
    dist = init()
    body = load_body_model()
    bank = standin_bank(body, scans=8, points=2048, seed=0)
    val = standin_bank(body, scans=2, points=2048, seed=1)
    small = ModelConfig(weights_net=MLPConfig(width=32, depth=2), deform_net=MLPConfig(width=32, depth=2),
                        sdf_net=MLPConfig(width=32, depth=3, skips=(1,)), normal_net=MLPConfig(width=32, depth=2))
    cfg = TrainConfig(model=small, batch=BatchConfig(frames=a.frames, surface=64, near=(64, 32), uniform=16, body=64),
                      validation=ValidationConfig(every=0, points=2048), checkpoint_every=10, precision="fp32")
    n = len(cfg.stages)
    stages = tuple(replace(s, steps=max(1, a.steps // n)) for s in cfg.stages)
    cfg = replace(cfg, stages=stages)
    work = a.work or tempfile.mkdtemp(prefix="ngif-ddp-")
    tr = Trainer(cfg, bank.subset(shard(bank.num_scans, dist)), val, work, dist=dist)
    res = tr.run(progress=False, resume=a.resume, stop_after=a.stop_after)
    if dist.is_main:
        print(json.dumps({"world": dist.world, "steps": res["steps"], **{k: v for k, v in res.items() if k.startswith("val_")}}))
    if dist.active:
        import torch.distributed as td
        td.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
