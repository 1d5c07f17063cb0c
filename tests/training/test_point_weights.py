"""What f_w is taught off the body: diffused blend weights (training.train.data.diffused_weights)."""
from __future__ import annotations

import numpy as np
import pytest

from training.train.config import PointWeightsConfig
from training.train.data import diffused_weights


def _two_legs(n: int = 60):
    """Two parallel rows of 'body' vertices 20 cm apart: the left one all bone 1, the right one bone 2."""
    y = np.linspace(-0.3, 0.3, n)
    left = np.stack([np.full(n, -0.1), y, np.zeros(n)], 1)
    right = np.stack([np.full(n, 0.1), y, np.zeros(n)], 1)
    verts = np.concatenate([left, right])
    W = np.zeros((2 * n, 24))
    W[:n, 1] = 1.0
    W[n:, 2] = 1.0
    return verts, W


def _nearest(points, verts):
    return np.argmin(np.linalg.norm(points[:, None] - verts[None], axis=-1), axis=1)


def test_on_the_body_the_targets_are_the_bodys_own_weights():
    verts, W = _two_legs()
    rng = np.random.default_rng(0)
    W = rng.dirichlet(np.ones(24), size=len(verts))  # any weights: they come back unchanged
    w = diffused_weights(verts, verts, np.arange(len(verts)), W, PointWeightsConfig(stride=3))
    np.testing.assert_allclose(w, W, atol=1e-12)


def test_halfway_between_two_bones_a_point_takes_both():
    verts, W = _two_legs()
    cfg = PointWeightsConfig(stride=2)
    x = np.array([-0.095, -0.07, -0.03, 0.0, 0.03, 0.07])
    pts = np.stack([x, np.zeros_like(x), np.full_like(x, 0.0)], 1)
    w = diffused_weights(pts, verts, _nearest(pts, verts), W, cfg)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    left = w[:, 1]
    assert left[0] > 0.999  # 5 mm off the left row: its own weights
    assert abs(left[3] - 0.5) < 1e-6  # halfway: both, equally (the nearest-vertex target would be one)
    assert np.all(np.diff(left) < 0)  # and it changes smoothly from one side to the other
    assert 0.5 < left[2] < 0.99 and 0.01 < left[4] < 0.5
    np.testing.assert_allclose(left[[1, 2]], 1 - left[[5, 4]], atol=1e-9)  # symmetric


def test_nearest_kind_is_the_official_target_and_a_bad_kind_is_named():
    from training.train.data import SampleBank, SampleError
    bank = SampleBank.__new__(SampleBank)
    assert bank.with_point_weights(PointWeightsConfig(kind="nearest")) is bank
    with pytest.raises(SampleError, match="point_weights.kind"):
        bank.with_point_weights(PointWeightsConfig(kind="smooth"))


def test_ngif_train_refuses_an_unknown_kind_before_sampling(tmp_path, capsys):
    from app.cli import main
    out = tmp_path / "p.ngif"
    assert main(["train", "--data", str(tmp_path / "nowhere"), "--out", str(out),
                 "--set", "point_weights.kind=smooth"]) == 2
    err = capsys.readouterr().err
    assert "point_weights.kind" in err and "nowhere" not in err  # refused before the data is opened
    assert not out.exists()


@pytest.mark.parametrize("setting", ["point_weights.spread=0", "point_weights.blend=-1",
                                     "point_weights.neighbours=0", "point_weights.stride=0"])
def test_bad_diffusion_settings_are_named(tmp_path, capsys, setting):
    from app.cli import main
    assert main(["train", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "p.ngif"),
                 "--set", "point_weights.kind=diffused", "--set", setting]) == 2
    assert setting.split("=")[0] in capsys.readouterr().err
