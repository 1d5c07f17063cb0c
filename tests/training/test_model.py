"""The Neural-GIF networks: un-posing, which networks each stage trains, resume, ONNX export."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from runtime.body import pose_body
from training.model.config import MLPConfig, ModelConfig
from training.model.networks import NeuralGIF, inverse_3x3
from training.train.bench import standin_bank
from training.train.config import BatchConfig, TrainConfig, ValidationConfig
from training.train.data import frames_from_params
from training.train.loop import Trainer, TrainError, read_checkpoint, read_log

SMALL = ModelConfig(weights_net=MLPConfig(width=32, depth=2), deform_net=MLPConfig(width=32, depth=2),
                    sdf_net=MLPConfig(width=32, depth=3, skips=(1,)), normal_net=MLPConfig(width=32, depth=2))
SMALL_BATCH = BatchConfig(frames=4, surface=16, near=(32, 16), body=32)


def small_config(steps=(3, 3, 3, 3), **kw) -> TrainConfig:
    base = TrainConfig(model=SMALL, batch=SMALL_BATCH, validation=ValidationConfig(every=0), checkpoint_every=4,
                       precision="fp32")
    stages = tuple(replace(s, steps=n) for s, n in zip(base.stages, steps))
    return replace(base, stages=stages, **kw)


@pytest.fixture(scope="module")
def bank(default_body):
    return standin_bank(default_body, scans=6, points=256)


def test_inverse_3x3_matches_numpy(rng):
    m = rng.normal(size=(50, 3, 3))
    np.testing.assert_allclose(inverse_3x3(torch.as_tensor(m)).numpy(), np.linalg.inv(m), rtol=1e-6, atol=1e-8)


def test_unposing_inverts_posing_with_the_bodys_own_weights(default_body, rng):
    """p_bar = (sum_i w_i B_i)^-1 p gives back the rest-pose vertex when w are the body's weights."""
    poses = rng.normal(scale=0.4, size=(3, 72))
    trans = rng.normal(scale=0.5, size=(3, 3))
    betas = np.zeros((3, default_body.num_betas))
    betas[:, :3] = rng.normal(size=(3, 3))
    pb = pose_body(default_body, poses, betas, trans)
    frames = frames_from_params(default_body, poses, betas, trans)
    model = NeuralGIF(SMALL)
    w = torch.as_tensor(default_body.weights, dtype=torch.float32)[None].expand(3, -1, -1).contiguous()
    p_bar, _ = model.unpose(torch.as_tensor(pb.vertices, dtype=torch.float32), w, frames)
    err = np.abs(p_bar.numpy() - pb.shaped_vertices).max()
    assert err < 2e-5, f"un-posing is off by {err * 1000:.4f} mm"


@pytest.fixture(scope="module")
def shaped_bank(default_body):
    return standin_bank(default_body, scans=6, points=1024, shapes=True)


@pytest.mark.parametrize("multi", [False, True, "residual", "modulated"],
                         ids=["one subject", "multi-subject", "residual f_w", "pose modulation"])
@pytest.mark.parametrize("stage", range(4))
def test_each_stage_trains_exactly_its_networks(bank, shaped_bank, stage, multi, tmp_path):
    """Every network's weights change in the stages that train it and in no other; with several
    subjects f_def-beta too (the official code's optimiser never owned its parameters)."""
    from training.train.config import multi_subject
    if multi == "residual":
        cfg, multi = small_config(model=replace(SMALL, skinning="residual")), False
    elif multi == "modulated":
        cfg, multi = small_config(model=replace(SMALL, pose_modulation=True)), False
    else:
        cfg = multi_subject(small_config()) if multi else small_config()
    if multi:
        bank = shaped_bank
        assert "shape" in cfg.stages[1].train and "shape" in cfg.stages[2].train
    tr = Trainer(cfg, bank, None, tmp_path)
    st = cfg.stages[stage]
    tr._begin_stage(stage, st)
    nets = tr.model.networks()
    owned = {id(p) for g in tr.optimizer.param_groups for p in g["params"]}
    before = {n: [p.detach().clone() for p in net.parameters()] for n, net in nets.items()}
    terms = tr.losses(st, tr.train_bank.sample(cfg.batch, tr.gen))
    tr.total(st, terms).backward()
    for name, net in nets.items():
        grads = [p.grad for p in net.parameters()]
        if name in st.train:
            assert all(id(p) in owned for p in net.parameters()), f"{st.name}: the optimiser does not own {name}"
            assert any(g is not None and g.abs().sum() > 0 for g in grads), f"{st.name}: no gradient reaches {name}"
        else:
            assert not any(id(p) in owned for p in net.parameters()), f"{st.name}: the optimiser owns frozen {name}"
            assert all(g is None for g in grads), f"{st.name}: a gradient reaches frozen {name}"
    tr.optimizer.step()
    for name, net in nets.items():
        changed = any(not torch.equal(a, p) for a, p in zip(before[name], net.parameters()))
        assert changed == (name in st.train), f"{st.name}: {name} {'did not change' if not changed else 'changed'}"


@pytest.mark.parametrize("held", [False, True], ids=["one parameter group", "f_w held in stage ii"])
def test_a_resumed_run_continues_the_same_loss_curve(bank, tmp_path, held):
    cfg = small_config(steps=(4, 4, 4, 4))
    if held:  # two parameter groups, killed after f_w's release at step 6 with its own learning rate
        cfg = replace(cfg, stages=tuple(replace(s, hold=("weights",), hold_steps=2, hold_lr=0.3) if k == 1 else s
                                        for k, s in enumerate(cfg.stages)), checkpoint_every=7)
    straight = Trainer(cfg, bank, None, tmp_path / "a")
    straight.run(progress=False)
    killed = Trainer(cfg, bank, None, tmp_path / "b")
    stop = 8 if held else 10  # the last checkpoint is at step 7 (in stage ii) / 8
    killed.run(progress=False, stop_after=stop)
    assert killed.step == stop
    resumed = Trainer(cfg, bank, None, tmp_path / "b")
    resumed.run(progress=False, resume=True)
    a, b = read_log(tmp_path / "a" / "log.jsonl"), read_log(tmp_path / "b" / "log.jsonl")
    assert [r["step"] for r in b] == list(range(1, 17)), "the resumed log is not one curve"
    np.testing.assert_allclose([r["loss"] for r in b], [r["loss"] for r in a], rtol=1e-6)
    for x, y in zip(straight.model.state_dict().values(), resumed.model.state_dict().values()):
        torch.testing.assert_close(x, y)


def test_a_checkpoint_resumes_only_on_the_schedule_it_was_trained_with(bank, tmp_path):
    """A run stopped under one schedule (a checkpoint made before the defaults changed) and resumed
    with another batch or stage length would not continue its loss curve: refused, naming the
    fields and the --set of the checkpoint's values; fields the checkpoint predates are not compared."""
    import json
    from safetensors.torch import save_file
    cfg = small_config(steps=(2, 4, 4, 2))
    Trainer(cfg, bank, None, tmp_path).run(progress=False, stop_after=4)
    other = replace(cfg, batch=replace(cfg.batch, frames=2),
                    stages=tuple(replace(s, steps=8) if k == 2 else s for k, s in enumerate(cfg.stages)))
    with pytest.raises(TrainError, match=r"schedule differs.*batch.frames: checkpoint 4, this run 2.*"
                                         r"--set batch.frames=4 --set stages.2.steps=4"):
        Trainer(other, bank, None, tmp_path).run(progress=False, resume=True)
    fewer = replace(cfg, stages=cfg.stages[:3])
    with pytest.raises(TrainError, match="trained with 4 stages, this run has 3"):
        Trainer(fewer, bank, None, tmp_path).run(progress=False, resume=True)
    # a checkpoint from before batch.uniform_weight existed: not compared, the run resumes
    ck = tmp_path / "checkpoint.safetensors"
    meta, tensors = read_checkpoint(ck)
    saved = json.loads(meta["config"])
    del saved["batch"]["uniform_weight"]
    meta["config"] = json.dumps(saved)
    save_file(tensors, str(ck), metadata=meta)
    # ... but one from before StageConfig.hold held nothing: resumed with a hold, it is refused
    # (the held networks would take another parameter group's Adam moments)
    for st in saved["stages"]:
        for k in ("hold", "hold_steps", "hold_lr"):
            del st[k]
    meta["config"] = json.dumps(saved)
    save_file(tensors, str(ck), metadata=meta)
    held = replace(cfg, stages=tuple(replace(s, hold=("weights",), hold_steps=1) if k == 1 else s
                                     for k, s in enumerate(cfg.stages)))
    with pytest.raises(TrainError, match=r"stages.1.hold: checkpoint \[\], this run \[\"weights\"\]"):
        Trainer(held, bank, None, tmp_path).run(progress=False, resume=True)
    resumed = Trainer(replace(cfg, batch=replace(cfg.batch, uniform_weight=0.25)), bank, None, tmp_path)
    resumed.run(progress=False, resume=True)
    assert resumed.step == 12


PREDATED = ("full_pose", "theta_encoding")
"""Model fields that run folders written before them lack (all of them: the oldest folders)."""


def test_a_run_saved_before_full_pose_existed_loads_and_resumes_as_trained(bank, tmp_path, default_body):
    """Run folders written before ``model.full_pose`` (its default now True) and
    ``model.theta_encoding`` have no such fields: they were trained without theta and must load,
    export and resume that way."""
    import json
    from safetensors.torch import save_file
    from training.config import to_dict
    from training.export.profile import load_run_model
    cfg = small_config(steps=(2, 2, 2, 2), model=replace(SMALL, full_pose=False))
    work = tmp_path / "old"
    Trainer(cfg, bank, None, work).run(progress=False, stop_after=4)
    old = to_dict(cfg)
    for k in PREDATED:  # what such a folder holds
        del old["model"][k]
    (work / "config.json").write_text(json.dumps(old))
    ck = work / "checkpoint.safetensors"
    meta, tensors = read_checkpoint(ck)
    saved = json.loads(meta["config"])
    for k in PREDATED:
        del saved["model"][k]
    meta["config"] = json.dumps(saved)
    save_file(tensors, str(ck), metadata=meta)
    model = load_run_model(work)
    assert model.cfg.full_pose is False
    from training.export.profile import body_arrays, export_graph
    _, _, worst = export_graph(model, "sdf", body_arrays(default_body, None)["rest_joints"], check_points=512)
    assert worst < 1e-4
    (work / "config.json").write_text(json.dumps(to_dict(small_config())))  # a later command's settings
    assert load_run_model(work).cfg.full_pose is False  # the model comes from the checkpoint
    resumed = Trainer(cfg, bank, None, work)
    resumed.run(progress=False, resume=True)
    assert resumed.step == 8
    with pytest.raises(TrainError, match="model configuration differs"):  # today's default is not that run
        Trainer(small_config(steps=(2, 2, 2, 2)), bank, None, work).run(progress=False, resume=True)


def test_auto_precision_is_bf16_only_where_the_cpu_has_bf16_matrix_instructions(monkeypatch, tmp_path):
    from training.train import loop
    cpus = {"amd": ("fpu sse avx2 avx512f avx512_bf16 avx512_vnni", "avx512_bf16", torch.bfloat16),
            "intel": ("fpu avx512f avx512_bf16 amx_bf16 amx_tile", "amx_bf16", torch.bfloat16),
            "plain": ("fpu sse avx2 fma", None, None),
            # a flag's name elsewhere than on the flags line is not the CPU's
            "other": ("fpu avx2\nmodel name\t: not amx_bf16 nor avx512_bf16", None, None)}
    cpu = torch.device("cpu")
    for name, (flags, units, auto) in cpus.items():
        info = tmp_path / name
        info.write_text(f"processor\t: 0\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t\t: {flags}\n")
        monkeypatch.setattr(loop, "CPUINFO", info)
        assert loop.cpu_bf16_units() == units, name
        assert loop.pick_precision("auto", cpu) is auto, name
        assert loop.pick_precision("fp32", cpu) is None and loop.pick_precision("bf16", cpu) is torch.bfloat16
    monkeypatch.setattr(loop, "CPUINFO", tmp_path / "missing")  # not Linux: float32
    assert loop.cpu_bf16_units() is None and loop.pick_precision("auto", cpu) is None
    with pytest.raises(TrainError, match="precision: expected fp32, bf16 or auto, got 'fp16'"):
        loop.pick_precision("fp16", cpu)


def test_same_seed_same_run(bank, tmp_path):
    cfg = small_config(steps=(2, 2, 2, 2))
    runs = []
    for d in ("x", "y"):
        Trainer(cfg, bank, None, tmp_path / d).run(progress=False)
        runs.append([r["loss"] for r in read_log(tmp_path / d / "log.jsonl")])
    assert runs[0] == runs[1]


def test_nearest_body_ablation_has_no_f_w_and_trains(bank, tmp_path):
    from training.train.config import LossWeights, StageConfig
    cfg = replace(small_config(), model=replace(SMALL, skinning="nearest_body", displacement=False),
                  stages=(StageConfig("sdf", 3, ("sdf",), loss=LossWeights(sdf=1.0)),))
    tr = Trainer(cfg, bank, None, tmp_path)
    assert "weights" not in tr.model.networks() and "deform" not in tr.model.networks()
    tr.run(progress=False)
    bad = replace(cfg, stages=(StageConfig("skinning", 3, ("weights",), loss=LossWeights(weights_body=1.0)),))
    from training.train.loop import TrainError
    with pytest.raises(TrainError, match=r"stages.0 \(skinning\).train: this model has no 'weights' network"):
        Trainer(bad, bank, None, tmp_path / "bad")


@pytest.mark.parametrize("skinning,displacement", [("learned", True), ("learned", False),
                                                    ("nearest_body", True), ("nearest_body", False),
                                                    ("residual", True), ("residual", False), ("modulated", True)])
def test_onnx_export_matches_torch(default_body, skinning, displacement):
    """Every configuration exports (the ablations too, and pose modulation), checked at another
    point count than the one the graph was traced with."""
    from training.export.profile import body_arrays, export_graph
    torch.manual_seed(0)
    modulated = skinning == "modulated"
    if modulated:
        skinning = "learned"
    model = NeuralGIF(replace(SMALL, skinning=skinning, displacement=displacement, pose_modulation=modulated)).eval()
    make_modulation_matter(model)
    if skinning == "residual":  # its f_w starts at zero; make it matter
        with torch.no_grad():
            model.f_w.out.weight.normal_(std=0.5)
    rest = body_arrays(default_body, None)["rest_joints"]
    inputs = ["points", "transforms", "joints", "rest_joints", "pose"] + \
        {"nearest_body": ["point_weights"], "residual": ["body_weights"]}.get(skinning, [])
    for graph in ("sdf", "normal"):
        _, spec, worst = export_graph(model, graph, rest, check_points=2048)
        assert worst < 1e-4 and list(spec) == inputs
    _, spec, worst = export_graph(model, "sdf", rest, check_points=2048, features=True)
    assert worst < 1e-4 and list(spec) == inputs
    _, spec, worst = export_graph(model, "normal_head", rest, check_points=2048)
    assert worst < 1e-4 and list(spec) == inputs[:5] + ["point_weights", "offsets"]


@pytest.mark.parametrize("num_betas,encoding", [(0, "axis_angle"), (4, "axis_angle"), (0, "rotation_matrix"),
                                                 (4, "rotation_matrix")])
def test_full_pose_folds_into_the_bias_and_exports(default_body, num_betas, encoding):
    """``full_pose``: theta (as ``theta_encoding`` says) joins f_def/f_CSDF/f_norm's inputs (between
    the distances and the betas); the exported graph folds it into the first layers' biases and
    still equals the model."""
    from training.export.profile import body_arrays, export_graph
    torch.manual_seed(0)
    cfg = replace(SMALL, full_pose=True, num_betas=num_betas, theta_encoding=encoding)
    model = NeuralGIF(cfg).eval()
    n_theta = 216 if encoding == "rotation_matrix" else 72
    extra = n_theta + num_betas
    assert model.f_csdf.hidden[0].in_features == NeuralGIF(replace(SMALL, full_pose=False, num_betas=0)).f_csdf.hidden[0].in_features + extra
    with torch.no_grad():  # the theta columns must matter, or the check below proves nothing
        model.f_csdf.hidden[0].weight[:, -extra:][:, :n_theta].mul_(20.0)
    rest = body_arrays(default_body, None)["rest_joints"]
    for graph, kw in (("sdf", {}), ("normal", {}), ("sdf", {"features": True}), ("normal_head", {})):
        _, _, worst = export_graph(model, graph, rest, check_points=1024, **kw)
        assert worst < 1e-4, (graph, kw, worst)


@pytest.mark.parametrize("skips", [(), (2,)])
def test_per_frame_inputs_given_once_equal_them_given_to_every_point(skips):
    """``MLP(x, const=c)`` is ``MLP(cat([x, c per point]))``: the frame's theta and betas are given
    once per frame in training (their share of the first layer and of a skip added like a bias)."""
    from training.model.config import MLPConfig
    from training.model.networks import MLP
    torch.manual_seed(0)
    net = MLP(20, 3, MLPConfig(width=16, depth=3, skips=skips)).double()
    x, c = torch.randn(2, 50, 14, dtype=torch.float64), torch.randn(2, 6, dtype=torch.float64)
    full = net(torch.cat([x, c[:, None].expand(-1, 50, -1)], -1))
    torch.testing.assert_close(net(x, None, c), full)
    assert not torch.allclose(net(x, None, c + 1.0), full)  # the constant columns count


def test_per_frame_inputs_under_bf16_autocast_stay_as_close_as_the_whole_product():
    """Under bf16 autocast (the trainer's on AMX CPUs) the per-frame share and the bias are added in
    float32, so giving the inputs once per frame is no farther from the float32 result than
    concatenating them: with a constant share large beside the points' (where a bf16 sum of the
    two parts would lose digits) the error stays within that of the single bf16 product."""
    from training.model.config import MLPConfig
    from training.model.networks import MLP
    torch.manual_seed(0)
    net = MLP(20, 3, MLPConfig(width=64, depth=3, skips=(2,)))
    x, c = torch.randn(2, 400, 14), 30.0 * torch.randn(2, 6)
    whole = torch.cat([x, c[:, None].expand(-1, 400, -1)], -1)
    ref = net(whole)
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        once, cat = net(x, None, c).float(), net(whole).float()
    err_once, err_cat = (once - ref).abs().mean().item(), (cat - ref).abs().mean().item()
    assert err_once <= 1.25 * err_cat, (err_once, err_cat)
    with pytest.raises(ValueError, match=r"x \(F, P, n\) and const \(F, C\)"):
        net(x[0], None, c)  # points without the frame axis


def test_rotation_matrix_theta_is_r_minus_identity():
    """``theta_encoding=rotation_matrix`` gives each joint's R - I, R as runtime.body turns axis-angle
    into matrices, at large, small and zero angles (the root is zeroed unless pose_root)."""
    from runtime.body.rotations import axis_angle_to_matrix
    from training.model.networks import theta_features
    rng = np.random.default_rng(3)
    aa = rng.normal(scale=1.0, size=(5, 24, 3))
    aa[0] = 0.0
    aa[1] *= 1e-6
    aa[2, :, :] = [np.pi - 1e-3, 0.0, 0.0]
    got = theta_features(torch.as_tensor(aa, dtype=torch.float64), "rotation_matrix").numpy()
    want = (axis_angle_to_matrix(aa.reshape(-1, 3)) - np.eye(3)).reshape(5, 216)
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert theta_features(torch.as_tensor(aa), "axis_angle").shape == (5, 72)
    with pytest.raises(ValueError, match="theta_encoding"):
        NeuralGIF(replace(SMALL, theta_encoding="quaternion"))


def test_export_refuses_a_normal_head_that_is_not_the_normal_path(default_body, monkeypatch):
    """The normal head, fed the SDF path's own blend weights and offsets, must be the model's normal
    path (float64): a head that dropped the offsets is refused."""
    from training.export import profile as export_profile
    from training.export.profile import ExportError, body_arrays, export_graph
    forward = export_profile.RuntimeGraph.forward

    def no_offsets(self, *a):
        if self.output == "normal_head":
            a = (*a[:-1], 0.0 * a[-1])
        return forward(self, *a)
    torch.manual_seed(0)
    model = NeuralGIF(SMALL).eval()
    with torch.no_grad():
        model.f_def.out.bias.fill_(0.5)  # offsets of about 2.5 cm, which f_norm sees
    rest = body_arrays(default_body, None)["rest_joints"]
    export_graph(model, "normal_head", rest, check_points=256)
    monkeypatch.setattr(export_profile.RuntimeGraph, "forward", no_offsets)
    with pytest.raises(ExportError, match="the normal head differs from the model's normal path"):
        export_graph(model, "normal_head", rest, check_points=256)


def test_export_refuses_onnx_that_differs_from_torch_beyond_rounding(default_body, monkeypatch):
    """onnxruntime is held to torch within 1e-4 beyond float32 rounding: a graph whose traced
    constant differs from what torch then computes (by 1e-3) is refused."""
    from training.export import profile as export_profile
    from training.export.profile import ExportError, body_arrays, export_graph
    forward = export_profile.RuntimeGraph.forward
    calls = []

    def drifting(self, *a):
        calls.append(1)
        return forward(self, *a) + 1e-3 * (len(calls) == 1)  # the trace sees +1e-3, torch later 0
    monkeypatch.setattr(export_profile.RuntimeGraph, "forward", drifting)
    model = NeuralGIF(SMALL).eval()
    rest = body_arrays(default_body, None)["rest_joints"]
    with pytest.raises(ExportError, match="onnxruntime differs from torch by .* beyond float32 rounding"):
        export_graph(model, "sdf", rest, check_points=256)


def test_export_refuses_a_folded_graph_that_is_not_the_model(default_body, monkeypatch):
    """The folded runtime graph is checked against the model's forward in float64: a folding slip of
    1e-4 (invisible beside float32 rounding of normals) is refused."""
    from training.export import profile as export_profile
    from training.export.profile import ExportError, body_arrays, export_graph
    forward = export_profile.RuntimeGraph.forward
    monkeypatch.setattr(export_profile.RuntimeGraph, "forward", lambda self, *a: forward(self, *a) + 1e-4)
    model = NeuralGIF(SMALL).eval()
    rest = body_arrays(default_body, None)["rest_joints"]
    with pytest.raises(ExportError, match="folded runtime graph differs from the model"):
        export_graph(model, "sdf", rest, check_points=256)


def test_training_leaves_subnormal_numbers_alone(bank, tmp_path):
    """Flushing denormals is global processor state: on while training, off again after."""
    assert 5e-324 * 1.0 != 0.0
    Trainer(small_config(steps=(1, 1, 1, 1)), bank, None, tmp_path).run(progress=False)
    assert 5e-324 * 1.0 != 0.0


def test_ablation_presets_keep_the_step_budget(bank, tmp_path):
    from training.train.config import PRESETS
    full = PRESETS["default"]()
    for name in ("ablation-nearest-weights", "ablation-no-displacement", "residual-skinning",
                 "residual-no-displacement"):
        cfg = PRESETS[name]()
        assert cfg.total_steps == full.total_steps, name
        small = replace(cfg, model=replace(cfg.model, **{k: getattr(SMALL, k) for k in
                                                        ("weights_net", "deform_net", "sdf_net", "normal_net")}),
                        batch=SMALL_BATCH, stages=tuple(replace(s, steps=2) for s in cfg.stages),
                        validation=ValidationConfig(every=0), precision="fp32")
        tr = Trainer(small, bank, None, tmp_path / name)
        tr.run(progress=False)
        nets = set(tr.model.networks())
        if name == "residual-skinning":  # the full model, f_w on the body's weights, stage ii without the point term
            assert {"weights", "deform"} <= nets and tr.model.cfg.skinning == "residual"
            f = [st.steps for st in full.stages]
            assert [st.steps for st in cfg.stages] == [f[0], 2 * f[1], f[2] - f[1], f[3]]
            assert cfg.stages[1].loss.weights_points == 0 and cfg.stages[1].loss.weights_body > 0
            continue
        assert "deform" not in nets and (("weights" in nets) == name.endswith("no-displacement"))
        if name == "residual-no-displacement":  # (b) of the residual profile's recipe: its f_w, its stages
            assert tr.model.cfg.skinning == "residual" and not tr.model.cfg.displacement
            assert [st.steps for st in cfg.stages] == [st.steps for st in PRESETS["residual-skinning"]().stages]
            assert all("deform" not in st.train and st.loss.offset == 0 for st in cfg.stages)


def test_bone_bound_holds_the_surface_and_clips_far_points(default_body, rng):
    """The fitted radii keep every training surface point inside the bound (bound <= 0 there), and a
    point far from every bone gets a positive lower bound, which the exported SDF cannot go under."""
    from training.model.networks import fit_bone_radii, joint_region_distances
    poses = rng.normal(scale=0.3, size=(3, 72))
    pb = pose_body(default_body, poses)
    frames = frames_from_params(default_body, poses, None, np.zeros((3, 3)))
    pts = torch.as_tensor(pb.vertices, dtype=torch.float32)
    model = NeuralGIF(SMALL)
    owner = torch.as_tensor(default_body.weights.argmax(1))[None].expand(3, -1)
    model.bone_radii.copy_(fit_bone_radii(pts, frames.joints, owner, safety=0.01))
    assert float(model.bone_radii.max()) < 0.25  # each joint's own skin, not the whole body
    assert float(model.bone_bound(pts, frames).max()) <= -0.01 + 1e-6
    far = frames.joints[:, :1] + torch.tensor([0.0, 0.0, 1.5])  # 1.5 m in front of the pelvis
    d_far = float(joint_region_distances(far, frames.joints).min())
    assert float(model.bone_bound(far, frames).min()) > d_far - float(model.bone_radii.max()) - 1e-6 > 0
    bounded = model(far, frames, bounded=True)["sdf"]
    assert torch.all(bounded >= model.bone_bound(far, frames))


def make_modulation_matter(model: NeuralGIF) -> None:
    """Pose modulation starts at zero (the plain networks); give it gains and shifts of about 0.5."""
    with torch.no_grad():
        for net in model.networks().values():
            if getattr(net, "film", None) is not None:
                net.film.out.weight.normal_(std=0.5 / net.film.out.in_features ** 0.5)
                net.film.out.bias.normal_(std=0.3)


def test_pose_modulation_starts_as_the_plain_model_and_then_depends_on_the_pose(default_body, rng):
    """FiLM: a modulated model with zero modulation is the same function as the unmodulated one
    with the same weights; once the modulation is on it changes the SDF, by the frame's pose."""
    torch.manual_seed(0)
    plain = NeuralGIF(SMALL).eval()
    torch.manual_seed(0)
    mod = NeuralGIF(replace(SMALL, pose_modulation=True)).eval()
    assert mod.f_w.film is None and all(n.film is not None for k, n in mod.networks().items() if k != "weights")
    plain.load_state_dict({k: v for k, v in mod.state_dict().items() if ".film." not in k})
    poses = rng.normal(scale=0.3, size=(2, 72))
    frames = frames_from_params(default_body, poses, None, np.zeros((2, 3)))
    pts = torch.as_tensor(rng.normal(scale=0.3, size=(2, 500, 3)), dtype=torch.float32) + frames.joints[:, :1]
    with torch.no_grad():
        assert torch.allclose(plain(pts, frames)["sdf"], mod(pts, frames)["sdf"], atol=1e-6)
        make_modulation_matter(mod)
        gain, shift = mod.f_csdf.modulation(mod.condition(frames))
        assert gain.shape == shift.shape == (2, SMALL.sdf_net.depth, SMALL.sdf_net.width)
        assert (gain[0] - gain[1]).abs().max() > 1e-2  # two poses, two modulations
        assert (mod(pts, frames)["sdf"] - plain(pts, frames)["sdf"]).abs().max() > 1e-3


@pytest.mark.parametrize("change", [
    {}, {"distances": "l1"}, {"canonical_distances": True}, {"pose_root": True}, {"bone_coordinates": False},
    {"weights_freqs": 0, "sdf_freqs": 0}, {"num_betas": 3}, {"full_pose": False},
    {"full_pose": False, "num_betas": 3}, {"full_pose": False, "pose_root": True},
    {"sdf_net": MLPConfig(width=24, depth=4, skips=(1, 3), activation="relu")}, {"skinning": "residual"},
    {"pose_modulation": True}, {"pose_modulation": True, "num_betas": 3},
    {"pose_modulation": True, "pose_root": True, "sdf_net": MLPConfig(width=24, depth=4, skips=(1, 3))},
], ids=lambda c: ",".join(f"{k}={v}" if isinstance(v, bool) else k for k, v in c.items()) or "default")
def test_runtime_graph_is_the_models_function(default_body, rng, change):
    """The exported form (features folded into the first layers) against the model's own forward,
    for the settings that change what is folded."""
    from training.export.profile import FieldGraph, _example_inputs, body_arrays
    from training.export.runtime_graph import RuntimeGraph
    torch.manual_seed(1)
    model = NeuralGIF(replace(SMALL, **change)).eval()
    model.bone_radii.copy_(torch.rand(24) * 0.2 + 0.05)  # a bound that matters somewhere
    if model.takes_prior:  # a residual f_w starts at zero; make it matter
        with torch.no_grad():
            model.f_w.out.weight.normal_(std=0.5)
    make_modulation_matter(model)
    rest = body_arrays(default_body, None)["rest_joints"]
    for output in ("sdf", "normal"):
        ref, fast = FieldGraph(model, output), RuntimeGraph(model, output)
        args = list(_example_inputs(ref, 3000, rest, seed=3))
        if model.cfg.num_betas:
            args[5] = torch.randn(model.cfg.num_betas)
        with torch.no_grad():
            a, b = ref(*args), fast(*args)
        assert torch.allclose(a, b, atol=2e-5), (output, float((a - b).abs().max()))
    # the SDF path's features fed to the normal head give the normal path
    with torch.no_grad():
        sdf, w, off = RuntimeGraph(model, "sdf", features=True)(*args)
        head = RuntimeGraph(model, "normal_head")
        named = {**dict(zip(ref.input_names, args)), "point_weights": w, "offsets": off}
        n_head = head(*(named[k] for k in head.input_names))
        n_ref = FieldGraph(model, "normal")(*args)
    assert torch.allclose(sdf, RuntimeGraph(model, "sdf")(*args))
    assert torch.allclose(n_head, n_ref, atol=2e-5), float((n_head - n_ref).abs().max())


def test_a_held_network_stays_frozen_for_its_steps_then_trains(bank, tmp_path):
    """``hold``: stage ii keeps f_w frozen (no gradient, parameters unchanged) for its first
    ``hold_steps`` steps while f_CSDF trains, then trains both."""
    base = small_config(steps=(1, 6, 1, 1))
    stages = list(base.stages)
    stages[1] = replace(stages[1], hold=("weights",), hold_steps=3)
    tr = Trainer(replace(base, stages=tuple(stages)), bank, None, tmp_path)
    tr.train_step()  # stage i
    nets = tr.model.networks()

    def snapshot():
        return {n: [p.detach().clone() for p in net.parameters()] for n, net in nets.items()}

    def changed(a, b, name):
        return any(not torch.equal(x, y) for x, y in zip(a[name], b[name]))

    for k in range(6):
        before = snapshot()
        tr.train_step()
        after = snapshot()
        assert changed(before, after, "sdf"), f"stage ii step {k}: f_CSDF did not train"
        assert changed(before, after, "weights") == (k >= 3), f"stage ii step {k}: f_w {'trained' if k < 3 else 'stayed'}"
    # released at its fraction of the stage's learning rate (1 by default)
    free, held = tr.optimizer.param_groups
    assert held["lr"] == pytest.approx(free["lr"])
    slow = replace(base, stages=(base.stages[0], replace(stages[1], hold_lr=0.25)) + base.stages[2:])
    tr = Trainer(slow, bank, None, tmp_path / "slow")
    for _ in range(6):
        tr.train_step()
    free, held = tr.optimizer.param_groups
    assert held["params"] == list(tr.model.networks()["weights"].parameters())
    assert held["lr"] == pytest.approx(0.25 * free["lr"]) and free["lr"] == pytest.approx(tr.lr_at(stages[1], 4))


@pytest.mark.parametrize("hold, steps, message", [(("sdf",), 2, "stages.0 (skinning).hold: 'sdf' is not one"),
                                                  (("weights",), 2, "holds every network"),
                                                  (("weights",), -1, "hold_steps: must be >= 0"),
                                                  (("weights",), "nan", "hold_lr: expected a positive fraction")])
def test_a_bad_hold_is_refused_naming_the_field(bank, tmp_path, hold, steps, message):
    base = small_config()
    bad = {"hold_lr": float(steps), "hold_steps": 0} if isinstance(steps, str) else {"hold_steps": steps}
    stages = (replace(base.stages[0], hold=hold, **bad),) + base.stages[1:]
    with pytest.raises(TrainError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Trainer(replace(base, stages=stages), bank, None, tmp_path)
