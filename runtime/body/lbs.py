"""Forward kinematics and linear blend skinning for SMPL-format bodies (numpy, batched).

One code path poses every body: shape (betas) -> rest joints -> pose correctives -> joint
transforms -> skinning. Training imports these same functions, so a body is posed exactly
the same way offline and live.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.body.model import BodyModel
from runtime.body.rotations import axis_angle_to_matrix
from runtime.skeleton import NUM_JOINTS, PARENTS_ARRAY, POSE_DIM


@dataclass(frozen=True)
class PosedBody:
    """The result of posing a batch of B bodies."""

    joints: np.ndarray
    """(B, 24, 3) posed joint positions (world, translation applied)."""
    transforms: np.ndarray
    """(B, 24, 4, 4) per-joint transforms B_i taking rest-pose (shaped, T-pose) points to
    posed space, translation included: x_posed = sum_i w_i B_i x_rest."""
    rest_joints: np.ndarray
    """(B, 24, 3) joints of the shaped body in the rest pose."""
    shaped_vertices: np.ndarray | None = None
    """(B, V, 3) shaped rest-pose vertices (no pose correctives): the canonical T-pose."""
    vertices: np.ndarray | None = None
    """(B, V, 3) posed vertices, or None when only joints were asked for."""


def _batch_pose(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.ndim == 1:
        pose = pose[None]
    if pose.ndim == 2 and pose.shape[1] == POSE_DIM:
        pose = pose.reshape(-1, NUM_JOINTS, 3)
    if pose.ndim != 3 or pose.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"pose: expected (B, {POSE_DIM}) or (B, 24, 3) axis-angle, got {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError("pose: contains NaN/inf")
    return pose


def shape_body(model: BodyModel, betas: np.ndarray | None, batch: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Shaped rest vertices (B, V, 3) and rest joints (B, 24, 3) for ``betas`` (B, n).

    Betas beyond the model's shape directions are ignored (AMASS gives 16; SMPL has 10);
    missing ones are zero.
    """
    if betas is None:
        v = model.v_template[None]
    else:
        betas = np.asarray(betas, dtype=np.float64)
        if betas.ndim == 1:
            betas = betas[None]
        if betas.ndim != 2:
            raise ValueError(f"betas: expected (B, n), got {betas.shape}")
        if not np.all(np.isfinite(betas)):
            raise ValueError("betas: contains NaN/inf")
        n = min(betas.shape[1], model.num_betas)
        v = model.v_template[None] + np.einsum("vcb,nb->nvc", model.shapedirs[:, :, :n], betas[:, :n])
    J = np.einsum("jv,bvc->bjc", model.J_regressor, v)
    if v.shape[0] == 1 and batch > 1:  # one shape for the whole batch: regress its joints once
        v, J = np.broadcast_to(v, (batch,) + v.shape[1:]), np.broadcast_to(J, (batch,) + J.shape[1:])
    return v, J


def forward_kinematics(rot: np.ndarray, rest_joints: np.ndarray, parents: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Chain local rotations down the tree.

    rot (B, J, 3, 3) local rotations; rest_joints (B, J, 3); parents (J,), parents first.
    Returns world joint transforms G (B, J, 4, 4) (rotation and position of each joint frame)
    and relative transforms A (B, J, 4, 4) = G_i with the rest joint position removed, so that
    A_i @ [x_rest, 1] moves a rest-pose point rigidly with joint i.
    """
    B, J = rot.shape[:2]
    rel = rest_joints.copy()
    rel[:, 1:] -= rest_joints[:, parents[1:]]
    local = np.zeros((B, J, 4, 4))
    local[:, :, :3, :3] = rot
    local[:, :, :3, 3] = rel
    local[:, :, 3, 3] = 1.0
    G = np.empty_like(local)
    G[:, 0] = local[:, 0]
    for i in range(1, J):
        G[:, i] = G[:, parents[i]] @ local[:, i]
    A = G.copy()
    A[:, :, :3, 3] -= np.einsum("bjik,bjk->bji", G[:, :, :3, :3], rest_joints)
    return G, A


def local_rotations(world: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(..., J, 3, 3) world rotations of the joints -> their local rotations (relative to the
    parent's; the root's its world rotation): the inverse of :func:`forward_kinematics`'s chain."""
    par = np.asarray(parents)
    local = np.array(world, dtype=np.float64, copy=True)
    local[..., 1:, :, :] = np.swapaxes(world[..., par[1:], :, :], -1, -2) @ world[..., 1:, :, :]
    return local


def skin_points(points: np.ndarray, weights: np.ndarray, transforms: np.ndarray, blas: bool = True) -> np.ndarray:
    """Linear blend skinning. points (B, N, 3), weights (N, J) or (B, N, J), transforms (B, J, 4, 4).

    ``blas=False``: numpy's own loop instead of a BLAS product, for callers on a worker thread beside
    others (the runtime's field workers): OpenBLAS threads a product this large, and its threads
    then spin for a while against the workers (a frame of the walk at 128 cells took ~1.5x as long
    with the contact profile); its thread count cannot be lowered from a thread other than the main
    one. Same values to rounding, ~2.7 ms for the body's 13,718 vertices here."""
    B, J = transforms.shape[:2]
    A = transforms[:, :, :3, :].reshape(B, J, 12)
    # sum_i w_i B_i as one matrix product (the top three rows): 2.6x the einsum's speed here
    if blas:
        T = np.matmul(weights, A)
    else:
        T = np.einsum("nj,bjk->bnk" if np.ndim(weights) == 2 else "bnj,bjk->bnk", weights, A, optimize=False)
    T = T.reshape(*T.shape[:-1], 3, 4)
    return np.einsum("bnik,bnk->bni", T[..., :3], points) + T[..., 3]


def pose_correctives(model: BodyModel, rot: np.ndarray) -> np.ndarray | None:
    """(B, V, 3) pose blend-shape offsets from local rotations (B, 24, 3, 3), or None."""
    if model.posedirs is None:
        return None
    feat = (rot[:, 1:] - np.eye(3)).reshape(rot.shape[0], -1)  # (B, 207)
    return np.einsum("vcp,bp->bvc", model.posedirs, feat)


def pose_body(model: BodyModel, pose: np.ndarray, betas: np.ndarray | None = None,
              trans: np.ndarray | None = None, with_vertices: bool = True) -> PosedBody:
    """Pose a batch of bodies.

    pose (B, 72) or (B, 24, 3) axis-angle, SMPL order, local to the parent (global orientation
    first); betas (B, n) or (n,) or None; trans (B, 3) or (3,) or None, metres.
    """
    aa = _batch_pose(pose)
    B = aa.shape[0]
    rot = axis_angle_to_matrix(aa)
    v_shaped, J = shape_body(model, betas, batch=B)
    if v_shaped.shape[0] != B:
        raise ValueError(f"betas: batch {v_shaped.shape[0]} does not match pose batch {B}")
    joints, A = _pose_rest_joints(rot, J, model.parents, trans)
    verts = None
    if with_vertices:
        offs = pose_correctives(model, rot)
        v_in = v_shaped if offs is None else v_shaped + offs
        verts = skin_points(v_in, model.weights, A)
    return PosedBody(joints=joints, transforms=A, rest_joints=J,
                     shaped_vertices=np.asarray(v_shaped), vertices=verts)


def _pose_rest_joints(rot: np.ndarray, rest_joints: np.ndarray, parents: np.ndarray,
                      trans: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    B = rot.shape[0]
    _, A = forward_kinematics(rot, rest_joints, parents)
    t = np.zeros((B, 3)) if trans is None else np.broadcast_to(np.asarray(trans, dtype=np.float64), (B, 3))
    if not np.all(np.isfinite(t)):
        raise ValueError("trans: contains NaN/inf")
    A[:, :, :3, 3] += t[:, None]
    joints = np.einsum("bjik,bjk->bji", A[:, :, :3, :3], rest_joints) + A[:, :, :3, 3]
    return joints, A


def pose_joints(rest_joints: np.ndarray, pose: np.ndarray, trans: np.ndarray | None = None,
                parents: np.ndarray = PARENTS_ARRAY) -> tuple[np.ndarray, np.ndarray]:
    """Posed joints (B, 24, 3) and bone transforms B_i (B, 24, 4, 4) from rest joints alone.

    ``rest_joints`` (24, 3) or (B, 24, 3); ``pose`` (B, 72) or (72,); ``trans`` (B, 3) or (3,).
    What :func:`pose_body` computes for the joints, without the mesh: a subject profile carries
    only its rest joints, and the runtime poses them with this.
    """
    aa = _batch_pose(pose)
    rj = np.asarray(rest_joints, dtype=np.float64)
    rj = np.broadcast_to(rj, (aa.shape[0],) + rj.shape[-2:]) if rj.ndim == 2 else rj
    if rj.shape != (aa.shape[0], NUM_JOINTS, 3):
        raise ValueError(f"rest_joints: expected (24, 3) or ({aa.shape[0]}, 24, 3), got {rj.shape}")
    return _pose_rest_joints(axis_angle_to_matrix(aa), rj, np.asarray(parents), trans)


def body_height(vertices: np.ndarray) -> np.ndarray:
    """Extent along Y (metres) of (..., V, 3) vertices."""
    return vertices[..., 1].max(-1) - vertices[..., 1].min(-1)
