"""AMASS-style ``.npz`` motion files: SMPL+H (N, 156), plain SMPL (N, 72), SMPL-X (N, 165) and the
body joints alone (N, 66).

Body joints 0-21 come from the file; SMPL's hand joints 22-23 are set to zero (never
``poses[:, :72]``, which would take finger joints). AMASS is Z-up: we turn it to Y-up on the
way in and back on the way out, so files we write are read by AMASS tools as AMASS files.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from runtime.body.lbs import shape_body
from runtime.body.model import DEFAULT_BODY_PATH, SMPL_SHAPE_SPACE, BodyModel, load_body_model
from runtime.fileio import float_array, is_number, one_value, read_npz, save_npz
from runtime.poses.frame import (PoseSourceWarning, MAX_BETA, TO_Y_UP, PoseSequence, PoseSourceError, check_pose_arrays, check_up,
                                 rotate_world)
from runtime.skeleton import NUM_BODY_JOINTS, POSE_DIM, Z_UP_TO_Y_UP
FPS_KEYS = ("mocap_framerate", "mocap_frame_rate", "fps")
LAYOUTS = {66: "body", 72: "smpl", 156: "smplh", 165: "smplx"}
"""Width of ``poses`` -> layout name (``body``: the root and 21 body joints that SMPL, SMPL+H and
SMPL-X share, without hands, as tools that drop the hands write them)."""
SURFACE_MODELS = {"smpl": "smpl", "smplh": "smplh", "smpl+h": "smplh", "smplx": "smplx", "smpl-x": "smplx"}
"""AMASS's ``surface_model_type`` -> layout name."""


TRANS_KEYS = ("trans", "transl")
"""The root translation: AMASS's name, and SMPL-X's (``transl``, as its tools and many fitters save it)."""
MOTION_KEYS = ("poses", "poses_smpl", "root_orient", "pose_body", *TRANS_KEYS, "betas", "num_betas", "up", *FPS_KEYS,
               "betas_smplx", "betas_body", "betas_body_space")
"""The members ``load_amass`` reads (and checks); any others are never opened."""
METADATA_KEYS = ("gender", "surface_model_type", "pose_jaw", "pose_eye")
"""Members read as metadata (left out when pickled): the subject's gender, and what tells an SMPL-X
file whose poses are split (``root_orient`` + ``pose_body``) from an SMPL+H one."""


def npz_names(path: Path) -> list[str]:
    """The array names of an ``.npz`` (for messages; [] when it cannot be listed)."""
    import zipfile
    try:
        with zipfile.ZipFile(path) as zf:
            return sorted(n[:-4][:40] for n in zf.namelist() if n.endswith(".npy"))[:20]
    except (OSError, zipfile.BadZipFile, ValueError):
        return []


def _betas(value: np.ndarray, frames: int, path: Path) -> np.ndarray:
    """A subject's shape: (n,), or (1, n), or the same row repeated for every frame (N, n)."""
    b = float_array(value, f"{path}: betas", PoseSourceError, max_abs=MAX_BETA)
    if b.ndim == 2 and b.shape[0] == 1:
        b = b[0]
    elif b.ndim == 2 and b.shape[0] == frames and frames > 0:
        if not np.allclose(b, b[:1], atol=1e-6):
            raise PoseSourceError(f"{path}: betas: a shape per frame ({b.shape}) that changes over the motion; "
                                  "expected one body shape (n,) for the whole motion")
        b = b[0]
    if b.ndim != 1:
        raise PoseSourceError(f"{path}: betas: expected one body shape (n,), got shape {b.shape}")
    return b


def _which_body(body: BodyModel | None) -> str:
    """The body a motion is read for, as messages name it."""
    return "the default body" if body is None or body.source == str(DEFAULT_BODY_PATH) else f"the body {body.source}"


def _pelvis(body: BodyModel | None, betas: np.ndarray | None) -> np.ndarray:
    body = body if body is not None else load_body_model()
    return shape_body(body, betas)[1][0, 0]


def load_amass(path: str | Path, fps: float | None = None, body: BodyModel | None = None,
               up: str = "auto") -> PoseSequence:
    """Read an AMASS-layout ``.npz`` into a Y-up PoseSequence, resampled to ``fps`` if given.

    ``body`` gives the rest pelvis the world turn pivots about (default body when None). ``up``:
    the file's up axis (``y``, ``z``, ``-y``, ``-z``); ``auto`` reads its ``up`` key, else Z as
    AMASS (a Y-up SMPL file of another tool, without the key, needs ``y``).
    """
    up = check_up(up, str(path))
    path = Path(path)
    # only the members the motion needs: AMASS's SMPL-X archives also hold metadata such as
    # markers_latent_vids, a pickled dict, which is never read (let alone unpickled)
    # a pickled gender (an object array) is never loaded: metadata only, left out
    data = read_npz(path, PoseSourceError, keys=(*MOTION_KEYS, *METADATA_KEYS), skip_objects=METADATA_KEYS)
    return sequence_from_arrays(data, path, fps=fps, body=body, up=up)


AIST_FPS = 60.0
"""AIST++'s motions are 60 frames a second (its files do not say)."""


def load_motion_pickle(path: str | Path, fps: float | None = None, body: BodyModel | None = None,
                       up: str = "auto") -> PoseSequence:
    """Read a ``.pkl`` of SMPL motion into a Y-up PoseSequence: AIST++'s (``smpl_poses`` (N, 72),
    ``smpl_trans`` (N, 3) in its units and ``smpl_scaling``, which divides them to metres; 60 fps),
    or a dict with AMASS's names (``poses``, ``trans``, a frame rate). Unpickled by the restricted
    unpickler of SMPL's model files (numpy arrays, numbers, strings, lists and dicts, and the
    stand-ins SMPL's files need: a pickle that names anything else is refused, nothing in it runs).
    Without an ``up`` key the up axis is the one the body stands along over the motion (AIST++ is
    Y up), not AMASS's Z."""
    from runtime.body.smpl_pickle import SmplPickleError, load_smpl_pickle
    up = check_up(up, str(path))
    path = Path(path)
    try:
        raw = load_smpl_pickle(path, what="motion")
    except SmplPickleError as e:
        raise PoseSourceError(str(e)) from None
    data = {k: v for k, v in raw.items() if k in (*MOTION_KEYS, *METADATA_KEYS)}
    if "smpl_poses" in raw:  # AIST++
        if "smpl_trans" not in raw:
            raise PoseSourceError(f"{path}: AIST++'s smpl_poses without smpl_trans; keys: "
                                  f"{', '.join(sorted(raw))[:200]}")
        scale = float_array(raw.get("smpl_scaling", 1.0), f"{path}: smpl_scaling", PoseSourceError).reshape(-1)
        if scale.size != 1 or not scale[0] > 0:
            raise PoseSourceError(f"{path}: smpl_scaling: expected one positive number, got {scale[:4].tolist()}")
        data["poses"] = raw["smpl_poses"]
        trans = float_array(raw["smpl_trans"], f"{path}: smpl_trans", PoseSourceError, finite=False)
        data["trans"] = trans / scale[0]
        if not any(k in data for k in FPS_KEYS):
            data["fps"] = AIST_FPS
    elif "poses" not in data and not ("root_orient" in data and "pose_body" in data):
        raise PoseSourceError(f"{path}: not a motion pickle: expected AIST++'s smpl_poses / smpl_trans or "
                              f"AMASS's poses / trans; keys: {', '.join(map(str, sorted(raw)))[:200] or 'none'}")
    for k in METADATA_KEYS:  # metadata as the .npz reader takes it: strings and arrays, not other objects
        if k in data and not isinstance(data[k], (str, bytes, np.ndarray)):
            del data[k]
    arrays = {}
    for k, v in data.items():
        try:
            arrays[k] = np.asarray(v)
        except (ValueError, TypeError) as e:  # a ragged list (two actors of different lengths)
            raise PoseSourceError(f"{path}: {k}: not an array ({str(e)[:80]})") from None
    try:
        return sequence_from_arrays(arrays, path, fps=fps, body=body, up=up, default_up="body", names=sorted(raw))
    except PoseSourceError as e:
        if "smpl_poses" not in raw:
            raise
        # the messages name AMASS's arrays; an AIST++ file holds them as smpl_poses / smpl_trans
        msg = str(e).replace(f"{path}: poses", f"{path}: smpl_poses").replace(f"{path}: trans", f"{path}: smpl_trans")
        raise PoseSourceError(msg) from None


def sequence_from_arrays(data: dict, path: Path, fps: float | None = None, body: BodyModel | None = None,
                         up: str = "auto", default_up: str = "z", names: list[str] | None = None) -> PoseSequence:
    """The PoseSequence of a motion's arrays under AMASS's names (``data``, as read from the file),
    turned to Y up. ``default_up``: the up axis of a file without an ``up`` key when ``up`` is
    ``auto``: ``z`` (AMASS's, with a warning where the body stands otherwise) or ``body`` (the axis
    the body stands along over the motion). ``names``: the file's arrays, for messages (default: an
    ``.npz``'s members)."""

    def listed() -> str:  # for messages only (an .npz's members are listed by opening it again)
        return ", ".join(npz_names(path) if names is None else names) or "none"
    meta = {k: data.pop(k) for k in METADATA_KEYS if k in data}

    def floats(key: str) -> np.ndarray:  # NaN/inf are checked below, with the frame they are at
        return float_array(data[key], f"{path}: {key}", PoseSourceError, finite=False)

    layout = None
    if "poses" in data:
        poses = floats("poses")
        if poses.ndim == 3 and poses.shape[2] == 3 and 3 * poses.shape[1] in LAYOUTS:  # (N, joints, 3) axis-angle
            poses = poses.reshape(len(poses), -1)
        if poses.ndim != 2 or poses.shape[1] not in LAYOUTS:
            raise PoseSourceError(f"{path}: poses: expected axis-angle (N, 66), (N, 72), (N, 156) or (N, 165) "
                                  f"(or (N, 22/24/52/55, 3)), got {poses.shape}")
        layout = LAYOUTS[poses.shape[1]]
        # Plain SMPL files have SMPL's own hand joints 22-23; the wider layouts have fingers there.
        body_pose = poses if layout == "smpl" else poses[:, :3 * NUM_BODY_JOINTS]
    if "root_orient" in data and "pose_body" in data:
        # SMPL-X files carry both; the split arrays are the authoritative ones.
        root, pb = floats("root_orient"), floats("pose_body")
        if root.ndim != 2 or root.shape[1] != 3 or pb.shape != (root.shape[0], 63):
            raise PoseSourceError(f"{path}: root_orient/pose_body: expected (N, 3) and (N, 63), "
                                  f"got {root.shape} and {pb.shape}")
        layout, body_pose = layout or _split_layout(path, meta), np.concatenate([root, pb], axis=1)
    if layout is None:
        raise PoseSourceError(f"{path}: missing 'poses' (or 'root_orient' + 'pose_body'); arrays: {listed()}")
    if "poses_smpl" in data:  # ours (ngif motion convert): the SMPL pose whole, SMPL's hand joints too
        exact = floats("poses_smpl")
        if exact.shape != (body_pose.shape[0], POSE_DIM):
            raise PoseSourceError(f"{path}: poses_smpl: expected ({body_pose.shape[0]}, {POSE_DIM}), got {exact.shape}")
        body_pose = exact
    N = body_pose.shape[0]
    full = np.zeros((N, POSE_DIM))
    full[:, :body_pose.shape[1]] = body_pose

    trans_key = next((k for k in TRANS_KEYS if k in data), None)
    if trans_key is None:
        raise PoseSourceError(f"{path}: missing 'trans' (the root's translation, (N, 3) metres); arrays: {listed()}")
    trans = floats(trans_key)
    check_pose_arrays(full, trans, f"{path}")

    rate_key = next((k for k in FPS_KEYS if k in data), None)
    if rate_key is None:
        how = ("d = pickle.load(open(f, 'rb')); d['fps'] = 30.0; pickle.dump(d, open(f, 'wb'))"
               if path.suffix.lower() == ".pkl" else "d = dict(np.load(f)); d['mocap_framerate'] = 30.0; np.savez(f, **d)")
        raise PoseSourceError(f"{path}: no frame rate (expected one of {', '.join(FPS_KEYS)}; add the source's, e.g. "
                              f"in Python: {how})")
    if np.asarray(data[rate_key]).dtype == bool:
        raise PoseSourceError(f"{path}: {rate_key}: expected frames a second, got a boolean")
    rate = floats(rate_key).reshape(-1)
    if rate.size != 1:
        raise PoseSourceError(f"{path}: {rate_key}: expected one number, got shape {data[rate_key].shape}")
    rate = float(rate[0])
    betas = _betas(data["betas"], N, path) if "betas" in data else None
    if betas is not None and "num_betas" in data:  # how many of the (16) betas the shape has; 0: none given
        k = one_value(data["num_betas"], f"{path}: num_betas", PoseSourceError)
        if not is_number(k) or not math.isfinite(k) or k != int(k) or k < 0:
            raise PoseSourceError(f"{path}: num_betas: expected a count of betas (0 or more), got {k!r}")
        betas = betas[:int(k)] if k else None  # more than the file holds: all of them
    gender = str(one_value(meta["gender"], f"{path}: gender", PoseSourceError)) if "gender" in meta else None
    if gender is not None:  # metadata printed and written back: no terminal escapes, no megabyte of it
        gender = "".join(c for c in gender if c.isprintable())[:40]
    kept = {}
    if "betas_smplx" in data:  # ours (ngif motion convert of an SMPL-X source): kept for the next convert
        kept["betas_smplx"] = float_array(data["betas_smplx"], f"{path}: betas_smplx", PoseSourceError,
                                          ndim=1, max_abs=MAX_BETA)
    import warnings
    if layout == "smplx" and betas is not None:
        # SMPL-X's shape space is not SMPL's: posing the SMPL-format body with them makes another shape
        # (a profile that takes betas) and moves the pivot of the turn to Y up
        if np.any(betas != 0):
            warnings.warn(f"{path}: its betas are SMPL-X's, which the SMPL-format body does not share: not "
                          "applied (the body's own shape is used; ngif motion convert keeps them as betas_smplx)",
                          PoseSourceWarning, stacklevel=3)
        kept["betas_smplx"], betas = betas, None
    # (the body's shape space only where there are betas to weigh: it hashes the body's directions)
    space = (body if body is not None else load_body_model()).shape_space \
        if betas is not None or "betas_body" in data else None
    if betas is not None and space != SMPL_SHAPE_SPACE:
        # SMPL's and SMPL+H's betas (AMASS's) on a body whose shape directions are its own (the default
        # body's): another shape, and the turn to Y up about that shape's pelvis put the drawn body up
        # to 24 cm above or below the floor. Kept for ngif motion convert, which writes them back.
        if np.any(betas != 0):
            warnings.warn(f"{path}: its betas are {'SMPL' if layout == 'smpl' else 'SMPL+H'}'s shape space, which "
                          f"{_which_body(body)} does not share: not applied (the body's own shape is used; "
                          "with an SMPL-format body they are; ngif motion convert keeps them)",
                          PoseSourceWarning, stacklevel=3)
        kept["betas_smplh"], betas = betas, None
    if "betas_body" in data:  # ours: the shape of a body whose shape space is not SMPL's (see save_amass)
        own = float_array(data["betas_body"], f"{path}: betas_body", PoseSourceError, ndim=1, max_abs=MAX_BETA)
        of = str(one_value(data["betas_body_space"], f"{path}: betas_body_space", PoseSourceError)) \
            if "betas_body_space" in data else "?"
        if of == space:
            betas = own
        else:
            if np.any(own != 0):
                warnings.warn(f"{path}: its betas_body are the shape space of {of!r}, which "
                              f"{_which_body(body)} does not share: not applied", PoseSourceWarning, stacklevel=3)
            kept["betas_body"], kept["betas_body_space"] = own, of
    up_from = "given"
    if up == "auto" and "up" in data:
        up, up_from = str(one_value(data["up"], f"{path}: up", PoseSourceError)).lower(), "file"
    elif up == "auto" and default_up == "body":
        up, up_from = _body_up(path, full), "the body's own up over the motion"
    elif up == "auto":
        up, up_from = "z", "no 'up' key: AMASS's"
        _warn_if_lying(path, full)
    _warn_if_not_metres(path, trans)

    if up not in TO_Y_UP:
        raise PoseSourceError(f"{path}: up: expected one of {', '.join(TO_Y_UP)}, got {up!r}")
    if up != "y":
        full, trans = rotate_world(full, trans, TO_Y_UP[up], _pelvis(body, betas))
    seq = PoseSequence(poses=full, trans=trans, fps=rate, betas=betas, source=str(path),
                       meta=dict(layout=layout, gender=gender, source_fps=rate, up_in_file=up, up_from=up_from,
                                 **kept))
    return seq.resample(fps) if fps else seq


def _split_layout(path: Path, meta: dict) -> str:
    """The layout of a file whose pose is split (``root_orient`` + ``pose_body``) and that has no
    ``poses`` to tell it by its width: its ``surface_model_type`` (AMASS's), else SMPL-X where it
    has a jaw or eyes, else SMPL+H (AMASS's own SMPL+H data split so, as HuMoR's processing writes it)."""
    if "surface_model_type" in meta:
        kind = str(one_value(meta["surface_model_type"], f"{path}: surface_model_type", PoseSourceError)).lower()
        if kind not in SURFACE_MODELS:
            raise PoseSourceError(f"{path}: surface_model_type: expected one of smpl, smplh, smplx, got {kind!r}")
        return SURFACE_MODELS[kind]
    return "smplx" if "pose_jaw" in meta or "pose_eye" in meta else "smplh"


def _standing_axis(poses: np.ndarray) -> np.ndarray:
    """(3,) the median over (up to 64 of) the frames of the direction the body's own up (+Y of its
    root) points in the file, unit length."""
    from runtime.body.rotations import axis_angle_to_matrix
    k = np.linspace(0, len(poses) - 1, min(len(poses), 64)).astype(int)
    up = np.median(axis_angle_to_matrix(poses[k, :3])[:, :, 1], axis=0)
    return up / max(float(np.linalg.norm(up)), 1e-12)


def _body_up(path: Path, poses: np.ndarray) -> str:
    """The file axis (``y``, ``-y``, ``z``, ``-z``) the body stands along over the motion; Y where it
    is no clear one (a motion lying on the floor), said."""
    v = _standing_axis(poses) if len(poses) else np.array([0.0, 1.0, 0.0])
    axis = 1 if abs(v[1]) >= abs(v[2]) else 2
    if max(abs(v[1]), abs(v[2])) < 0.7:
        import warnings
        warnings.warn(f"{path}: no 'up' key and the body stands along no clear axis over the motion: read as "
                      "Y up (pass --up z if it lies down)", PoseSourceWarning, stacklevel=4)
        return "y"
    return ("" if v[axis] > 0 else "-") + "yz"[axis - 1]


def _warn_if_lying(path: Path, poses: np.ndarray) -> None:
    """Read as AMASS's (Z up), say so where the body stands along the file's Y instead (AIST++, camera
    frames, a Y-up tool's output saved under AMASS's names), whatever the layout: AMASS's own bodies
    stand along Z."""
    import warnings
    if len(poses):
        up = _standing_axis(poses)  # the body's own up, in the file
        if abs(up[1]) > 0.8 and abs(up[2]) < 0.5:
            sign = "" if up[1] > 0 else "=-"
            warnings.warn(f"{path}: read as AMASS's Z-up (no 'up' key), but the body stands along the file's "
                          f"{'+' if up[1] > 0 else '-'}Y: pass --up{sign or ' '}y if it lies down", PoseSourceWarning,
                          stacklevel=4)


def _warn_if_not_metres(path: Path, trans: np.ndarray) -> None:
    """Say so where the translations reach farther than a capture volume holds (AIST++'s smpl_trans
    is in centimetres), whatever the up axis."""
    import warnings
    reach = float(np.abs(trans).max()) if len(trans) else 0.0
    if reach > 50.0:
        warnings.warn(f"{path}: translations reach {reach:.3g} m, more than a capture volume: not metres? "
                      "(AIST++'s smpl_trans is in centimetres: divide it by smpl_scaling)", PoseSourceWarning,
                      stacklevel=4)


AMASS_BETAS = 16
"""Betas an AMASS file holds (SMPL+H's shape space); ours are padded with zeros, ``num_betas`` saying how many."""
AMASS_DMPLS = 8


def save_amass(seq: PoseSequence, path: str | Path, body: BodyModel | None = None,
               joints: np.ndarray | None = None) -> None:
    """Write ``seq`` in AMASS's own layout, so AMASS's tools read it: ``poses`` (N, 156) SMPL+H (the
    22 body joints, the fingers zero), ``betas`` (16,), ``dmpls`` (N, 8) zero, ``trans`` (N, 3),
    ``mocap_framerate``, ``gender`` (the source's, ``neutral`` where it has none: a BVH), Z up.
    Beside them, for our reader: ``poses_smpl`` (N, 72), the SMPL pose whole (SMPL's hand joints
    22-23, which SMPL+H has fingers in place of), ``num_betas`` (how many of the betas are the
    shape; 0: none given), ``up`` and, if given, ``joints`` (N, 24, 3), Y-up metres."""
    poses, trans = rotate_world(seq.poses, seq.trans, Z_UP_TO_Y_UP.T, _pelvis(body, seq.betas))
    N = poses.shape[0]
    smplh = np.zeros((N, 156))
    smplh[:, :3 * NUM_BODY_JOINTS] = poses[:, :3 * NUM_BODY_JOINTS]
    betas, extra = seq.betas, {}
    meta = seq.meta or {}
    smplx = meta.get("betas_smplx")
    if betas is not None and meta.get("layout") == "smplx":
        smplx, betas = betas, None
    space = (body if body is not None else load_body_model()).shape_space if betas is not None else None
    if space is not None and space != SMPL_SHAPE_SPACE:
        # the body's own shape directions (the default body's): AMASS's tools would take them for SMPL+H's,
        # so they go apart, the mean shape in betas
        extra["betas_body"], extra["betas_body_space"], betas = np.asarray(betas, dtype=np.float64), np.str_(space), None
    elif meta.get("betas_body") is not None:  # kept from a file of another body's: passed on as they came
        extra["betas_body"] = np.asarray(meta["betas_body"], dtype=np.float64)
        extra["betas_body_space"] = np.str_(meta.get("betas_body_space", "?"))
    if betas is None and meta.get("betas_smplh") is not None:  # the source's own SMPL+H betas, written back
        betas = np.asarray(meta["betas_smplh"], dtype=np.float64)
    if smplx is not None:
        # SMPL-X's shape space is not SMPL+H's: AMASS's tools would pose an SMPL+H body with them
        import warnings
        warnings.warn(f"{path}: the source's betas are SMPL-X's, which SMPL+H does not share: written as "
                      "betas_smplx, with the mean shape in betas", PoseSourceWarning, stacklevel=2)
        extra["betas_smplx"] = np.asarray(smplx, dtype=np.float64)
    b = np.zeros(max(AMASS_BETAS, 0 if betas is None else len(betas)))
    if betas is not None:
        b[:len(betas)] = betas
    gender = (seq.meta or {}).get("gender") or "neutral"
    out = dict(poses=smplh, poses_smpl=poses, trans=trans, betas=b, **extra,
               num_betas=np.int64(0 if betas is None else len(betas)),
               dmpls=np.zeros((N, AMASS_DMPLS)), mocap_framerate=np.float64(seq.fps), gender=np.str_(gender),
               up=np.str_("z"))
    if joints is not None:
        out["joints"] = np.asarray(joints, dtype=np.float32)
    save_npz(path, **out)
