"""LBS against a slow, loop-based reference written here from the SMPL paper's equations."""
import numpy as np
import pytest

from runtime.body import body_model_from_arrays, pose_body
from runtime.skeleton import NUM_JOINTS, PARENTS
from tests.runtime.body.smpl_fixtures import tiny_smpl_arrays


def rodrigues(w):
    t = np.linalg.norm(w)
    if t < 1e-15:
        return np.eye(3)
    k = w / t
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def reference_smpl(a, pose, betas, trans):
    """One body, plain loops: shape, joints, pose blend shapes, world transforms, skinning."""
    V = a["v_template"].shape[0]
    vs = a["v_template"].copy()
    for b in range(len(betas)):
        vs = vs + a["shapedirs"][:, :, b] * betas[b]
    J = a["J_regressor"] @ vs
    R = [rodrigues(pose[3 * i:3 * i + 3]) for i in range(NUM_JOINTS)]
    vp = vs.copy()
    if "posedirs" in a:
        feat = np.concatenate([(R[i] - np.eye(3)).ravel() for i in range(1, NUM_JOINTS)])
        for p in range(207):
            vp = vp + a["posedirs"][:, :, p] * feat[p]
    world = []
    for i in range(NUM_JOINTS):
        T = np.eye(4)
        T[:3, :3] = R[i]
        T[:3, 3] = J[i] - (J[PARENTS[i]] if PARENTS[i] >= 0 else 0)
        world.append(T if PARENTS[i] < 0 else world[PARENTS[i]] @ T)
    out = np.zeros((V, 3))
    for v in range(V):
        M = np.zeros((4, 4))
        for i in range(NUM_JOINTS):
            rest = np.eye(4)
            rest[:3, 3] = -J[i]
            M += a["weights"][v, i] * (world[i] @ rest)
        out[v] = (M @ np.append(vp[v], 1.0))[:3] + trans
    joints = np.array([world[i][:3, 3] for i in range(NUM_JOINTS)]) + trans
    return out, joints


@pytest.mark.parametrize("with_posedirs", [True, False])
def test_lbs_matches_reference(rng, with_posedirs):
    a = tiny_smpl_arrays(rng, posedirs=with_posedirs)
    model = body_model_from_arrays(a)
    poses = rng.normal(scale=0.6, size=(3, 72))
    betas = rng.normal(size=(3, 4))
    trans = rng.normal(size=(3, 3))
    got = pose_body(model, poses, betas, trans)
    for b in range(3):
        ref_v, ref_j = reference_smpl(a, poses[b], betas[b], trans[b])
        np.testing.assert_allclose(got.vertices[b], ref_v, atol=1e-6, rtol=0)
        np.testing.assert_allclose(got.joints[b], ref_j, atol=1e-6, rtol=0)


def test_transforms_map_rest_joints_to_posed_joints(rng, default_body):
    pose = rng.normal(scale=0.3, size=(2, 72))
    pb = pose_body(default_body, pose, trans=[0.1, 0.2, 0.3])
    J = pb.rest_joints
    mapped = np.einsum("bjik,bjk->bji", pb.transforms[:, :, :3, :3], J) + pb.transforms[:, :, :3, 3]
    np.testing.assert_allclose(mapped, pb.joints, atol=1e-12)


def test_zero_pose_is_rest(default_body):
    pb = pose_body(default_body, np.zeros(72))
    np.testing.assert_allclose(pb.vertices[0], default_body.v_template, atol=1e-12)


def test_bad_pose_shapes(default_body):
    with pytest.raises(ValueError, match="pose"):
        pose_body(default_body, np.zeros(69))
    with pytest.raises(ValueError, match="NaN"):
        pose_body(default_body, np.full(72, np.nan))


def test_a_batch_sharing_one_shape_poses_as_each_pose_alone(default_body, rng):
    """shape_body regresses a shared shape's joints once and broadcasts them (motion inspect on a
    52,400-frame BVH went from 113 s to 6 s); every batch element must still match posing it alone."""
    from runtime.body import pose_body
    poses = rng.normal(scale=0.3, size=(5, 72))
    for betas in (None, rng.normal(size=10)):
        batch = pose_body(default_body, poses, betas, with_vertices=False)
        for k in range(5):
            alone = pose_body(default_body, poses[k], betas, with_vertices=False)
            np.testing.assert_allclose(batch.joints[k], alone.joints[0], atol=1e-12)
            np.testing.assert_allclose(batch.rest_joints[k], alone.rest_joints[0], atol=1e-12)


@pytest.mark.parametrize("batched_weights", [False, True])
def test_skinning_without_blas_agrees_with_the_blas_product(rng, batched_weights):
    """The runtime's per-frame posing (numpy's own loop, off BLAS's threads) and training's (one
    BLAS product) pose alike, with per-point or per-batch weights."""
    from runtime.body.lbs import skin_points
    pts = rng.normal(size=(3, 40, 3))
    T = rng.normal(size=(3, NUM_JOINTS, 4, 4))
    W = rng.random((3, 40, NUM_JOINTS) if batched_weights else (40, NUM_JOINTS))
    W /= W.sum(-1, keepdims=True)
    ref = np.stack([np.einsum("nj,jab,nb->na", W[b] if batched_weights else W, T[b, :, :3, :],
                              np.concatenate([pts[b], np.ones((40, 1))], 1)) for b in range(3)])
    for blas in (True, False):
        np.testing.assert_allclose(skin_points(pts, W, T, blas=blas), ref, atol=1e-12, rtol=0)
