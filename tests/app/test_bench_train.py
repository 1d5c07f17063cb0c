"""``ngif bench train --data``: training throughput on a dataset's own samples."""
import json

import numpy as np
import pytest

from app.cli import main
from runtime.body import pose_body
from training.data.meshio import save_mesh


@pytest.fixture(scope="module")
def scans(tmp_path_factory, default_body, walk_seq):
    root = tmp_path_factory.mktemp("bench-train") / "scans"
    for k, i in enumerate((0, 150, 300)):
        pb = pose_body(default_body, walk_seq.poses[i], None, walk_seq.trans[i])
        save_mesh(root / f"{k:03d}.ply", pb.vertices[0], default_body.faces)
        np.savez(root / f"{k:03d}.npz", pose=walk_seq.poses[i], trans=walk_seq.trans[i])
    return root


def test_bench_train_times_a_datasets_samples_with_their_second_skinnings(scans, capsys):
    small = ["--set", "sampling.surface=400", "--set", "sampling.per_sigma=400", "--set", "sampling.uniform=200"]
    assert main(["bench", "train", "--data", str(scans), "--scans", "2", "--config", "residual-contact", *small,
                 "--steps", "1", "--precision", "fp32", "--threads", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["samples"] == "dataset" and res["scans"] == 2
    assert 0 < res["contact_fraction"] < 0.5  # the walk's hands hang beside the hips
    assert set(res["stages"]) == {"skinning", "sdf", "deform", "normals"}
    assert all(set(v) == {"fp32"} and v["fp32"]["points_per_s"] > 0 for v in res["stages"].values())


def test_bench_train_names_a_missing_dataset(tmp_path, capsys):
    assert main(["bench", "train", "--data", str(tmp_path / "nowhere"), "--steps", "1"]) != 0
    assert "nowhere" in capsys.readouterr().err
