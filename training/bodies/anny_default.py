"""Bake the license-free default body from anny's MakeHuman (CC0) data into the SMPL ``.npz`` layout.

anny's ``cmu_mb`` rig has 31 bones with CMU MotionBuilder names; they fold onto SMPL's 24
joints by :data:`ANNY_BONE_TO_SMPL`. anny's world is Z-up with an A-pose rest; we turn it to
Y-up facing +Z and re-pose the arms to SMPL's T-pose (arms along +-X, palms down, thumbs
forward). A PCA over sampled phenotypes (gender, age, muscle, weight, height, proportions)
gives the shape space, and a non-negative joint regressor is fitted so that
``J_regressor @ vertices`` finds the joints for every shape. Needs torch and anny; the
runtime reads only the baked file.
"""
from __future__ import annotations

import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from runtime.body.lbs import skin_points
from runtime.body.model import DEFAULT_BODY_PATH, BodyModel, body_model_from_arrays, save_body_model
from runtime.body.rotations import axis_angle_to_matrix, rotation_between
from runtime.skeleton import JOINT_INDEX, JOINT_NAMES, NUM_JOINTS, PARENTS, Z_UP_TO_Y_UP

ANNY_BONE_TO_SMPL: dict[str, str] = {
    "Hips": "pelvis", "LHipJoint": "pelvis", "RHipJoint": "pelvis",
    "LowerBack": "spine1", "Spine": "spine2", "Spine1": "spine3",
    "Neck": "neck", "Neck1": "neck", "Head": "head",
    **{f"{S}UpLeg": f"{s}_hip" for S, s in (("Left", "left"), ("Right", "right"))},
    **{f"{S}Leg": f"{s}_knee" for S, s in (("Left", "left"), ("Right", "right"))},
    **{f"{S}Foot": f"{s}_ankle" for S, s in (("Left", "left"), ("Right", "right"))},
    **{f"{S}ToeBase": f"{s}_foot" for S, s in (("Left", "left"), ("Right", "right"))},
    **{f"{S}Shoulder": f"{s}_collar" for S, s in (("Left", "left"), ("Right", "right"))},
    **{f"{S}Arm": f"{s}_shoulder" for S, s in (("Left", "left"), ("Right", "right"))},
    **{f"{S}ForeArm": f"{s}_elbow" for S, s in (("Left", "left"), ("Right", "right"))},
    **{f"{S}Hand": f"{s}_wrist" for S, s in (("Left", "left"), ("Right", "right"))},
    # The palm moves with the wrist; thumb and fingers with SMPL's hand joint.
    **{f"{S}FingerBase": f"{s}_wrist" for S, s in (("Left", "left"), ("Right", "right"))},
    **{f"{S[0]}Thumb": f"{s}_hand" for S, s in (("Left", "left"), ("Right", "right"))},
    **{f"{S}HandFinger1": f"{s}_hand" for S, s in (("Left", "left"), ("Right", "right"))},
}
"""Which SMPL joint each anny ``cmu_mb`` bone's skinning weight goes to."""

SMPL_JOINT_AT_BONE_HEAD: dict[str, str] = {
    "pelvis": "Hips", "spine1": "LowerBack", "spine2": "Spine", "spine3": "Spine1",
    "neck": "Neck", "head": "Head",
    **{f"{s}_{j}": f"{S}{b}" for S, s in (("Left", "left"), ("Right", "right"))
       for j, b in (("hip", "UpLeg"), ("knee", "Leg"), ("ankle", "Foot"), ("foot", "ToeBase"),
                    ("collar", "Shoulder"), ("shoulder", "Arm"), ("elbow", "ForeArm"),
                    ("wrist", "Hand"), ("hand", "HandFinger1"))},
}
"""Where each SMPL joint sits: the head of this anny bone."""

# anny is Z up, facing -Y; Z_UP_TO_Y_UP turns it to ours, Y up, facing +Z.

PELVIS_REST = np.array([0.0, -0.2233, 0.0282])
"""Where the mean body's pelvis joint is put: about where SMPL's neutral template has it, so
AMASS-style root translations place this body as they place SMPL."""


@dataclass(frozen=True)
class BakeConfig:
    """Settings of the default-body bake."""

    samples: int = 200
    """Phenotypes sampled for the shape PCA."""
    num_betas: int = 10
    """Shape directions kept (SMPL has 10)."""
    age_range: tuple[float, float] = (0.42, 0.85)
    """anny's age parameter range sampled (0.5 = 25 years, 1 = 90): adults only, as SMPL."""
    height_range: tuple[float, float] = (0.3, 0.7)
    """anny's height parameter range sampled; its extremes make 1.1 m and 2.4 m adults."""
    regressor_vertices: int = 400
    """Candidate vertices per joint for the joint regressor."""
    seed: int = 0
    """Seed of the phenotype sampler."""


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    return axis_angle_to_matrix(np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis) * angle)


def _rigid(R: np.ndarray, pivot_from: np.ndarray, pivot_to: np.ndarray) -> np.ndarray:
    """4x4 that rotates by R about ``pivot_from`` and moves that point to ``pivot_to``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = pivot_to - R @ pivot_from
    return T


def tpose_transforms(joints: np.ndarray, thumbs: np.ndarray) -> np.ndarray:
    """Per-joint rigid transforms (24, 4, 4) taking anny's A-pose (Y-up) to SMPL's T-pose.

    Each arm is straightened along +-X: the upper arm and forearm by the smallest rotation, the
    forearm also twisted about its axis so the thumb points forward (+Z) and the palm down, then
    the hand aligned with the forearm. Legs, spine and collars keep anny's rest.
    ``joints`` (24, 3); ``thumbs`` (2, 3) thumb-base positions, left then right.
    """
    G = np.tile(np.eye(4), (NUM_JOINTS, 1, 1))
    for side, sign, thumb in (("left", 1.0, thumbs[0]), ("right", -1.0, thumbs[1])):
        sh, el, wr, hd = (JOINT_INDEX[f"{side}_{n}"] for n in ("shoulder", "elbow", "wrist", "hand"))
        d = np.array([sign, 0.0, 0.0])
        R1 = rotation_between(joints[el] - joints[sh], d)
        G[sh] = _rigid(R1, joints[sh], joints[sh])
        elbow = joints[sh] + R1 @ (joints[el] - joints[sh])
        R2 = rotation_between(R1 @ (joints[wr] - joints[el]), d) @ R1
        t = R2 @ (thumb - joints[wr])
        t -= d * (t @ d)
        twist = np.arctan2(np.cross(t, [0.0, 0.0, 1.0]) @ d, t[2])
        R2 = _rot_about(d, twist) @ R2
        G[el] = _rigid(R2, joints[el], elbow)
        wrist = elbow + R2 @ (joints[wr] - joints[el])
        R3 = rotation_between(R2 @ (joints[hd] - joints[wr]), d) @ R2
        G[wr] = G[hd] = _rigid(R3, joints[wr], wrist)
    return G


def _fit_regressor(verts: np.ndarray, joints: np.ndarray, weights: np.ndarray, k: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Non-negative, sum-to-one joint regressor (24, V) fitted over shape samples.

    verts (S, V, 3), joints (S, 24, 3). Candidates for joint j: the ``k`` vertices nearest to it
    (in the mean shape) among those skinned to j or its parent. Returns it and the per-joint
    RMS error (m).
    """
    from scipy.optimize import nnls

    S, V, _ = verts.shape
    mean_v, mean_j = verts.mean(0), joints.mean(0)
    reg = np.zeros((NUM_JOINTS, V))
    rms = np.zeros(NUM_JOINTS)
    for j in range(NUM_JOINTS):
        near = weights[:, j] + (weights[:, PARENTS[j]] if PARENTS[j] >= 0 else 0.0)
        cand = np.flatnonzero(near > 0.05)
        dist = np.linalg.norm(mean_v[cand] - mean_j[j], axis=1)
        cand = cand[np.argsort(dist)[:k]]
        A = verts[:, cand, :].transpose(0, 2, 1).reshape(S * 3, len(cand))
        b = joints[:, j, :].reshape(S * 3)
        lam = 10.0  # sum-to-one row, weighted so it holds to ~1e-4
        A_aug = np.vstack([A, lam * np.ones((1, len(cand)))])
        b_aug = np.concatenate([b, [lam]])
        w, _ = nnls(A_aug, b_aug, maxiter=50 * len(cand))
        w /= w.sum()
        reg[j, cand] = w
        rms[j] = np.sqrt(np.mean((A @ w - b) ** 2))
    return reg, rms


def bake_default_body(cfg: BakeConfig = BakeConfig(), out: Path = DEFAULT_BODY_PATH,
                      progress: bool = True) -> BodyModel:
    """Run the whole bake and write ``out`` (``.npz``) and its provenance file beside it."""
    import torch
    import anny
    from tqdm import tqdm

    torch.set_flush_denormal(True)
    t0 = time.time()
    model = anny.Anny(rig="cmu_mb")
    labels = list(model.phenotype_labels)
    bones = list(model.bone_labels)
    missing = sorted(set(ANNY_BONE_TO_SMPL) ^ set(bones))
    if missing:
        raise RuntimeError(f"anny's cmu_mb rig differs from the expected one: {missing}")

    # Skinning weights of anny's 31 bones merged onto SMPL's 24 joints.
    idx = model.vertex_bone_indices.cpu().numpy()
    wts = model.vertex_bone_weights.cpu().double().numpy()
    bone_to_joint = np.array([JOINT_INDEX[ANNY_BONE_TO_SMPL[b]] for b in bones])
    V = idx.shape[0]
    W = np.zeros((V, NUM_JOINTS))
    np.add.at(W, (np.repeat(np.arange(V), idx.shape[1]), bone_to_joint[idx.reshape(-1)]), wts.reshape(-1))
    W /= W.sum(1, keepdims=True)
    faces = model.get_triangular_faces().cpu().numpy().astype(np.int64)

    rng = np.random.default_rng(cfg.seed)
    phen = rng.uniform(0.0, 1.0, size=(cfg.samples, len(labels)))
    phen[:, labels.index("age")] = rng.uniform(*cfg.age_range, size=cfg.samples)
    phen[:, labels.index("height")] = rng.uniform(*cfg.height_range, size=cfg.samples)
    phen[0] = 0.5  # the neutral body is always in the sample
    head_idx = np.array([bones.index(SMPL_JOINT_AT_BONE_HEAD[n]) for n in JOINT_NAMES])
    thumb_idx = np.array([bones.index("LThumb"), bones.index("RThumb")])

    verts = np.empty((cfg.samples, V, 3))
    joints = np.empty((cfg.samples, NUM_JOINTS, 3))
    batch = 20
    with torch.no_grad():
        for s in tqdm(range(0, cfg.samples, batch), desc="anny shapes", unit="batch", disable=not progress):
            p = torch.as_tensor(phen[s:s + batch], dtype=torch.float64)
            o = model(phenotype_kwargs={lab: p[:, i].to(model.dtype) for i, lab in enumerate(labels)})
            rv = o["rest_vertices"].double().cpu().numpy() @ Z_UP_TO_Y_UP.T
            heads = o["rest_bone_heads"].double().cpu().numpy() @ Z_UP_TO_Y_UP.T
            for b in range(rv.shape[0]):
                J = heads[b, head_idx]
                G = tpose_transforms(J, heads[b, thumb_idx])
                verts[s + b] = skin_points(rv[b][None], W, G[None])[0]
                joints[s + b] = np.einsum("jik,jk->ji", G[:, :3, :3], J) + G[:, :3, 3]

    heights = verts[:, :, 1].max(1) - verts[:, :, 1].min(1)
    shift = PELVIS_REST - joints[:, 0].mean(0)
    verts += shift
    joints += shift

    # Shape space: PCA of the T-posed sample, scaled so betas ~ N(0, 1) over the population.
    X = verts.reshape(cfg.samples, -1)
    mean = X.mean(0)
    U, sing, Vt = np.linalg.svd(X - mean, full_matrices=False)
    std = sing / np.sqrt(cfg.samples - 1)
    nb = cfg.num_betas
    shapedirs = (Vt[:nb] * std[:nb, None]).T.reshape(V, 3, nb)
    explained = float((std[:nb] ** 2).sum() / (std ** 2).sum())
    betas = (X - mean) @ Vt[:nb].T / std[:nb]
    recon = mean + (betas * std[:nb]) @ Vt[:nb]
    recon_err_mm = float(np.linalg.norm((recon - X).reshape(cfg.samples, V, 3), axis=-1).mean() * 1000)
    # Linear map phenotype -> betas, so named subjects can be asked for by phenotype.
    P = np.hstack([phen, np.ones((cfg.samples, 1))])
    phen_to_betas, *_ = np.linalg.lstsq(P, betas, rcond=None)

    reg, rms = _fit_regressor(verts, joints, W, cfg.regressor_vertices)
    v_template = mean.reshape(V, 3)

    kt = np.stack([np.asarray(PARENTS), np.arange(NUM_JOINTS)])
    arrays = dict(v_template=v_template, shapedirs=shapedirs, J_regressor=reg, weights=W,
                  kintree_table=kt, f=faces)
    body = body_model_from_arrays(arrays, source=str(out))
    import anny as _anny
    meta = {
        "name": "ngif-default-body",
        "version": 1,
        "generator": "ngif body bake-default",
        "anny_version": getattr(_anny, "__version__", "?"),
        "anny_rig": "cmu_mb",
        "anny_topology": "anny (MakeHuman-derived, CC0)",
        "license": "CC0-1.0 (MakeHuman/MPFB2 assets via anny); anny's code is Apache-2.0",
        "config": asdict(cfg),
        "phenotype_labels": labels,
        "explained_variance": explained,
        "pca_reconstruction_error_mm": recon_err_mm,
        "joint_regressor_rms_mm": {n: round(float(r) * 1000, 3) for n, r in zip(JOINT_NAMES, rms)},
        "sample_height_m": {"min": float(heights.min()), "mean": float(heights.mean()), "max": float(heights.max())},
        "python": platform.python_version(),
        "seconds": round(time.time() - t0, 1),
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_body_model(body, out, meta=meta,
                    extra={"phenotype_to_betas": phen_to_betas.astype(np.float32),
                           "phenotype_labels": np.asarray(labels)})
    _write_provenance(out.with_suffix(".PROVENANCE.md"), meta, body)
    return body


def _write_provenance(path: Path, meta: dict, body: BodyModel) -> None:
    rms = meta["joint_regressor_rms_mm"]
    path.write_text(f"""# {path.name.replace('.PROVENANCE.md', '.npz')}: provenance and licence

The project's default body, in SMPL's `.npz` layout (24 SMPL joints, SMPL parents, T-pose,
Y up, metres), made without any SMPL data.

- Source: the PyPI package `anny` {meta['anny_version']} (NAVER Corp.; code Apache-2.0), its
  `anny` topology and `cmu_mb` rig, which are built from MakeHuman / MPFB2 assets released
  under CC0 1.0. anny's SMPL / SMPL-X topologies (non-commercial) are not used.
- Licence of this file: CC0 1.0 (the MakeHuman-derived geometry); the bake script is part of
  this project.
- Regenerate: `ngif body bake-default` (needs `pip install -e '.[bake]'`; first run ~1-2 min).

## What the bake did
- {body.num_vertices} vertices, {len(body.faces)} triangles; anny's 31 bones folded onto SMPL's
  24 joints (`training/bodies/anny_default.py: ANNY_BONE_TO_SMPL`).
- Turned from anny's Z-up world to Y-up facing +Z; arms re-posed from anny's A-pose to a T-pose
  (along +-X, palms down, thumbs forward); legs, spine and collars as anny has them.
- Shape space: PCA over {meta['config']['samples']} sampled phenotypes
  ({', '.join(meta['phenotype_labels'])}; adult ages), {body.num_betas} directions scaled to unit
  variance, explaining {meta['explained_variance'] * 100:.3f}% of the variance (mean
  reconstruction error {meta['pca_reconstruction_error_mm']:.2f} mm).
  `phenotype_to_betas` (7 x {body.num_betas}) maps [phenotype, 1] to betas.
- Joint regressor: non-negative, rows summing to 1, fitted over the sampled shapes;
  RMS error per joint (mm) between {min(rms.values()):.2f} and {max(rms.values()):.2f}.
- No pose correctives (`posedirs`): MakeHuman has none.
""")


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="ngif body bake-default", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_BODY_PATH, help="output .npz (default: %(default)s)")
    ap.add_argument("--samples", type=int, default=BakeConfig.samples, help="phenotype samples for the PCA")
    ap.add_argument("--betas", type=int, default=BakeConfig.num_betas, help="shape directions kept")
    a = ap.parse_args(argv)
    bake_default_body(BakeConfig(samples=a.samples, num_betas=a.betas), out=a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
