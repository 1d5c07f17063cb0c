"""Data-parallel training (torchrun, gloo on the CPU): two processes with the same global batch as
one reach the same loss, and a run checkpointed by two processes resumes on one."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from training.train.distributed import DistInfo, from_env, shard

TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]


def _run(cmd, timeout=180):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("{")][-1])


def test_two_processes_reach_the_loss_of_one():
    steps = ["-m", "training.train.ddp_check", "--steps", "120"]
    one = _run([sys.executable, *steps])
    two = _run([*TORCHRUN, *steps])
    assert (one["world"], two["world"]) == (1, 2) and one["steps"] == two["steps"] == 120
    # the same global batch (4 scans: 2 per process), different draws: the same loss within 15 %
    for k in ("val_surface_mm", "val_near_mm"):
        assert abs(two[k] - one[k]) < 0.15 * one[k], (k, one[k], two[k])


def test_a_two_process_checkpoint_resumes_on_one(tmp_path):
    work = str(tmp_path / "work")
    first = _run([*TORCHRUN, "-m", "training.train.ddp_check", "--steps", "40", "--stop-after", "20", "--work", work])
    assert first["steps"] == 20 and (Path(work) / "checkpoint.safetensors").exists()
    rest = _run([sys.executable, "-m", "training.train.ddp_check", "--steps", "40", "--work", work, "--resume"])
    assert rest["world"] == 1 and rest["steps"] == 40
    log = [json.loads(x) for x in (Path(work) / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(1, 41))  # one curve, continued


def test_ranks_from_the_environment(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "3")
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("LOCAL_RANK", "0")
    info = from_env()
    assert info == DistInfo(rank=2, world=3, local_rank=0) and not info.is_main and info.active
    assert shard(8, info) == [2, 5]
    monkeypatch.setenv("RANK", "3")
    with pytest.raises(ValueError, match="RANK"):
        from_env()
