"""Small valid inputs for every reader, made on the spot: the seeds the mutators start from.

Each is as small as the reader allows (three frames, a 40-vertex body, an eight-vertex box), so
ten thousand mutated cases per reader run in minutes. The box meshes sit where the default
body's rest pose is, so scan readers get past their alignment check and fuzz what follows it.
"""
from __future__ import annotations

import copyreg
import io
import json
import pickle
import sys
import types
from contextlib import contextmanager

import numpy as np

from runtime.skeleton import NUM_JOINTS, PARENTS

FRAMES = 3
"""Frames of every motion seed."""


def tiny_body_arrays(rng: np.random.Generator | int = 0, V: int = 40, betas: int = 4, posedirs: bool = True
                     ) -> dict[str, np.ndarray]:
    """A random but valid SMPL-layout model: V vertices, 24 joints, SMPL's tree (and posedirs),
    from ``rng`` (a generator or a seed). The tests' small models are these too."""
    rng = np.random.default_rng(rng)
    w = rng.uniform(size=(V, NUM_JOINTS)) ** 4
    J = rng.uniform(size=(NUM_JOINTS, V))
    out = dict(v_template=rng.normal(scale=0.3, size=(V, 3)), shapedirs=rng.normal(scale=0.01, size=(V, 3, betas)),
               J_regressor=J / J.sum(1, keepdims=True), weights=w / w.sum(1, keepdims=True),
               kintree_table=np.stack([np.array(PARENTS) % 4294967296, np.arange(NUM_JOINTS)]),
               f=rng.integers(0, V, size=(2 * V, 3)))
    if posedirs:
        out["posedirs"] = rng.normal(scale=0.01, size=(V, 3, 207))
    return out


def bvh_text() -> str:
    """The bundled walk's hierarchy (31 joints, CMU MotionBuilder names) with its first frames."""
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    lines = DEFAULT_MOTION_PATH.read_text().splitlines()
    m = lines.index("MOTION")
    return "\n".join(lines[:m + 1] + [f"Frames: {FRAMES}", lines[m + 2]] + lines[m + 3:m + 3 + FRAMES]) + "\n"


def amass_arrays(layout: str, seed: int = 0) -> dict[str, np.ndarray]:
    """An AMASS file of ``layout`` (smplh (N, 156), smpl (N, 72), smplx with split arrays)."""
    rng = np.random.default_rng(seed)
    body = rng.normal(scale=0.3, size=(FRAMES, 66))
    out = dict(trans=rng.normal(size=(FRAMES, 3)), betas=rng.normal(size=16), gender=np.str_("female"))
    if layout == "smplh":
        out.update(poses=np.concatenate([body, rng.normal(size=(FRAMES, 90))], 1), mocap_framerate=np.array(120.0))
    elif layout == "smpl":
        out.update(poses=np.concatenate([body, np.zeros((FRAMES, 6))], 1), fps=np.array(30))
    else:
        out.update(poses=np.concatenate([body, np.zeros((FRAMES, 99))], 1), root_orient=body[:, :3],
                   pose_body=body[:, 3:], pose_hand=np.zeros((FRAMES, 90)), mocap_frame_rate=np.array(60.0),
                   surface_model_type=np.str_("smplx"))
    return out


def npz_bytes(arrays: dict, compressed: bool = False) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


class _Reduced:
    """Pickles as ``copy_reg._reconstructor(cls, object, None)`` plus a state dict, as SMPL's
    Python 2 files pickle chumpy and scipy objects, under the module and class name given."""

    def __init__(self, state: dict) -> None:
        self.state = state

    def __reduce_ex__(self, proto):
        return copyreg._reconstructor, (type(self), object, None), self.state


@contextmanager
def _stand_ins(*qualnames: str):
    """Classes importable as ``module.Name`` while pickling, removed again afterwards."""
    added, classes = [], []
    for q in qualnames:
        module, name = q.rsplit(".", 1)
        parts = module.split(".")
        for i in range(1, len(parts) + 1):  # the packages above it too, or pickle cannot import it
            m = ".".join(parts[:i])
            if m not in sys.modules:
                sys.modules[m] = types.ModuleType(m)
                added.append(m)
        cls = type(name, (_Reduced,), {"__module__": module, "__qualname__": name})
        setattr(sys.modules[module], name, cls)
        classes.append(cls)
    try:
        yield classes
    finally:
        for module in added:
            sys.modules.pop(module, None)


def smpl_pickle_bytes(arrays: dict) -> bytes:
    """``arrays`` the way SMPL v1.x writes them: chumpy ``Ch`` for the dense arrays, a scipy CSC
    matrix for J_regressor (written without chumpy or scipy installed)."""
    data = {"bs_style": "lbs", "bs_type": "lrotmin"}
    with _stand_ins("chumpy.ch.Ch", "scipy.sparse.csc_matrix.csc_matrix") as (Ch, Csc):
        for k, v in arrays.items():
            if k == "J_regressor":
                J = np.asarray(v)
                nz = J != 0
                data[k] = Csc({"data": J.T[nz.T], "indices": np.nonzero(nz.T)[1].astype(np.int32),
                               "indptr": np.concatenate([[0], np.cumsum(nz.sum(0))]).astype(np.int32),
                               "_shape": J.shape, "maxprint": 50})
            elif k in ("v_template", "shapedirs", "posedirs", "weights"):
                data[k] = Ch({"x": np.asarray(v), "_cache": {}, "_dirty_vars": set()})  # as chumpy pickles it
            else:
                data[k] = v
        return pickle.dumps(data, protocol=2)


def box(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) corners and (12, 3) outward triangles of the box from ``lo`` to ``hi``."""
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def mesh_bytes(vertices: np.ndarray, faces: np.ndarray, kind: str, encoding: str = "binary") -> bytes:
    import trimesh
    data = trimesh.Trimesh(vertices, faces, process=False).export(file_type=kind, **(
        {"encoding": encoding} if kind == "ply" else {}))
    return data.encode() if isinstance(data, str) else data


def body_box(body) -> tuple[np.ndarray, np.ndarray]:
    """The box around ``body`` in its rest pose (what the scan seeds show)."""
    from runtime.body import pose_body
    v = pose_body(body, np.zeros(72)).vertices[0]
    return box(v.min(0), v.max(0))


def scan_folder_files(body) -> dict[str, bytes]:
    """A ``folder`` dataset: a binary PLY with npz parameters, an OBJ with JSON ones, an ASCII PLY
    with a pickled dict, and a ground-truth mesh."""
    v, f = body_box(body)
    params = dict(pose=np.zeros(72), betas=np.zeros(10), trans=np.zeros(3))
    return {
        "scans/000000.ply": mesh_bytes(v, f, "ply"),
        "scans/000000.npz": npz_bytes({**params, "sequence": np.str_("walk"), "frame": np.int64(0)}),
        "scans/000001.obj": mesh_bytes(v, f, "obj"),
        "scans/000001.json": json.dumps({"global_orient": [0.0] * 3, "body_pose": [0.0] * 69, "transl": [0.0] * 3,
                                         "betas": [0.0] * 10, "frame": 1}).encode(),
        "scans/000002.ply": mesh_bytes(v, f, "ply", "ascii"),
        "scans/000002.pkl": pickle.dumps({k: a for k, a in params.items()}, protocol=2),
        "gt/000000.ply": mesh_bytes(v, f, "ply"),
    }


def clothseq_files(body) -> dict[str, bytes]:
    """A ClothSeq sequence of two scans and its registrations."""
    v, f = body_box(body)
    reg = dict(betas=np.zeros(10), thetas=np.zeros((2, 72)), trans=np.zeros((2, 3)))
    return {"scans/frame_0000.obj": mesh_bytes(v, f, "obj"), "scans/frame_0001.obj": mesh_bytes(v, f, "obj"),
            "smpl_registrations.npz": npz_bytes(reg)}


def cape_files(body) -> dict[str, bytes]:
    """Two CAPE frames on ``body`` (its vertex count; the tiny body keeps them small)."""
    from runtime.body import pose_body
    out = {}
    for k in range(2):
        pose = np.zeros(72)
        pose[3 * 18 + 2] = 0.3 * k  # an elbow bends
        v = pose_body(body, pose, trans=[0.0, 0.0, 0.1]).vertices[0]
        out[f"longshort_ATUsquat.{k:06d}.npz"] = npz_bytes(dict(v_posed=v, pose=pose, transl=np.array([0, 0, 0.1])))
    return out


def native_message(seed: int = 0) -> dict:
    """A full native-protocol message: pose (72), trans (3), betas (10), t."""
    rng = np.random.default_rng(seed)
    return {"pose": rng.normal(scale=0.2, size=72).round(6).tolist(), "trans": [0.1, 0.9, -0.2],
            "betas": rng.normal(size=10).round(4).tolist(), "t": 0.5}


VMC_BONES = ("Hips", "Spine", "Chest", "Neck", "Head", "LeftUpperArm", "RightLowerLeg", "LeftHand")


def vmc_bundle(t: float = 0.5, bones: tuple[str, ...] = VMC_BONES) -> bytes:
    """One VMC frame as OSC: a bundle of Root/Pos, Bone/Pos for ``bones`` and T."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import build_msg
    b = OscBundleBuilder(IMMEDIATELY)
    b.add_content(build_msg("/VMC/Ext/Root/Pos", ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    for i, bone in enumerate(bones):
        b.add_content(build_msg("/VMC/Ext/Bone/Pos", [bone, 0.0, 0.9 if bone == "Hips" else 0.1, 0.0,
                                                      0.1 * (i % 3), 0.0, 0.0, 1.0]))
    b.add_content(build_msg("/VMC/Ext/T", [float(t)]))
    return b.build().dgram


def profile_bytes() -> bytes:
    """A small but real subject profile: a tiny Neural-GIF model exported as ``ngif train`` does."""
    import tempfile
    from pathlib import Path

    from training.export.profile import export_untrained
    from training.model.config import MLPConfig, ModelConfig
    tiny = MLPConfig(width=8, depth=1)
    cfg = ModelConfig(weights_net=tiny, deform_net=tiny, sdf_net=tiny, normal_net=tiny, weights_freqs=1,
                      deform_freqs=1, sdf_freqs=1, normal_freqs=1)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "subject.ngif"
        export_untrained(cfg, path, {"name": "fuzz", "bounds": {"margin": 0.3}, "training_poses": ["0123456789abcdef"]})
        return path.read_bytes()
