"""Data-parallel training across processes and machines (torch.distributed, launched by torchrun).

Every process holds the whole model and a shard of the scans; each step it draws its share of the
global batch from its shard, and the gradients are averaged over all processes before the
optimiser steps, so every replica stays identical (the staged schedule freezes networks, which is
why this averages the gradients of the optimiser's own parameters instead of wrapping the model in
DistributedDataParallel). Rank 0 writes the log and the checkpoints; a checkpoint resumes on any
number of processes.

    torchrun --standalone --nproc_per_node=2 -m app.cli train --data DIR --out P.ngif          # one machine
    torchrun --nnodes=2 --node_rank=R --rdzv_backend=c10d --rdzv_endpoint=HOST:29400 \\
             --nproc_per_node=2 -m app.cli train --data DIR --out P.ngif                       # two machines
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands among the training processes."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def from_env() -> DistInfo:
    """The ranks torchrun (or any launcher setting RANK/WORLD_SIZE/LOCAL_RANK) gave this process."""
    def num(name: str, default: int) -> int:
        v = os.environ.get(name)
        try:
            return int(v) if v is not None else default
        except ValueError:
            raise ValueError(f"{name}={v!r}: expected an integer (set by torchrun)") from None
    world = num("WORLD_SIZE", 1)
    rank = num("RANK", 0)
    if not (world >= 1 and 0 <= rank < world):
        raise ValueError(f"RANK={rank}, WORLD_SIZE={world}: expected 0 <= RANK < WORLD_SIZE")
    return DistInfo(rank=rank, world=world, local_rank=num("LOCAL_RANK", 0))


def init(device: torch.device | None = None) -> DistInfo:
    """Join the process group when launched with several processes (gloo on CPU, nccl on CUDA)."""
    info = from_env()
    if info.active:
        import torch.distributed as dist
        if not dist.is_initialized():
            backend = "nccl" if device is not None and device.type == "cuda" else "gloo"
            dist.init_process_group(backend=backend)
    return info


def shard(n: int, info: DistInfo) -> list[int]:
    """This process's share of ``n`` items (every world-th from its rank)."""
    return list(range(info.rank, n, info.world))


def average_gradients(params: list[torch.Tensor], info: DistInfo) -> None:
    """Replace each parameter's gradient with its mean over the processes (one all-reduce)."""
    if not info.active:
        return
    import torch.distributed as dist
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= info.world
    k = 0
    for g in grads:
        g.copy_(flat[k:k + g.numel()].view_as(g))
        k += g.numel()


def mean_values(values: list[float], info: DistInfo) -> list[float]:
    """Each number's mean over the processes, in one all-reduce (the global batch's losses for the log)."""
    if not info.active:
        return values
    import torch.distributed as dist
    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return (t / info.world).tolist()


def broadcast_module(module: torch.nn.Module, info: DistInfo) -> None:
    """Make every replica hold rank 0's parameters and buffers."""
    if not info.active:
        return
    import torch.distributed as dist
    for t in module.state_dict().values():
        dist.broadcast(t, src=0)


def barrier(info: DistInfo) -> None:
    if info.active:
        import torch.distributed as dist
        dist.barrier()
