"""``ngif train`` end to end on a tiny dataset: cache, split, stages, profile, loss curve, resume."""
import json

import numpy as np
import pytest

from app.cli import main
from runtime.body import pose_body
from runtime.profile import load_profile

TINY = {
    "model": {"weights_net": {"width": 16, "depth": 2}, "deform_net": {"width": 16, "depth": 2},
              "sdf_net": {"width": 16, "depth": 2, "skips": []}, "normal_net": {"width": 16, "depth": 2}},
    "batch": {"frames": 2, "surface": 16, "near": [16, 16], "body": 16},
    "sampling": {"surface": 400, "per_sigma": 400},
    "validation": {"every": 2, "points": 64},
    "checkpoint_every": 2, "cache_workers": 1, "precision": "fp32",
}


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, default_body):
    from training.data.meshio import save_mesh
    root = tmp_path_factory.mktemp("tiny")
    (root / "scans").mkdir()
    rng = np.random.default_rng(5)
    k = 0
    for seq in ("a", "b", "c"):
        for frame in range(2):
            pose = rng.normal(scale=0.15, size=72)
            v = pose_body(default_body, pose).vertices[0]
            save_mesh(root / "scans" / f"{k:06d}.ply", v, default_body.faces)
            np.savez(root / "scans" / f"{k:06d}.npz", pose=pose, trans=np.zeros(3), betas=np.zeros(10),
                     sequence=np.str_(seq), frame=np.int64(frame))
            k += 1
    return root


def test_train_writes_a_profile_and_resumes(tiny_data, tmp_path, capsys):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "p.ngif"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", str(cfg),
            "--set", "stages.0.steps=2", "--set", "stages.1.steps=2", "--set", "stages.2.steps=2",
            "--set", "stages.3.steps=2", "--set", "validation.sequences=[\"b\"]", "--json"]
    assert main(args) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["steps"] == 8 and s["validation_sequences"] == ["b"] and s["train_scans"] == 4
    assert (tmp_path / "p.loss.png").stat().st_size > 1000
    prof = load_profile(out)
    assert prof.meta["data"]["validation_sequences"] == ["b"] and len(prof.meta["training_poses"]) == 4
    assert prof.meta["command"].startswith("ngif train --data")
    rows = [json.loads(x) for x in (tmp_path / "p.train" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 9)) and "val_near_mm" in rows[-1]
    # A finished run resumed trains nothing more; the cache is reused.
    assert main(args + ["--resume"]) == 0
    s2 = json.loads(capsys.readouterr().out)
    assert s2["steps"] == 8 and s2["steps_this_run"] == 0 and s2["cache_computed"] == 0


def test_config_errors_name_the_field(tiny_data, tmp_path, capsys):
    out = str(tmp_path / "p.ngif")
    assert main(["train", "--data", str(tiny_data), "--out", out, "--set", "model.sdf_net.widht=3"]) == 2
    assert "--set model.sdf_net.widht: no field 'widht'" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"batch": {"frames": "many"}}))
    assert main(["train", "--data", str(tiny_data), "--out", out, "--config", str(bad)]) == 2
    assert "bad.json.batch.frames: expected an integer" in capsys.readouterr().err
    assert main(["train", "--data", str(tiny_data), "--out", out, "--set",
                 "validation.sequences=[\"nope\"]", "--config", str(tmp_path / "missing.json")]) == 2
    assert "missing.json: cannot read" in capsys.readouterr().err


def test_a_profile_records_the_commands_that_made_its_data(tmp_path):
    from training.train.run import dataset_commands
    (tmp_path / "synth").mkdir()
    (tmp_path / "synth" / "subject.json").write_text(json.dumps({"command": "ngif synth --subject default"}))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "subject.json").write_text("{not json")
    (tmp_path / "scans").mkdir()
    got = dataset_commands([tmp_path / "synth", tmp_path / "broken", tmp_path / "scans"])
    assert got == {str(tmp_path / "synth"): "ngif synth --subject default"}
