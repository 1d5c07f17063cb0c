"""The bundled license-free body: SMPL's skeleton, sane geometry, poses from the CMU walk."""
import numpy as np
import pytest

from runtime.body import body_height, pose_body, shape_body
from runtime.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS

ARM_JOINTS = [JOINT_INDEX[f"{s}_{j}"] for s in ("left", "right")
              for j in ("collar", "shoulder", "elbow", "wrist", "hand")]


def test_layout_is_smpl(default_body):
    b = default_body
    assert tuple(b.parents.tolist()) == PARENTS and b.joint_names == JOINT_NAMES
    assert b.weights.shape == (b.num_vertices, 24)
    np.testing.assert_allclose(b.weights.sum(1), 1.0, atol=1e-5)
    assert b.num_betas >= 10 and 10_000 < b.num_vertices < 20_000
    np.testing.assert_allclose(b.J_regressor.sum(1), 1.0, atol=1e-4)
    assert (b.J_regressor >= 0).all()


def test_rest_is_a_t_pose_y_up_facing_z(default_body):
    _, J = shape_body(default_body, None)
    J = J[0]
    head, pelvis = J[JOINT_INDEX["head"]], J[0]
    assert head[1] - pelvis[1] > 0.5  # Y up
    for side, sign in (("left", 1), ("right", -1)):
        arm = J[JOINT_INDEX[f"{side}_wrist"]] - J[JOINT_INDEX[f"{side}_shoulder"]]
        assert sign * arm[0] > 0.4 and abs(arm[1]) < 0.02 and abs(arm[2]) < 0.02  # along +-X
    toes = J[JOINT_INDEX["left_foot"]] - J[JOINT_INDEX["left_ankle"]]
    assert toes[2] > 0.05  # feet point forward: +Z


def test_walk_pose_no_nan_and_arms_keep_height(default_body, walk_seq):
    frames = walk_seq.poses[::40]
    pb = pose_body(default_body, frames, trans=walk_seq.trans[::40])
    assert np.all(np.isfinite(pb.vertices))
    rest_h = body_height(pose_body(default_body, np.zeros(72)).vertices[0])
    arms_only = np.zeros_like(frames).reshape(len(frames), 24, 3)
    arms_only[:, ARM_JOINTS] = frames.reshape(len(frames), 24, 3)[:, ARM_JOINTS]
    h = body_height(pose_body(default_body, arms_only.reshape(len(frames), 72)).vertices)
    assert np.all(np.abs(h / rest_h - 1) < 0.02), h / rest_h


def test_joints_inside_mesh_winding_number(default_body, walk_seq):
    igl = pytest.importorskip("igl")
    for pose in (np.zeros(72), walk_seq.poses[100], walk_seq.poses[300]):
        pb = pose_body(default_body, pose)
        w = igl.winding_number(pb.vertices[0].astype(np.float64), default_body.faces.astype(np.int64),
                               pb.joints[0].astype(np.float64))
        outside = [JOINT_NAMES[i] for i in np.flatnonzero(w < 0.5)]
        assert not outside, f"joints outside the mesh: {outside}"


def test_betas_change_the_shape_and_height(default_body):
    h = [body_height(shape_body(default_body, np.eye(10)[0] * s)[0][0]) for s in (-2, 0, 2)]
    assert abs(h[2] - h[0]) > 0.05  # the first direction changes stature noticeably
    assert all(1.2 < x < 2.2 for x in h)
