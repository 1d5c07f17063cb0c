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


def _tiny_args(tiny_data, tmp_path, out):
    """``ngif train`` on the tiny data into ``out``: two steps a stage, sequence "b" held out, --json."""
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    return ["train", "--data", str(tiny_data), "--out", str(out), "--config", str(cfg), "--json",
            "--set", "stages.0.steps=2", "--set", "stages.1.steps=2", "--set", "stages.2.steps=2",
            "--set", "stages.3.steps=2", "--set", "validation.sequences=[\"b\"]"]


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


def test_a_fresh_run_sets_the_previous_runs_checkpoint_and_log_aside(tiny_data, tmp_path, capsys):
    """A fresh run over another run's work folder removed its log and kept its checkpoint: a
    --resume after the fresh run was stopped continued the other run under a log with its steps
    missing. Both are set aside together now, and the resume continues the fresh run."""
    from training.train.loop import PREVIOUS_CHECKPOINT, PREVIOUS_LOG
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "p.ngif"
    work = tmp_path / "p.train"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", str(cfg), "--json",
            "--set", "stages.0.steps=2", "--set", "stages.1.steps=2", "--set", "stages.2.steps=2",
            "--set", "stages.3.steps=2", "--set", "validation.sequences=[\"b\"]"]
    assert main(args) == 0
    first = (work / "log.jsonl").read_text()
    first_ckpt = (work / "checkpoint.safetensors").read_bytes()
    # a fresh run with another seed, stopped after 3 steps (its checkpoint at step 2)
    from training.train import loop
    real_run = loop.Trainer.run
    loop.Trainer.run = lambda self, progress=True, resume=False, stop_after=None: real_run(self, progress, resume, 3)
    try:
        assert main(args + ["--set", "seed=5"]) == 2  # the profile exists: refused
        assert "p.ngif exists (--resume to continue the run that made it, --force" in capsys.readouterr().err
        assert main(args + ["--set", "seed=5", "--force"]) in (0, 2)
    finally:
        loop.Trainer.run = real_run
    capsys.readouterr()
    assert (work / PREVIOUS_LOG).read_text() == first
    assert (work / PREVIOUS_CHECKPOINT).read_bytes() == first_ckpt
    from training.train.loop import read_checkpoint_meta
    before = float(read_checkpoint_meta(work / "checkpoint.safetensors")["seconds"])  # the stopped piece's
    assert main(args + ["--set", "seed=5", "--resume"]) == 0
    s = json.loads(capsys.readouterr().out)
    rows = [json.loads(x) for x in (work / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 9)) and s["steps_this_run"] == 6  # from step 2 on
    # the profile's training time is the run's over both pieces, not the resumed piece's alone
    t = load_profile(out).meta["training"]
    assert t["seconds"] == s["seconds"] and abs(t["seconds"] - (before + s["seconds_this_run"])) <= 0.11


def test_resume_alone_continues_the_run_with_its_own_settings(tiny_data, tmp_path, capsys, monkeypatch):
    """A run made with --config and several --set, stopped: ``--resume`` without them was refused,
    listing six of the --set it needed and "1 more fields differ" (a new user's finding). It takes
    the checkpoint's settings now and continues the same run."""
    from training.train import loop
    out = tmp_path / "p.ngif"
    args = _tiny_args(tiny_data, tmp_path, out)
    real_run = loop.Trainer.run
    monkeypatch.setattr(loop.Trainer, "run", lambda self, progress=True, resume=False, stop_after=None:
                        real_run(self, progress, resume, 3))
    assert main(args) in (0, 2)  # stopped after 3 steps (its checkpoint at step 2)
    monkeypatch.setattr(loop.Trainer, "run", real_run)
    capsys.readouterr()
    assert main(["train", "--data", str(tiny_data), "--out", str(out), "--json", "--resume"]) == 0
    cap = capsys.readouterr()
    s = json.loads(cap.out)
    assert "the run's own settings" in cap.err and s["steps"] == 8 and s["steps_this_run"] == 6
    train = load_profile(out).meta["train"]
    assert train["model"]["sdf_net"]["width"] == 16 and [st["steps"] for st in train["stages"]] == [2, 2, 2, 2]
    assert train["validation"]["sequences"] == ["b"]
    # a --set over them must keep the run's schedule (another seed is another loss curve), and says so
    assert main(["train", "--data", str(tiny_data), "--out", str(out), "--resume", "--set", "seed=4"]) == 2
    assert "--resume without --config and these --set takes it from the checkpoint (or --set seed=0)" in \
        capsys.readouterr().err


def test_resume_takes_this_machines_settings_and_leaves_out_fields_it_does_not_know(tiny_data, tmp_path, capsys,
                                                                                     monkeypatch):
    """A checkpoint of a GPU run (device "cuda", 32 threads), or of a version with a setting this one
    has not: --resume alone took the device and refused on a CPU, and an unknown field made it fall
    back to today's defaults, then refused them. The machine's settings are this run's, an unknown
    field is left out and named, and a --set (device, threads) goes over the run's own settings."""
    from safetensors.torch import load_file, save_file
    from training.train import loop
    from training.train.loop import read_checkpoint_meta
    out = tmp_path / "p.ngif"
    args = _tiny_args(tiny_data, tmp_path, out)
    real_run = loop.Trainer.run
    monkeypatch.setattr(loop.Trainer, "run", lambda self, progress=True, resume=False, stop_after=None:
                        real_run(self, progress, resume, 3))
    assert main(args) in (0, 2)
    monkeypatch.setattr(loop.Trainer, "run", real_run)
    ckpt = tmp_path / "p.train" / "checkpoint.safetensors"
    meta = read_checkpoint_meta(ckpt)
    config = json.loads(meta["config"])
    config.update(device="cuda", threads=32, cache_workers=16, old_field=1)
    save_file(load_file(ckpt), ckpt, metadata={**meta, "config": json.dumps(config)})
    capsys.readouterr()
    base = ["train", "--data", str(tiny_data), "--out", str(out), "--json", "--resume"]
    assert main(base + ["--set", "threads=1"]) == 0
    cap = capsys.readouterr()
    assert "left out, unknown to this version: old_field" in cap.err and "with the --set given" in cap.err, cap.err
    s = json.loads(cap.out)
    assert s["device"] == "cpu" and s["steps"] == 8 and s["steps_this_run"] == 6
    assert load_profile(out).meta["train"]["threads"] == 1


def test_resume_without_the_runs_checkpoint_keeps_the_profile_and_refusals_leave_no_work_folder(
        tiny_data, tmp_path, capsys):
    """``--resume`` over a profile whose work folder was elsewhere (a forgotten --work) or removed
    trained afresh, with whatever settings were typed, and replaced the profile; and a run refused
    for its device or its samples left an empty PROFILE.train/ (and the --out folder) behind (a
    review's findings). The first is refused, naming --work and --force; the second leaves nothing."""
    out = tmp_path / "p.ngif"
    args = _tiny_args(tiny_data, tmp_path, out)
    assert main(args + ["--work", str(tmp_path / "elsewhere")]) == 0
    capsys.readouterr()
    made = out.read_bytes()
    assert main(args + ["--resume", "--set", "seed=5"]) == 2
    err = capsys.readouterr().err
    assert "--resume: " in err and "holds no checkpoint" in err and "--work" in err and "--force" in err, err
    assert out.read_bytes() == made and not (tmp_path / "p.train").exists()
    (tmp_path / "elsewhere" / ".checkpoint.safetensors.x1.part").write_bytes(b"")  # a kill during a write
    assert main(args + ["--resume", "--work", str(tmp_path / "elsewhere")]) == 0  # the run's own: exports only
    assert not list((tmp_path / "elsewhere").glob("*.part"))
    s = json.loads(capsys.readouterr().out)
    assert s["steps_this_run"] == 0 and s["points_per_second"] > 0  # the run's, not 0 for an export alone
    # refused before training: nothing made under a new --out folder
    new = tmp_path / "new" / "q.ngif"
    import torch
    if not torch.cuda.is_available():
        assert main(args[:3] + ["--out", str(new)] + args[5:] + ["--set", "device=cuda"]) == 2
        assert "device: cuda asked for" in capsys.readouterr().err
        assert not (tmp_path / "new").exists()
    (tmp_path / "afile").write_text("x")
    assert main(args[:3] + ["--out", str(new)] + args[5:] + ["--cache", str(tmp_path / "afile" / "cache")]) == 2
    capsys.readouterr()
    assert not (tmp_path / "new").exists()


def test_a_damaged_cache_file_is_sampled_again(tiny_data, tmp_path, capsys):
    """A byte flipped inside a cached array (the freshness check reads only the file's key) stopped
    every later run with "unreadable array"; the file is sampled again now, and the run goes on."""
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    cache = tmp_path / "cache"
    args = ["train", "--data", str(tiny_data), "--config", str(cfg), "--cache", str(cache), "--json",
            "--set", "stages.0.steps=1", "--set", "stages.1.steps=1", "--set", "stages.2.steps=1",
            "--set", "stages.3.steps=1", "--set", "validation.sequences=[\"b\"]"]
    assert main(args + ["--out", str(tmp_path / "a.ngif")]) == 0
    capsys.readouterr()
    f = sorted(cache.rglob("*.npz"))[2]
    good = f.read_bytes()
    raw = bytearray(good)
    raw[len(raw) // 2] ^= 0xFF  # inside an array member, past the key
    f.write_bytes(bytes(raw))
    assert main(args + ["--out", str(tmp_path / "b.ngif")]) == 0
    out, err = capsys.readouterr()
    assert f"{f}: damaged" in err and "sampling it again" in err and json.loads(out)["cache_computed"] == 1
    assert f.read_bytes() == good  # the same samples as before (seeded)


def test_a_checkpoint_changed_on_disk_is_refused(tiny_data, tmp_path, capsys):
    """One byte flipped in a checkpoint's tensors loaded silently (safetensors keeps no checksum):
    the SHA-256 written in its metadata refuses it, for --resume and for ngif export."""
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "p.ngif"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", str(cfg),
            *[x for k in range(4) for x in ("--set", f"stages.{k}.steps=2")]]
    assert main(args) == 0
    ck = tmp_path / "p.train" / "checkpoint.safetensors"
    raw = bytearray(ck.read_bytes())
    raw[-3] ^= 0x10  # in the last tensor's bytes, past the header
    ck.write_bytes(bytes(raw))
    capsys.readouterr()
    assert main(args + ["--resume"]) == 2
    assert "checkpoint.safetensors: damaged" in capsys.readouterr().err
    assert main(["export", "--run", str(tmp_path / "p.train"), "--like", str(out), "--out", str(tmp_path / "x.ngif")]) == 2
    assert "damaged" in capsys.readouterr().err and not (tmp_path / "x.ngif").exists()


def test_resuming_with_another_model_names_the_fields_and_keeps_the_run(tiny_data, tmp_path, capsys, monkeypatch):
    """A run trained without the whole pose, resumed with today's default: refused before the
    folder's config.json is touched, naming the field and the --set that resumes it; the folder
    still exports (``ngif export`` takes the model from the checkpoint)."""
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "p.ngif"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", str(cfg),
            *[x for k in range(4) for x in ("--set", f"stages.{k}.steps=2")]]
    assert main(args + ["--set", "model.full_pose=false"]) == 0
    capsys.readouterr()
    saved = (tmp_path / "p.train" / "config.json").read_text()
    assert main(args + ["--resume"]) == 2
    err = capsys.readouterr().err
    assert "model.full_pose: checkpoint false, this run true" in err and "--set model.full_pose=false" in err
    assert (tmp_path / "p.train" / "config.json").read_text() == saved
    assert main(["export", "--run", str(tmp_path / "p.train"), "--like", str(out), "--out", str(tmp_path / "again.ngif")]) == 0
    again = load_profile(tmp_path / "again.ngif")
    assert again.meta["model"]["full_pose"] is False
    # the same graphs as training wrote: the profile keeps the bone radii exactly (rounded to 0.1 mm, a
    # Constant of the SDF graph differed by up to 4.7e-5 m)
    assert again.graphs["sdf"] == load_profile(out).graphs["sdf"]
    # --like takes the profile this run made: another's metadata (its poses, figures) is refused
    assert main(["export", "--run", str(tmp_path / "p.train"), "--like", "default", "--out", str(tmp_path / "x.ngif")]) == 2
    assert "--like takes the profile this run made" in capsys.readouterr().err and not (tmp_path / "x.ngif").exists()
    # ... also one of the same networks from another run (another seed), or made at another step
    other = tmp_path / "other.ngif"
    assert main(["train", "--data", str(tiny_data), "--out", str(other), "--config", str(cfg), "--set", "seed=3",
                 "--set", "model.full_pose=false", *[x for k in range(4) for x in ("--set", f"stages.{k}.steps=2")]]) == 0
    capsys.readouterr()
    # refused on the checkpoint's header, before its networks are read
    from training.export import profile as export_profile

    def unread(*a, **k):
        raise AssertionError("the run's networks were loaded before its header was checked")
    monkeypatch.setattr(export_profile, "load_run_model", unread)
    assert main(["export", "--run", str(tmp_path / "p.train"), "--like", str(other), "--out", str(tmp_path / "y.ngif")]) == 2
    assert "its seed is 3, the run" in capsys.readouterr().err and not (tmp_path / "y.ngif").exists()


def test_a_failed_export_keeps_the_training_and_says_how_to_export(tiny_data, tmp_path, capsys, monkeypatch):
    from training.export import profile as export_profile
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "p.ngif"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", str(cfg),
            *[x for k in range(4) for x in ("--set", f"stages.{k}.steps=2")]]

    def broken(*a, **k):
        raise export_profile.ExportError("normal graph: onnxruntime differs from torch by 0.1 (> 0.0001)")
    monkeypatch.setattr("training.train.run.export_profile", broken)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "p.ngif: not written: normal graph" in err and "--resume" in err and "Traceback" not in err
    assert not out.exists() and (tmp_path / "p.train" / "checkpoint.safetensors").exists()
    monkeypatch.undo()
    assert main(args + ["--resume", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["steps_this_run"] == 0 and out.exists()


def test_config_errors_name_the_field(tiny_data, tmp_path, capsys):
    out = str(tmp_path / "p.ngif")
    assert main(["train", "--data", str(tiny_data), "--out", out, "--set", "model.sdf_net.widht=3"]) == 2
    assert "--set model.sdf_net.widht: no field 'widht'" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"batch": {"frames": "many"}}))
    assert main(["train", "--data", str(tiny_data), "--out", out, "--config", str(bad)]) == 2
    assert "bad.json: batch.frames: expected an integer" in capsys.readouterr().err
    assert main(["train", "--data", str(tiny_data), "--out", out, "--set",
                 "validation.sequences=[\"nope\"]", "--config", str(tmp_path / "missing.json")]) == 2
    assert "missing.json: cannot read" in capsys.readouterr().err


def test_a_refused_run_leaves_no_work_folder(tmp_path, capsys):
    """A dataset that cannot be trained on is refused before PROFILE.train/ is made (it was left
    holding a config.json)."""
    (tmp_path / "empty").mkdir()
    out = tmp_path / "p.ngif"
    for data in (tmp_path / "empty", tmp_path / "missing"):
        assert main(["train", "--data", str(data), "--out", str(out)]) == 2
        assert str(data) in capsys.readouterr().err
    (tmp_path / "cachefile").write_text("x")
    assert main(["train", "--data", str(tmp_path / "empty"), "--out", str(out), "--cache", str(tmp_path / "cachefile")]) == 2
    assert "--cache " + str(tmp_path / "cachefile") + ": a file, not a folder" in capsys.readouterr().err
    (tmp_path / "cachefile").unlink()
    assert main(["train", "--data", str(tmp_path / "empty"), "--out", "/proc/p.ngif"]) == 2  # before any sampling
    assert "/proc/p.ngif: cannot write in /proc" in capsys.readouterr().err
    # folders that --out names but that do not exist yet are made only once the data is trainable
    assert main(["train", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "new" / "dir" / "p.ngif")]) == 2
    assert "empty" in capsys.readouterr().err
    # a model setting the networks refuse, before the data is even opened
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(out),
                 "--set", "model.theta_encoding=quaternion"]) == 2
    assert "model.theta_encoding: expected one of axis_angle, rotation_matrix, got 'quaternion'" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


@pytest.mark.parametrize("setting,message", [
    ("checkpoint_every=0", "checkpoint_every: expected an integer 1 or more, got 0"),
    ("threads=-3", "threads: expected an integer from 0 to 4096, got -3"),
    ("stages.0.lr=NaN", "stages.0 (skinning): lr and lr_end must be finite"),
    ("seed=-1", "seed: expected an integer from 0 to 4294967295, got -1"),
    ("sampling.surface=0", "sampling.surface: expected an integer from 1 to 10000000, got 0"),
    ("model.sdf_net.depth=0", "model.sdf_net: width must be 1 to 16384 and depth 1 to 64"),
    ("batch.frames=0", "batch.frames: expected an integer from 1 to 4096, got 0"),
    ("precision=fp64", "precision: expected fp32, bf16 or auto, got 'fp64'"),
    ("stages.0.steps=-5", "stages.0 (skinning).steps: expected an integer from 0 to 100000000, got -5"),
    # sizes that failed as tracebacks from torch or numpy (at the first step, or in the sampling)
    ("batch.frames=1000000000000", "batch.frames: expected an integer from 1 to 4096"),
    ("batch.surface=1000000000000", "batch.surface: expected an integer from 0 to 1000000"),
    ("batch.near=[1000000000000,1]", "batch.near.0: expected an integer from 0 to 1000000"),
    ("model.sdf_net.width=1000000000", "model.sdf_net: width must be 1 to 16384"),
    ("sampling.uniform=1000000000000", "sampling.uniform: expected an integer from 0 to 10000000"),
    ("sampling.box_padding=1e300", "box_padding 0 or more, both at most 10 metres"),
    # no step at all: an untrained profile, said to be "resumed to export only"
    ("stages=[]", "stages: no step to train"),
    ("batch.near=[1]", "batch.near / batch.near_weights: one per sampling sigma (2), got 1 and 2"),
])
def test_every_setting_is_refused_before_the_data_is_opened(tmp_path, capsys, setting, message):
    """These failed after the sample cache was built (minutes on real data, leaving a work folder)
    or as tracebacks deep in torch (a division by zero, an optimiser refusing NaN); batch.frames=0
    trained 80 steps of loss 0 and wrote a profile."""
    out = tmp_path / "p.ngif"
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(out), "--set", setting]) == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_a_config_files_stage_list_merges_into_the_default_stages(tmp_path):
    """{"stages": [{"steps": 20}, ...]} made four bare stages (training f_CSDF alone, every loss
    weight 0), where --set stages.0.steps=20 kept each stage's networks and losses."""
    from training.config import load_config
    from training.train.config import PRESETS, TrainConfig
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"stages": [{"steps": 20}, {"steps": 21, "loss": {"sdf": 2.0}}, {}, {"lr": 1e-4}]}))
    got = load_config(TrainConfig, f, presets=PRESETS)
    want = load_config(TrainConfig, None, ["stages.0.steps=20", "stages.1.steps=21", "stages.1.loss.sdf=2.0",
                                           "stages.3.lr=1e-4"])
    assert got == want and got.stages[0].train == ("weights",) and got.stages[1].loss.weights_body == 0.02


def test_a_profile_records_the_commands_that_made_its_data(tmp_path):
    from training.train.run import dataset_commands
    (tmp_path / "synth").mkdir()
    (tmp_path / "synth" / "subject.json").write_text(json.dumps({"command": "ngif synth --subject default"}))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "subject.json").write_text("{not json")
    (tmp_path / "scans").mkdir()
    got = dataset_commands([tmp_path / "synth", tmp_path / "broken", tmp_path / "scans"])
    assert got == {str(tmp_path / "synth"): "ngif synth --subject default"}


def test_cache_shards_split_the_sampling_and_resume(tiny_data, tmp_path, capsys):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    cache = tmp_path / "cache"
    base = ["train", "--data", str(tiny_data), "--config", str(cfg), "--cache", str(cache), "--json"]
    got = []
    for k in (0, 1, 2):
        assert main(base + ["--shard", f"{k}/3"]) == 0
        got.append(json.loads(capsys.readouterr().out))
    assert [g["scans"] for g in got] == [2, 2, 2] and [g["computed"] for g in got] == [2, 2, 2]
    assert main(base + ["--shard", "1/3"]) == 0  # a shard run again (resumed): nothing to do
    assert json.loads(capsys.readouterr().out) == {"shard": "1/3", "scans": 2, "computed": 0, "fresh": 2}
    # then training finds every scan sampled
    out = tmp_path / "p.ngif"
    steps = [x for k in range(4) for x in ("--set", f"stages.{k}.steps=1")]
    assert main(base + ["--out", str(out), *steps]) == 0
    assert json.loads(capsys.readouterr().out)["cache_computed"] == 0
    for bad in ("3/3", "x", "1/0"):
        assert main(base + ["--shard", bad]) == 2
        assert "ngif train: error: --shard" in capsys.readouterr().err


def test_ngif_train_under_torchrun_two_processes(tiny_data, tmp_path):
    """The real command under torchrun: both processes sample the cache (their shards), train their
    shards of the scans, and rank 0 alone writes the log, the checkpoint and the profile."""
    import os
    import subprocess
    import sys
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "p.ngif"
    steps = [x for k in range(4) for x in ("--set", f"stages.{k}.steps=2")]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "app.cli",
           "train", "--data", str(tiny_data), "--out", str(out), "--config", str(cfg), "--cache", str(tmp_path / "c"),
           *steps, "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env={**os.environ, "OMP_NUM_THREADS": "1"})
    said = [ln for ln in r.stderr.splitlines() if "error:" in ln]  # a rank's one-line error, before the tracebacks
    assert r.returncode == 0, "\n".join(said) + "\n" + r.stderr[-2000:]
    s = json.loads(r.stdout[r.stdout.index("{"):])
    assert s["processes"] == 2 and s["steps"] == 8
    assert load_profile(out).meta["training"]["steps"] == 8
    rows = [json.loads(x) for x in (tmp_path / "p.train" / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in rows] == list(range(1, 9))  # one log, from rank 0


@pytest.fixture(scope="module")
def two_shapes(tmp_path_factory, default_body):
    """Two subjects (bare bodies of different shapes), two short sequences each."""
    from training.data.meshio import save_mesh
    root = tmp_path_factory.mktemp("shapes")
    (root / "scans").mkdir()
    rng = np.random.default_rng(9)
    shapes = {"tall": np.r_[2.0, np.zeros(9)], "broad": np.r_[0.0, -2.0, np.zeros(8)]}
    k = 0
    for name, betas in shapes.items():
        for seq in ("x", "y"):
            for frame in range(2):
                pose = rng.normal(scale=0.15, size=72)
                v = pose_body(default_body, pose, betas).vertices[0]
                save_mesh(root / "scans" / f"{k:06d}.ply", v, default_body.faces)
                np.savez(root / "scans" / f"{k:06d}.npz", pose=pose, trans=np.zeros(3), betas=betas,
                         sequence=np.str_(f"{name}-{seq}"), frame=np.int64(frame))
                k += 1
    return root, shapes


def test_multi_subject_training_and_its_profile(two_shapes, tmp_path, capsys):
    """Scans of several body shapes: refused by a single-subject model, trained by --config
    multi-subject into a profile that takes betas at run time."""
    root, shapes = two_shapes
    small = ["--set", "model.weights_net.width=16", "--set", "model.deform_net.width=16",
             "--set", "model.sdf_net.width=16", "--set", "model.normal_net.width=16",
             "--set", "model.shape_net.width=16", "--set", "batch.frames=2", "--set", "batch.surface=16",
             "--set", "batch.near=[16,16]", "--set", "batch.body=16", "--set", "sampling.surface=300",
             "--set", "sampling.per_sigma=300", "--set", "validation.points=64", "--set", "validation.every=2",
             "--set", "cache_workers=1", "--set", "precision=fp32",
             "--set", "validation.sequences=[\"broad-y\"]"]
    steps = [x for k in range(4) for x in ("--set", f"stages.{k}.steps=2")]
    out = tmp_path / "multi.ngif"
    base = ["train", "--data", str(root), "--cache", str(tmp_path / "c"), "--out", str(out), *small, *steps, "--json"]
    assert main(base) == 2  # a single-subject model: the betas differ
    assert "multi-subject" in capsys.readouterr().err
    assert main(base + ["--config", "multi-subject"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["steps"] == 8
    prof = load_profile(out)
    assert prof.takes_betas and "betas" in prof.inputs["sdf"] and prof.betas.shape == (10,)
    np.testing.assert_allclose(prof.betas, np.mean(list(shapes.values()), axis=0))
    from runtime.field import SubjectField
    fld = SubjectField(prof)
    p = np.random.default_rng(0).normal(scale=0.3, size=(500, 3)) + [0, 0.9, 0]
    fld.set_frame(np.zeros(72), betas=shapes["tall"])
    a = fld.sdf(p)
    fld.set_frame(np.zeros(72), betas=shapes["broad"])
    assert np.abs(fld.sdf(p) - a).max() > 1e-4  # the body shape reaches the field
    assert not np.allclose(fld.frame.rest_joints, SubjectField(prof).set_frame(np.zeros(72)).rest_joints)


def test_set_takes_a_comma_list_for_a_list_field():
    from training.config import load_config
    from training.train.config import TrainConfig
    cfg = load_config(TrainConfig, None, ["validation.sequences=a/random_003, b/walk"])
    assert cfg.validation.sequences == ("a/random_003", "b/walk")
    assert load_config(TrainConfig, None, ['validation.sequences=["x,y"]']).validation.sequences == ("x,y",)
    assert load_config(TrainConfig, None, ["validation.sequences="]).validation.sequences == ()


def test_the_progress_estimate_takes_each_stage_at_its_own_speed():
    """The bar's time left: a stage's steps at that stage's mean step time, stages not started at the
    mean of those seen (tqdm's own estimate would put a slow stage's rate on a fast one's steps)."""
    from training.train.loop import _clock, remaining_seconds
    stages = [10, 20, 30]
    assert remaining_seconds(stages, 0, {}) == (0.0, 0.0)
    assert remaining_seconds(stages, 5, {0: [5.0, 5]}) == (55.0, 5.0)  # everything at 1 s a step
    # stage 1 at 3 s a step (15 left), stage 2 not started: at the mean of 1 and 3 s
    assert remaining_seconds(stages, 15, {0: [10.0, 10], 1: [15.0, 5]}) == (15 * 3 + 30 * 2, 45.0)
    assert remaining_seconds(stages, 60, {0: [10.0, 10], 1: [60.0, 20], 2: [30.0, 30]}) == (0.0, 0.0)
    assert (_clock(59.4), _clock(61), _clock(3725)) == ("00:59", "01:01", "1:02:05")


def test_resuming_with_another_seed_or_sampling_is_refused(tiny_data, tmp_path, capsys):
    """Another seed draws other batches, and other sampling settings other samples (rewriting the
    cache): neither continues the checkpoint's loss curve, and both were accepted."""
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "p.ngif"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", str(cfg),
            *[x for k in range(4) for x in ("--set", f"stages.{k}.steps=2")]]
    assert main(args) == 0
    capsys.readouterr()
    for setting, said in (("seed=5", "seed: checkpoint 0, this run 5"),
                          ("sampling.box_padding=0.3", "sampling.box_padding: checkpoint"),
                          ("weights_loss=l1", 'weights_loss: checkpoint "kl", this run "l1"'),
                          ("point_weights.kind=diffused", "point_weights.kind: checkpoint")):
        assert main(args + ["--resume", "--set", setting]) == 2
        err = capsys.readouterr().err
        assert said in err and "--set " + setting.split("=")[0] + "=" in err
    assert main(args + ["--resume"]) == 0


def test_setting_errors_name_the_setting_as_set_writes_it(tmp_path):
    """They read --set.model.sdf_net.width and cfg.json.model.sdf_net.width."""
    from training.config import ConfigError, load_config
    from training.train.config import TrainConfig
    with pytest.raises(ConfigError, match=r"^--set model.sdf_net.width: expected an integer, got 'abc'$"):
        load_config(TrainConfig, None, ["model.sdf_net.width=abc"])
    f = tmp_path / "cfg.json"
    f.write_text(json.dumps({"model": {"sdf_net": {"width": "wide"}}}))
    with pytest.raises(ConfigError, match=r"cfg.json: model.sdf_net.width: expected an integer, got 'wide'$"):
        load_config(TrainConfig, f)


def test_an_interrupted_run_says_what_it_keeps_and_how_to_go_on(tiny_data, tmp_path, capsys, monkeypatch):
    """Ctrl-C during training exited 130 saying nothing (a new user's finding): it names the checkpoint
    kept and the command that continues it, which does."""
    from training.train import loop
    out = tmp_path / "p.ngif"
    args = _tiny_args(tiny_data, tmp_path, out)
    real_step = loop.Trainer.train_step

    def step(self):
        if self.step == 3:
            raise KeyboardInterrupt
        return real_step(self)
    monkeypatch.setattr(loop.Trainer, "train_step", step)
    assert main(args) == 130
    err = capsys.readouterr().err
    assert f"interrupted; its checkpoint at step 2 is kept in {tmp_path / 'p.train'}" in err, err
    import shlex
    again = shlex.split(err.split("`")[1])  # as a shell reads it: validation.sequences=["b"] keeps its quotes
    assert again[:3] == ["ngif", "train", "--data"] and again[-1] == "--resume" and 'validation.sequences=["b"]' in again
    monkeypatch.setattr(loop.Trainer, "train_step", real_step)
    assert main(again[1:]) == 0 and json.loads(capsys.readouterr().out)["steps_this_run"] == 6
    # a --force run over that profile, stopped before its first checkpoint (the old one set aside):
    # the command that starts it again keeps --force (a --resume was refused: no checkpoint of its own)
    def stop_at_once(self):
        raise KeyboardInterrupt
    monkeypatch.setattr(loop.Trainer, "train_step", stop_at_once)
    assert main(args + ["--force"]) == 130
    err = capsys.readouterr().err
    assert "interrupted before its first checkpoint" in err, err
    again = shlex.split(err.split("`")[1])
    assert "--force" in again and "--resume" not in again
    monkeypatch.setattr(loop.Trainer, "train_step", real_step)
    assert main(again[1:]) == 0


def test_a_seeded_hold_out_leaves_every_data_folder_something_to_train_on():
    """A new user's walk, its own --data folder of one sequence, was drawn for validation beside two
    random sequences, so the profile never saw a walk. Over several folders the draw gives a folder
    it empties one of its sequences back (another folder's in its place); a draw that empties none,
    and one folder's own names with "/" in them (AMASS's CMU/01_01), are as they were, so the
    bundled profiles' held-out sequences are the same."""
    import numpy as np

    from training.train.data import split_sequences
    names = ["walk/cmu_12_01_walk", "rand/random_000", "rand/random_001"]
    changed = 0
    for seed in range(30):
        plain = split_sequences(names, (), 0.34, seed)
        train, val = split_sequences(names, (), 0.34, seed, folders=True)
        assert "walk/cmu_12_01_walk" in train and len(val) == 1 and val[0].startswith("rand/"), (seed, val)
        changed += plain[1] != val
    assert changed > 0  # the plain draw took the walk for some seeds
    many = ["walk/w"] + [f"a/r{i:02d}" for i in range(40)] + [f"b/r{i:02d}" for i in range(40)]
    for seed in range(30):
        plain = sorted(np.random.default_rng(seed).choice(sorted(many), size=8, replace=False).tolist())
        val = split_sequences(many, (), 0.1, seed, folders=True)[1]
        assert val == plain if "walk/w" not in plain else ("walk/w" not in val and len(val) == 8 and
                                                          set(val) - set(plain) <= {n for n in many if n != "walk/w"})
    # one folder whose sequence names hold "/": the plain draw, whatever "folders" the names suggest
    amass = ["CMU/01_01", "CMU/01_02", "CMU/01_03", "ACCAD/walk"]
    for seed in range(40):
        assert split_sequences(amass, (), 0.25, seed)[1] == \
            sorted(np.random.default_rng(seed).choice(sorted(amass), size=1, replace=False).tolist())
    # every folder of one sequence: nothing to swap with, as drawn; asked-for sequences as asked
    assert split_sequences(["a/x", "b/y"], (), 0.5, 0, folders=True)[1] == split_sequences(["a/x", "b/y"], (), 0.5, 0)[1]
    assert split_sequences(names, ("walk/cmu_12_01_walk",), 0.1, 0, folders=True)[1] == ["walk/cmu_12_01_walk"]
