"""The second skinning of points in contact (``model.contact_radius``): which points get one, and
that the field keeps the smaller signed distance of the two, in training as at run time."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from runtime.skin import ARM_JOINTS, arm_vertices
from training.model.networks import NeuralGIF
from training.train.bench import standin_bank
from training.train.config import PRESETS
from training.train.loop import Trainer

from tests.training.test_model import SMALL, small_config

RADIUS = 0.05
CONTACT = replace(SMALL, skinning="residual", contact_radius=RADIUS)


@pytest.fixture(scope="module")
def contact_bank(default_body):
    return standin_bank(default_body, scans=4, points=512).with_contact(RADIUS)


def test_arm_vertices_are_those_of_the_arm_joints(default_body):
    arm = arm_vertices(default_body.weights)
    dom = default_body.weights.argmax(1)
    assert arm.any() and (~arm).any()
    assert set(np.unique(dom[arm])) <= set(ARM_JOINTS) and not set(np.unique(dom[~arm])) & set(ARM_JOINTS)


def test_the_bank_marks_arm_points_near_the_rest_of_the_body_and_their_second_vertex(contact_bank, default_body):
    """Brute force: a point gets a second vertex exactly when its nearest vertex is an arm vertex and a
    vertex off the arms lies within the radius; that vertex is the nearest such one."""
    arm = arm_vertices(default_body.weights)
    others = np.flatnonzero(~arm)
    marked = 0
    for name, ps in contact_bank.sets.items():
        for s in range(contact_bank.num_scans):
            pts = ps.points[s].numpy().astype(np.float64)
            v = contact_bank.body_vertices[s].numpy().astype(np.float64)[others]
            on_arm = np.flatnonzero(arm[ps.body_index[s].numpy()])
            q = pts[on_arm]
            d2 = (q * q).sum(1)[:, None] - 2 * q @ v.T + (v * v).sum(1)[None]  # every pair, by BLAS
            near = d2.argmin(1)
            d = np.linalg.norm(q - v[near], axis=1)
            want = np.full(len(pts), -1)
            want[on_arm] = np.where(d < RADIUS, others[near], -1)
            np.testing.assert_array_equal(ps.contact_index[s].numpy(), want, err_msg=f"{name}, scan {s}")
            marked += int((want >= 0).sum())
    assert marked > 20, "the stand-in bodies should touch somewhere (armpits)"
    # a subset and a batch carry them along
    sub = contact_bank.subset([1, 3])
    torch.testing.assert_close(sub.sets["near0"].contact_index, contact_bank.sets["near0"].contact_index[[1, 3]])
    b = contact_bank.sample(small_config().batch, torch.Generator().manual_seed(0))
    assert b.contact is not None and b.contact.shape == b.sdf.shape and b.contact_weights.shape == b.nearest_weights.shape


def test_no_radius_no_second_skinning(default_body):
    bank = standin_bank(default_body, scans=2, points=64)
    assert bank.with_contact(0.0) is bank
    assert bank.sample(small_config().batch, torch.Generator().manual_seed(0)).contact is None


def test_contact_forward_keeps_the_smaller_distance_and_trains_through_it(contact_bank):
    torch.manual_seed(0)
    model = NeuralGIF(CONTACT)
    with torch.no_grad():
        model.f_w.out.weight.normal_(std=0.5)
    b = contact_bank.sample(small_config().batch, torch.Generator().manual_seed(1))
    assert b.contact.any() and not b.contact.all()
    kw = dict(prior=b.nearest_weights, with_normals=True)
    r = model(b.points, b.frames, **kw)
    out = model.contact_forward(b.points, b.frames, b.contact, b.contact_weights, **kw)
    second = model(b.points, b.frames, prior=b.contact_weights, with_normals=True)
    a, s = r["sdf"].detach(), second["sdf"].detach()
    want = torch.where(b.contact, torch.minimum(a, s), a)
    torch.testing.assert_close(out["sdf"].detach(), want, atol=1e-6, rtol=0)
    for key in ("weights", "offset", "canonical"):  # the first skinning's
        torch.testing.assert_close(out[key].detach(), r[key].detach(), atol=1e-6, rtol=0)
    took = b.contact & (s < a)
    assert took.any(), "the second skinning should win somewhere"
    torch.testing.assert_close(out["normals"][took].detach(), second["normals"][took].detach(), atol=1e-6, rtol=0)
    torch.testing.assert_close(out["normals"][~took].detach(), r["normals"][~took].detach())
    assert out["contact_offset"].shape == (int(b.contact.sum()), 3)
    # the gradient reaches the SDF network through the points that took the second skinning alone
    model.zero_grad()
    out["sdf"][took].sum().backward()
    assert model.f_csdf.out.weight.grad.abs().sum() > 0


def test_a_contact_model_trains_and_validates(contact_bank, tmp_path):
    cfg = small_config(model=CONTACT)
    tr = Trainer(cfg, contact_bank, contact_bank.subset([0]), tmp_path)
    for stage in range(len(cfg.stages)):
        st = cfg.stages[stage]
        tr._begin_stage(stage, st)
        terms = tr.losses(st, tr.train_bank.sample(cfg.batch, tr.gen))
        assert all(torch.isfinite(v) for v in terms.values())
    assert np.isfinite(list(tr.validate().values())).all()


def test_contact_needs_a_body_prior_and_a_sane_radius():
    with pytest.raises(ValueError, match="model.contact_radius: needs skinning 'residual' or 'nearest_body'"):
        NeuralGIF(replace(SMALL, contact_radius=0.05))
    with pytest.raises(ValueError, match=r"model.contact_radius: expected metres in \[0, 0.5\], got -1"):
        NeuralGIF(replace(CONTACT, contact_radius=-1.0))
    cfg = PRESETS["residual-contact"]()
    assert cfg.model.skinning == "residual" and cfg.model.contact_radius == 0.10
    assert cfg.stages == PRESETS["residual-skinning"]().stages


def test_a_body_all_of_arms_has_no_second_skinning_and_says_so(contact_bank):
    from runtime.skin import contact_vertices
    from training.train.data import SampleError
    arms = np.zeros((5, 24))
    arms[:, ARM_JOINTS[0]] = 1.0
    with pytest.raises(ValueError, match="every vertex belongs to an arm joint"):
        contact_vertices(arms)
    bank = replace(contact_bank, body_weights=torch.as_tensor(arms[np.zeros(contact_bank.body_weights.shape[0], int)]))
    with pytest.raises(SampleError, match="model.contact_radius: body weights: every vertex belongs to an arm joint"):
        bank.with_contact(RADIUS)


def test_the_bundled_contact_profile_is_the_preset_with_seed_1():
    """`--config residual-contact --set seed=1` reproduces the bundled profile's whole training
    configuration (its 5 cm contact margin included), as its PROVENANCE says."""
    from dataclasses import replace

    from runtime.profile import load_profile
    from training.config import to_dict
    meta = load_profile("contact").meta["train"]
    want = to_dict(replace(PRESETS["residual-contact"](), seed=1))
    assert meta["model"]["contact_radius"] == 0.1 and meta["model"]["contact_margin"] == 0.05
    assert meta == want
