"""Retargeting a BVH skeleton's motion onto SMPL's 24 joints.

The BVH rest pose is whatever its OFFSETs say (T-pose, A-pose, anything), so we never copy
local rotations across. For every SMPL joint we take the world directions from it to its
(mapped) children in the BVH at each frame and find the SMPL joint's world rotation that
points SMPL's own rest-pose bones the same way: a least-squares fit (Kabsch) where a joint
has several children, the smallest rotation plus the BVH joint's own twist where it has one,
the BVH joint's orientation for leaves. Local rotations follow by walking down the tree.
"""
from __future__ import annotations

import numpy as np

from runtime.body.lbs import pose_body, shape_body
from runtime.body.model import BodyModel
from runtime.body.rotations import matrix_to_axis_angle, rotation_between
from runtime.poses.bvh import BvhMotion
from runtime.poses.frame import PoseSequence, PoseSourceError
from runtime.poses.retarget_maps import detect_convention
from runtime.skeleton import JOINT_INDEX, JOINT_NAMES, NUM_JOINTS, PARENTS, Z_UP_TO_Y_UP, children_of

CHECK_JOINTS = ("left_elbow", "right_elbow", "left_wrist", "right_wrist",
                "left_knee", "right_knee", "left_ankle", "right_ankle")
"""Joints whose direction from the pelvis is compared to judge a retarget."""


def kabsch(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotations R (N, 3, 3) minimising sum_k w_k |R u_k - v_nk|^2; u (K, 3), v (N, K, 3), w (K,)."""
    M = np.einsum("k,nki,kj->nij", w, v, u)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.broadcast_to(np.eye(3), M.shape).copy()
    D[:, 2, 2] = d
    return U @ D @ Vt


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def retarget_bvh(motion: BvhMotion, body: BodyModel, joint_map: dict[str, str] | None = None,
                 betas: np.ndarray | None = None, up: str = "y", convention: str | None = None) -> PoseSequence:
    """Retarget ``motion`` onto ``body`` (rest joints from ``betas``); returns a PoseSequence.

    ``joint_map`` {BVH joint: SMPL joint} overrides the detected convention. ``up`` is the
    file's up axis ("y" or "z"). Root translation is scaled from file units to metres by the
    ratio of the body's leg length to the skeleton's.
    """
    names = motion.names
    if joint_map is None:
        convention, joint_map = detect_convention(names)
    else:
        convention = convention or "joint-map file"
    bvh_of = {JOINT_INDEX[s]: names.index(b) for b, s in joint_map.items()}
    rot, pos = motion.global_transforms()
    rest = motion.rest_positions()
    if up.lower() == "z":
        C = Z_UP_TO_Y_UP
        rot = C @ rot @ C.T
        pos = pos @ C.T
        rest = rest @ C.T
    elif up.lower() != "y":
        raise PoseSourceError(f"{motion.source}: up axis must be 'y' or 'z', got {up!r}")
    _, J = shape_body(body, betas)
    J = J[0]
    N = motion.num_frames

    leg = _leg_length(J, rest, bvh_of)
    scale = leg[0] / leg[1]
    eps = 1e-4 * leg[1]

    def effective_children(j: int) -> list[int]:
        """Mapped SMPL descendants that give a usable direction from j (non-zero in both skeletons)."""
        out: list[int] = []
        stack = list(children_of(j))
        while stack:
            c = stack.pop(0)
            if c in bvh_of and np.linalg.norm(rest[bvh_of[c]] - rest[bvh_of[j]]) > eps \
                    and np.linalg.norm(J[c] - J[j]) > 1e-6:
                out.append(c)
            else:
                stack.extend(children_of(c))
        return out

    G = np.empty((N, NUM_JOINTS, 3, 3))
    R0 = np.empty((NUM_JOINTS, 3, 3))  # per joint: BVH rest directions -> SMPL rest directions
    for j in range(NUM_JOINTS):
        p = PARENTS[j]
        if j not in bvh_of:
            G[:, j] = G[:, p]
            R0[j] = R0[p]
            continue
        b = bvh_of[j]
        kids = effective_children(j)
        u = _unit(np.stack([J[c] - J[j] for c in kids])) if kids else None
        if kids and len(kids) >= 2 and np.linalg.matrix_rank(u, tol=1e-3) >= 2:
            w = np.ones(len(kids)) / len(kids)
            v = _unit(np.stack([pos[:, bvh_of[c]] - pos[:, b] for c in kids], axis=1))
            v_rest = _unit(np.stack([rest[bvh_of[c]] - rest[b] for c in kids]))
            G[:, j] = kabsch(u, v, w)
            R0[j] = kabsch(v_rest, u[None], w)[0]
        elif kids:
            c = kids[0]
            v = _unit(pos[:, bvh_of[c]] - pos[:, b])
            R0[j] = rotation_between(rest[bvh_of[c]] - rest[b], u[0])
            H = rot[:, b] @ R0[j].T
            G[:, j] = rotation_between(np.einsum("nij,j->ni", H, u[0]), v) @ H
        else:
            R0[j] = R0[p] if p >= 0 else np.eye(3)
            G[:, j] = rot[:, b] @ R0[j].T

    local = np.empty_like(G)
    local[:, 0] = G[:, 0]
    par = np.asarray(PARENTS[1:])
    local[:, 1:] = np.swapaxes(G[:, par], -1, -2) @ G[:, 1:]
    poses = matrix_to_axis_angle(local).reshape(N, NUM_JOINTS * 3)
    trans = scale * pos[:, bvh_of[0]] - J[0]
    missing = [n for i, n in enumerate(JOINT_NAMES) if i not in bvh_of]
    folded = [n for n in names if n not in joint_map]
    meta = dict(convention=convention, joint_map=dict(joint_map), missing_smpl_joints=missing,
                folded_bvh_joints=folded, scale_m_per_unit=float(scale), up=up.lower(),
                bvh_joints=len(names))
    return PoseSequence(poses=poses, trans=trans, fps=motion.fps, betas=None if betas is None else np.asarray(betas),
                        source=motion.source, meta=meta)


def _leg_length(J: np.ndarray, rest: np.ndarray, bvh_of: dict[int, int]) -> tuple[float, float]:
    """(body, skeleton) leg length hip->knee->ankle, averaged over the sides both have."""
    body_len, bvh_len = [], []
    for side in ("left", "right"):
        chain = [JOINT_INDEX[f"{side}_{n}"] for n in ("hip", "knee", "ankle")]
        if all(c in bvh_of for c in chain):
            body_len.append(sum(np.linalg.norm(J[a] - J[b]) for a, b in zip(chain, chain[1:])))
            bvh_len.append(sum(np.linalg.norm(rest[bvh_of[a]] - rest[bvh_of[b]]) for a, b in zip(chain, chain[1:])))
    if not body_len:  # no legs: compare pelvis-to-head heights instead
        h = JOINT_INDEX["head"]
        if h not in bvh_of:
            raise PoseSourceError("cannot scale the motion: the skeleton maps neither legs nor head")
        return float(np.linalg.norm(J[h] - J[0])), float(np.linalg.norm(rest[bvh_of[h]] - rest[bvh_of[0]]))
    if min(bvh_len) <= 0:
        raise PoseSourceError("cannot scale the motion: zero-length legs in the BVH rest pose")
    return float(np.mean(body_len)), float(np.mean(bvh_len))


LIMB_ROOT = {"left_elbow": "left_shoulder", "right_elbow": "right_shoulder",
             "left_wrist": "left_shoulder", "right_wrist": "right_shoulder",
             "left_knee": "left_hip", "right_knee": "right_hip",
             "left_ankle": "left_hip", "right_ankle": "right_hip"}
"""For ``origin="limb"``: each checked joint measured from the root of its limb."""


def direction_errors(seq: PoseSequence, motion: BvhMotion, body: BodyModel,
                     joints: tuple[str, ...] = CHECK_JOINTS, origin: str = "pelvis") -> np.ndarray:
    """(N, K) angles (degrees) between origin->joint in the retargeted SMPL body and in the BVH.

    The judge of a retarget by geometry: forward kinematics of the SMPL pose against the
    BVH's own joint positions, frame by frame. ``origin="pelvis"`` measures from the pelvis
    (exact only when both skeletons share proportions); ``origin="limb"`` from the shoulder or
    hip of the same limb, which is insensitive to torso proportions.
    """
    jm = seq.meta["joint_map"]
    inv = {s: motion.names.index(b) for b, s in jm.items()}
    _, pos = motion.global_transforms()
    if seq.meta.get("up") == "z":
        pos = pos @ Z_UP_TO_Y_UP.T
    posed = pose_body(body, seq.poses, seq.betas, seq.trans, with_vertices=False).joints
    errs = []
    for name in joints:
        base = "pelvis" if origin == "pelvis" else LIMB_ROOT[name]
        if name not in inv or base not in inv:
            continue
        a = _unit(posed[:, JOINT_INDEX[name]] - posed[:, JOINT_INDEX[base]])
        b = _unit(pos[:, inv[name]] - pos[:, inv[base]])
        errs.append(np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1, 1))))
    return np.stack(errs, axis=1)
