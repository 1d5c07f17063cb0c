"""Scan datasets: one person in fixed clothing, many poses, each scan with its SMPL parameters.

Layouts read (``open_dataset`` tells them apart):

- ``folder``: ``*.obj``/``*.ply`` scans, each with a same-stem ``.npz``/``.json``/``.pkl`` holding
  ``pose`` (72; or ``poses``/``thetas``, or ``global_orient`` + ``body_pose``), ``betas``,
  ``trans`` (or ``transl``). ``ngif synth`` writes this layout (in ``scans/``, with ``gt/``).
- ``clothseq``: ``scans/*.obj`` + ``smpl_registrations.npz`` (or ``smpl_registration.npz``; ``betas``, ``thetas`` (N, 72),
  ``trans`` (N, 3), ``frames`` naming each registration's scan; without ``frames`` the
  registrations follow the scans in natural order).
- ``cape``: per-frame ``*.npz`` with ``v_posed`` (the clothed mesh, SMPL topology), ``pose``,
  ``transl``, in a sequence folder or a subject's folder of sequences in one outfit (CAPE's
  ``sequences/<subject>``); the faces come from the SMPL body given, whose vertex count must match.

Scale mistakes (a scan in millimetres, a "1000x" ShrugsPants-style file) are caught by
:func:`check_scan_alignment` before anything is trained on them.
"""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.body import BodyModel, pose_body
from runtime.body.model import SMPL_SHAPE_SPACE
from runtime.fileio import float_array, is_number, one_value, read_npz, why
from runtime.poses.frame import MAX_ANGLE, MAX_BETA, MAX_DISTANCE, PoseSourceWarning
from runtime.skeleton import JOINT_NAMES
from training.data.meshio import load_mesh

MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")
PARAM_SUFFIXES = (".npz", ".json", ".pkl")
"""A scan's SMPL parameters, beside it under the same name (the first found)."""
CLOTHSEQ_REGISTRATIONS = ("smpl_registrations.npz", "smpl_registration.npz")
"""ClothSeq's registrations file, by the names it goes by (the second as a published loader reads it)."""
NOT_PARAMETERS = ("subject.json", "summary.json", *CLOTHSEQ_REGISTRATIONS)
"""Files of a dataset folder that are no scan's parameters (ngif synth's records, ClothSeq's)."""


class DatasetError(ValueError):
    """A dataset is malformed; the message names the file and what was expected."""


class DatasetWarning(PoseSourceWarning):
    """Something in a dataset was guessed (a missing ``trans`` taken as zero); printed in one line."""


@dataclass(frozen=True)
class ScanRecord:
    scan: Path
    """Mesh file, or for CAPE the frame's .npz."""
    pose: np.ndarray
    """(72,) SMPL axis-angle, Y up."""
    trans: np.ndarray
    """(3,) metres."""
    betas: np.ndarray | None = None
    sequence: str = ""
    frame: int = 0
    gt: Path | None = None
    """Clean ground-truth mesh (synthetic data)."""
    scale: float = 1.0
    """Multiplies the scan's vertices on load (fix for scans not in metres)."""
    missing: tuple[str, ...] = ()
    """Parameters the file lacked and were guessed: ``trans`` (taken as zero), ``betas`` (the mean shape)."""
    gender: str | None = None
    """``male``, ``female`` or ``neutral``: the SMPL model the parameters were fitted with, where they say."""

    def load(self, body: BodyModel | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) vertices in metres and (F, 3) faces."""
        if self.scan.suffix == ".npz":  # CAPE: vertices in SMPL topology
            if body is None:
                raise DatasetError(f"{self.scan}: a CAPE frame needs the SMPL body for its faces")
            where = f"{self.scan}: v_posed"
            v = read_npz(self.scan, DatasetError, keys=["v_posed"]).get("v_posed")
            if v is None:
                raise DatasetError(f"{where}: missing")
            v = float_array(v, where, DatasetError, ndim=2, max_abs=MAX_DISTANCE)
            if v.shape != (body.num_vertices, 3):
                raise DatasetError(f"{where}: expected ({body.num_vertices}, 3) for this body, got {v.shape}")
            return v * self.scale, body.faces
        return load_mesh(self.scan, self.scale)


def _vec(d: dict, keys: tuple[str, ...], n: int | None, where: str, max_abs: float) -> np.ndarray | None:
    for k in keys:
        if k in d and d[k] is not None:
            a = float_array(d[k], f"{where}: {k}", DatasetError, max_abs=max_abs).reshape(-1)
            if n is not None and a.size != n:
                raise DatasetError(f"{where}: {k}: expected {n} values, got {a.size}")
            return a
    return None


def _read_params(path: Path) -> dict:
    if path.suffix == ".npz":  # a gender some writers pickle is left out, as AMASS's is
        return read_npz(path, DatasetError, skip_objects=("gender",))
    if path.suffix == ".json":
        try:
            params = json.loads(path.read_bytes())
        except (ValueError, RecursionError) as e:  # also bad UTF-8 and 5,000-digit integers
            raise DatasetError(f"{path}: not valid JSON ({why(e)})") from None
    elif path.suffix == ".pkl":
        from runtime.body.smpl_pickle import load_smpl_pickle
        params = load_smpl_pickle(path)
    else:
        raise DatasetError(f"{path}: unknown parameter format")
    if not isinstance(params, dict):
        raise DatasetError(f"{path}: expected an object of SMPL parameters, got {type(params).__name__}")
    return params


def _frame_number(params: dict, default: int, where: str) -> int:
    if "frame" not in params:
        return default
    x = one_value(params["frame"], f"{where}: frame", DatasetError)
    if not is_number(x) or not abs(x) < 2 ** 31 or x != int(x):
        raise DatasetError(f"{where}: frame: expected an integer, got {str(x)[:40]!r}")
    return int(x)


_POSE_JOINTS = {24: "SMPL", 52: "SMPL-H", 55: "SMPL-X"}
"""Joints of a full pose; SMPL-H and SMPL-X share SMPL's first 22 (the body), SMPL's hands are zeroed."""
_BODY_POSE_JOINTS = {23: "SMPL", 21: "SMPL-H/SMPL-X"}
"""Joints of a ``body_pose`` (the full pose without the root)."""


def _joint_rotations(params: dict, key: str, where: str, joints: dict[int, str]) -> np.ndarray:
    """``params[key]`` as (J, 3) axis-angle, J one of ``joints``: from (J*3,), (J, 3) or (J, 3, 3)
    rotation matrices, each with or without a leading axis of 1; any other shape is refused."""
    a = float_array(params[key], f"{where}: {key}", DatasetError, max_abs=MAX_ANGLE)
    shape = a.shape
    expect = ", ".join(f"{3 * j} ({n})" for j, n in joints.items())
    if key == "global_orient" and a.shape == (3, 3):  # one rotation matrix
        a = a[None]
    if a.ndim >= 2 and a.shape[0] == 1 and not (a.ndim == 3 and a.shape[1:] == (3, 3)):  # (1, 72), (1, 24, 3)
        a = a[0]
    if a.ndim == 2 and a.shape[0] > 1 and a.shape[1] in {3 * j for j in joints}:
        raise DatasetError(f"{where}: {key}: shape {shape} holds {a.shape[0]} poses (a sequence?); expected one "
                           f"pose per scan: {expect} values")
    if a.ndim == 3 and a.shape[1:] == (3, 3):
        if a.shape[0] not in joints or not (np.allclose(a @ a.transpose(0, 2, 1), np.eye(3), atol=1e-3)
                                             and np.all(np.linalg.det(a) > 0)):
            raise DatasetError(f"{where}: {key}: shape {shape}: expected (J, 3, 3) rotation matrices, J one of "
                               f"{', '.join(map(str, joints))}")
        from runtime.body.rotations import matrix_to_axis_angle
        return matrix_to_axis_angle(a)
    if a.ndim == 2 and a.shape[1] == 3 and a.shape[0] in joints:
        return a
    if a.ndim == 1 and a.size % 3 == 0 and a.size // 3 in joints:
        return a.reshape(-1, 3)
    hint = " (a body_pose without global_orient? give both)" if a.size == 69 and key != "body_pose" else ""
    raise DatasetError(f"{where}: {key}: shape {shape}: expected {expect} axis-angle values, or (J, 3, 3) "
                       f"rotation matrices, J one of {', '.join(map(str, joints))}{hint}")


def _pose72(params: dict, where: str) -> np.ndarray:
    """The (72,) SMPL pose of a parameter file (see :func:`_joint_rotations` for the shapes read)."""
    key = next((k for k in ("pose", "poses", "thetas", "fullpose") if params.get(k) is not None), None)
    if key is not None:
        j = _joint_rotations(params, key, where, _POSE_JOINTS)
    elif params.get("global_orient") is not None and params.get("body_pose") is not None:
        j = np.concatenate([_joint_rotations(params, "global_orient", where, {1: "root"}),
                            _joint_rotations(params, "body_pose", where, _BODY_POSE_JOINTS)])
    else:
        raise DatasetError(f"{where}: missing 'pose' (or 'poses'/'thetas', or 'global_orient' + 'body_pose')")
    n = 24 if len(j) == 24 else 22  # SMPL-H/X: the body's joints; SMPL's hands stay zero
    turn = np.linalg.norm(j, axis=1)
    if turn.max() > 3 * np.pi:  # no fit turns a joint one and a half times round: degrees
        k = int(turn.argmax())
        field = key or ("global_orient" if k == 0 else "body_pose")
        raise DatasetError(f"{where}: {field}: joint {k} ({JOINT_NAMES[k] if k < len(JOINT_NAMES) else k}) turns "
                           f"{turn[k]:.1f} radians ({np.degrees(turn[k]):.0f} degrees): SMPL's pose is axis-angle in "
                           "radians; is it in degrees? (np.radians of it)")
    full = np.zeros((24, 3))
    full[:n] = j[:n]
    return full.reshape(72)


def _record_from_params(scan: Path, params: dict, where: str, k: int, scale: float) -> ScanRecord:
    if "Rh" in params or "Th" in params:  # EasyMocap rotates and shifts after posing: not SMPL's global_orient
        raise DatasetError(f"{where}: EasyMocap parameters (Rh/Th): convert them to SMPL's global_orient, "
                           "body_pose, transl and betas")
    full = _pose72(params, where)
    if params.get("scale") is not None:  # THuman's fits scale their SMPL body; a body here has no such factor
        fit_scale = one_value(params["scale"], f"{where}: scale", DatasetError)
        if not is_number(fit_scale) or not math.isfinite(fit_scale):
            raise DatasetError(f"{where}: scale: expected a number, got {str(fit_scale)[:20]!r}")
        if abs(fit_scale - 1) > 1e-6:
            raise DatasetError(f"{where}: scale {str(fit_scale)[:20]}: the fit scales its SMPL body (THuman's fits do), "
                               "which no body here does, and the scan is the scaled body's size: scale the scan "
                               "and trans into the fit's unscaled frame first (a scan 1.12 times its body trained "
                               "without a word before)")
    trans = _vec(params, ("trans", "transl"), 3, where, MAX_DISTANCE)
    betas = _vec(params, ("betas",), None, where, MAX_BETA)
    seq = str(one_value(params["sequence"], f"{where}: sequence", DatasetError)) if "sequence" in params \
        else scan.parent.name
    frame = _frame_number(params, k, where)
    missing = tuple(n for n, x in (("trans", trans), ("betas", betas)) if x is None)
    return ScanRecord(scan=scan, pose=full, trans=np.zeros(3) if trans is None else trans, betas=betas,
                      sequence=seq, frame=frame, scale=scale, missing=missing, gender=_gender(params.get("gender")))


def _gender(value) -> str | None:
    """A parameter file's ``gender`` (``'female'``, ``b'm'``, a one-element array) as ``male``,
    ``female`` or ``neutral``; None where it gives none or none of these."""
    if value is None:
        return None
    try:
        v = value.item() if hasattr(value, "item") and getattr(value, "size", 1) == 1 else value
    except (ValueError, TypeError):
        return None
    v = (v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)).strip().lower()
    return {"m": "male", "male": "male", "f": "female", "female": "female", "n": "neutral", "neutral": "neutral"}.get(v)


def body_gender(body: BodyModel) -> str | None:
    """The gender of an SMPL model file, by its name as SMPL's releases name them (``SMPL_FEMALE.pkl``,
    ``basicModel_f_lbs_10_207_0_v1.0.0.pkl``, ``smplh/male/model.npz``), or None (the default body)."""
    if body.shape_space != SMPL_SHAPE_SPACE:
        return None
    parts = str(body.source).replace("\\", "/").lower().split("/")
    # the file's own name, else (SMPL+H's smplh/<gender>/model.npz) its folder's, never a folder further up
    for name in (parts[-1], parts[-2] if len(parts) > 1 and parts[-1].startswith("model.") else ""):
        for g, marks in (("female", ("female", "basicmodel_f_", "_f_lbs")), ("male", ("male", "basicmodel_m_", "_m_lbs")),
                         ("neutral", ("neutral",))):
            if any(m in name for m in marks):
                return g
    return None


def read_scan_folder(root: Path, scale: float = 1.0) -> list[ScanRecord]:
    """Scans and their same-stem parameters, in natural order (``take_8`` before ``take_10``); a
    frame is the number the parameters give, else the one its name ends in (else its place)."""
    root = Path(root)
    base = root / "scans" if (root / "scans").is_dir() else root

    def mesh_files(folder: Path) -> list[Path]:
        return [p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and not p.name.startswith(".")]
    meshes = sorted(mesh_files(base), key=lambda p: (_natural_key(p), p.name))
    if base != root and (beside := mesh_files(root)):  # two layouts in one folder: said, not mixed
        import warnings
        warnings.warn(f"{root}: {len(beside)} scan file(s) beside scans/ ({', '.join(sorted(p.name for p in beside)[:3])}"
                      f"{', ...' if len(beside) > 3 else ''}) are not read: the scans are those in scans/",
                      DatasetWarning, stacklevel=2)
    if not meshes:
        raise DatasetError(f"{base}: no scans ({', '.join(MESH_SUFFIXES)})")
    stems: dict[str, Path] = {}
    for m in meshes:
        if m.stem in stems:
            raise DatasetError(f"{base}: {stems[m.stem].name} and {m.name} are two scans with the same parameters "
                               f"({m.stem}.*): keep one of them")
        stems[m.stem] = m
    for link in [m for m in meshes if not m.exists()] + [m.with_suffix(x) for m in meshes for x in PARAM_SUFFIXES
                                                         if m.with_suffix(x).is_symlink() and not m.with_suffix(x).exists()]:
        raise DatasetError(f"{link}: a symbolic link to {os.readlink(link)}, which does not exist")
    lone = sorted(q.name for q in base.iterdir() if q.suffix.lower() in PARAM_SUFFIXES and q.stem not in stems
                  and not q.name.startswith(".") and q.name not in NOT_PARAMETERS)
    if lone:
        import warnings
        warnings.warn(f"{base}: {len(lone)} parameter file(s) with no scan beside them are not read "
                      f"({', '.join(lone[:3])}{', ...' if len(lone) > 3 else ''}; a scan is "
                      f"{' / '.join(MESH_SUFFIXES)} of the same name)", DatasetWarning, stacklevel=2)
    out = []
    for m, num in zip(meshes, _frame_numbers(meshes)):
        params = next((m.with_suffix(s) for s in PARAM_SUFFIXES if m.with_suffix(s).exists()), None)
        if params is None:
            raise DatasetError(f"{m}: no SMPL parameters beside it (expected {m.stem}.npz, .json or .pkl)")
        rec = _record_from_params(m, _read_params(params), str(params), num, scale)
        gt = root / "gt" / m.name
        out.append(rec if not gt.exists() else ScanRecord(**{**rec.__dict__, "gt": gt}))
    return out


def _natural_key(p: Path) -> tuple:
    """Sort key that orders ``8.obj`` before ``10.obj`` (digit runs by value, the rest as text)."""
    return tuple((0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", p.stem) if t)


def _trailing_number(stem: str) -> int | None:
    m = re.search(r"(\d+)$", stem)
    return int(m.group(1)) if m and len(m.group(1)) < 10 else None


def _frame_numbers(files: list[Path]) -> list[int]:
    """Each file's frame: the number its name ends in, where those tell the files apart; else its place."""
    nums = [_trailing_number(f.stem) for f in files]
    return list(range(len(files))) if None in nums or len(set(nums)) < len(nums) else nums


def _frame_ids(frames: np.ndarray, where: str) -> list[str | int]:
    """ClothSeq's ``frames``: one id per registration, a number or a name (``'000123'``, ``'Jacket.000123'``)."""
    if frames.ndim != 1 or frames.dtype.kind not in "iufUS" or (
            frames.dtype.kind == "f" and not (np.isfinite(frames).all() and (frames == np.round(frames)).all()
                                              and (np.abs(frames) < 2 ** 31).all())):
        raise DatasetError(f"{where}: expected (N,) frame numbers or names, got {frames.dtype} {frames.shape}")
    out: list[str | int] = []
    for f in frames.tolist():
        f = f.decode("utf-8", "replace") if isinstance(f, bytes) else f
        out.append(int(f) if isinstance(f, (int, float)) else str(f))
    return out


def _has_member(archive: Path, name: str) -> bool:
    import zipfile
    with zipfile.ZipFile(archive) as z:  # read_npz has opened it: a readable zip
        return name in z.namelist()


def _off_by_one(reg: Path, ids: list[str | int], scans: list[Path], unnamed: list[int]) -> None:
    """Refuse frame numbers that count one off from the scans' (0..N-1 beside scans 1..N): each scan
    would take the registration of the frame after its own (or before), and every one passes the
    alignment check in a smooth take, so nothing else would say it."""
    nums = [i for i in ids if isinstance(i, int)]
    stems = [_trailing_number(p.stem) for p in scans]
    if len(nums) != len(ids) or not unnamed or any(x is None for x in stems):
        return
    have, named = set(stems), set(nums)
    for shift in (1, -1):
        if len(have & {i + shift for i in nums}) > len(have & named) and {i + shift for i in nums} >= have:
            raise DatasetError(f"{reg}: frames run {min(nums)}..{max(nums)} and the scans {min(stems)}..{max(stems)}: "
                               f"frame k would pair with scan k, yet every scan has a frame at k {shift:+d} and "
                               f"{len(unnamed)} frame(s) name no scan, as frames counted from "
                               f"{'0' if shift == 1 else '2'} would; write frames as the scans' names (their file "
                               "stems) so the pairing is the file's own")


def read_clothseq(root: Path, scale: float = 1.0) -> list[ScanRecord]:
    """A ClothSeq style folder: ``scans/*.obj`` (``.OBJ`` too; dot-files left out) and
    ``smpl_registrations.npz``. Each scan takes the
    registration whose ``frames`` entry names it (its file stem, or the number it ends in); where
    the file has no ``frames``, the registrations follow the scans in natural order (8, 9, 10, not
    10, 8, 9). Scans without a registration are left out, and said so."""
    root = Path(root)
    reg = clothseq_registrations(root) or root / CLOTHSEQ_REGISTRATIONS[0]
    folder = root / "scans"
    # any case of .obj, never a dot-file (macOS's ._000100.obj beside 000100.obj, unzipped)
    scans = sorted((p for p in folder.iterdir() if p.suffix.lower() == ".obj" and not p.name.startswith(".")
                    and p.is_file()) if folder.is_dir() else (), key=_natural_key)
    if not scans:
        raise DatasetError(f"{root}/scans: no .obj scans")
    other = sorted(q.name for q in folder.iterdir() if q.suffix.lower() in MESH_SUFFIXES and q.suffix.lower() != ".obj"
                   and not q.name.startswith("."))
    if other:
        import warnings
        warnings.warn(f"{folder}: {len(other)} scan(s) not .obj are not read ({', '.join(other[:3])}"
                      f"{', ...' if len(other) > 3 else ''}): ClothSeq's scans are .obj", DatasetWarning, stacklevel=2)
    # not vh (~0.5 GB); frames pickled as objects are never loaded: the scans' order pairs them, said
    # (silent before: every scan another's pose where the registrations were in another order)
    data = read_npz(reg, DatasetError, keys=["thetas", "trans", "betas", "frames", "gender"],
                    skip_objects=["frames", "gender"])
    if "frames" not in data and _has_member(reg, "frames.npy"):
        import warnings
        warnings.warn(f"{reg}: frames is a pickled object array, which is never loaded: the registrations are "
                      "paired with the scans in their natural order. If they are in another order, save frames as "
                      "text (np.savez(..., frames=np.array(frames, dtype=str)), the other arrays as they are)",
                      DatasetWarning, stacklevel=2)
    for key in ("thetas", "trans"):
        if key not in data:
            raise DatasetError(f"{reg}: missing {key!r}")
    thetas, trans = (float_array(data[k], f"{reg}: {k}", DatasetError, finite=False) for k in ("thetas", "trans"))
    n = len(thetas) if thetas.ndim else 0
    if thetas.ndim != 2 or thetas.shape[1] < 72 or trans.shape != (n, 3):
        raise DatasetError(f"{reg}: thetas {thetas.shape} / trans {trans.shape}: expected (N, 72) and (N, 3)")
    betas = float_array(data["betas"], f"{reg}: betas", DatasetError, max_abs=MAX_BETA) if "betas" in data else None
    if betas is not None and betas.ndim == 3 and betas.shape[1] == 1:  # (N, 1, 10): a row per registration
        betas = betas[:, 0]
    if betas is not None and betas.ndim == 2 and len(betas) == 1 and n != 1:  # (1, 10): one for all
        betas = betas[0]
    if betas is not None and (betas.ndim > 2 or (betas.ndim == 2 and len(betas) != n)):
        raise DatasetError(f"{reg}: betas {betas.shape}: expected one row per registration ({n}) or one vector")
    if "frames" in data:
        ids = _frame_ids(data["frames"], f"{reg}: frames")
        if len(ids) != n:
            raise DatasetError(f"{reg}: frames has {len(ids)} entries for {n} registrations")
        row: dict[str | int, int] = {}
        for k, i in enumerate(ids):
            if isinstance(i, str) and Path(i).suffix.lower() in MESH_SUFFIXES:  # the scan's file name
                i = Path(i).stem
            row.setdefault(i, k)
            if isinstance(i, str) and (num := _trailing_number(i)) is not None:
                row.setdefault(num, k)
        pairs = []
        for s in scans:
            k = row.get(s.stem, row.get(_trailing_number(s.stem)) if _trailing_number(s.stem) is not None else None)
            if k is not None:
                pairs.append((s, k))
        claimed: dict[int, str] = {}
        for sc, k in pairs:
            if k in claimed:
                raise DatasetError(f"{reg}: frames[{k}] ({ids[k]!r}) names two scans, {claimed[k]} and {sc.name}")
            claimed[k] = sc.name
        if not pairs:
            raise DatasetError(f"{reg}: no scan in {root / 'scans'} is named by its frames "
                               f"({', '.join(map(str, ids[:4]))}, ...; scans {', '.join(p.stem for p in scans[:4])}, ...)")
        unnamed = [k for k in range(n) if k not in claimed]
        _off_by_one(reg, ids, scans, unnamed)
        if len(pairs) < len(scans) or unnamed:
            import warnings
            missing = [s.name for s in scans if s not in {p for p, _ in pairs}]
            said = []
            if missing:
                said.append(f"{len(missing)} of {len(scans)} scans have no registration in {reg.name} and are left "
                            f"out ({', '.join(missing[:5])}{', ...' if len(missing) > 5 else ''})")
            if unnamed:
                said.append(f"{len(unnamed)} of its {n} registrations name no scan (frames "
                            f"{', '.join(repr(ids[k]) for k in unnamed[:5])}{', ...' if len(unnamed) > 5 else ''})")
            warnings.warn(f"{root}: {'; '.join(said)}", DatasetWarning, stacklevel=2)
    else:
        if n != len(scans):
            raise DatasetError(f"{reg}: thetas {thetas.shape} / trans {trans.shape} do not match {len(scans)} scans "
                               "(expected one registration per scan, in the scans' order, or a 'frames' key naming them)")
        pairs = list(zip(scans, range(n)))
    nums = _frame_numbers([s for s, _ in pairs])
    out = []
    for j, ((s, k), num) in enumerate(zip(pairs, nums)):
        b = None if betas is None else (betas[k] if betas.ndim == 2 else betas)
        out.append(_record_from_params(s, {"pose": thetas[k], "trans": trans[k], "betas": b, "sequence": root.name,
                                           "frame": num, "gender": data.get("gender")}, f"{reg}[{k}]", j, scale))
    return out


def _cape_frames(folder: Path) -> list[Path]:
    return sorted((f for f in folder.glob("*.npz") if not f.name.startswith(".")), key=_natural_key)


def _cape_sequences(root: Path) -> list[Path]:
    """The CAPE sequence folders ``root`` stands for: itself when it holds frames, else its
    subfolders that do (a subject's folder of CAPE's ``sequences/``, all in one outfit). A release's
    root, or a subject whose sequences are in several outfits (a profile learns one), is refused
    with what to pass instead."""
    if _cape_frames(root):
        return [root]
    if (root / "sequences").is_dir():
        subjects = sorted(p.name for p in (root / "sequences").iterdir() if p.is_dir())
        raise DatasetError(f"{root}: a CAPE release; a profile learns one subject in one outfit: pass "
                           f"{root / 'sequences'}/SUBJECT ({', '.join(subjects[:6]) or 'none found'}) or its sequence "
                           "folders of one outfit")
    seqs = [p for p in sorted(root.iterdir(), key=_natural_key) if p.is_dir() and _cape_frames(p)]
    if not seqs:
        raise DatasetError(f"{root}: no CAPE frames (*.npz), here or in its subfolders")
    outfits: dict[str, list[str]] = {}
    for q in seqs:  # CAPE names a sequence OUTFIT_MOTION: longshort_ATUsquat, shortlong_hips
        outfits.setdefault(q.name.split("_", 1)[0], []).append(q.name)
    if len(outfits) > 1:
        listing = "; ".join(f"{o}: {len(v)} ({v[0]}, ...)" for o, v in outfits.items())
        raise DatasetError(f"{root}: CAPE sequences in {len(outfits)} outfits ({listing}); a profile learns one "
                           f"outfit: pass its sequence folders, --data {root}/{next(iter(outfits.values()))[0]} ...")
    return seqs


def read_cape(root: Path, body: BodyModel, scale: float = 1.0) -> list[ScanRecord]:
    """CAPE frames (``<sequence>.NNNNNN.npz``: ``v_posed``, ``pose``, ``transl``) of one sequence
    folder, or of a subject's sequence folders in one outfit (:func:`_cape_sequences`). The faces
    are the SMPL body's, so ``body`` must be SMPL's (6890 vertices); the frame number is the one in
    the file name."""
    root = Path(root)
    out = []
    for folder in _cape_sequences(root):
        frames = _cape_frames(folder)
        for k, (f, num) in enumerate(zip(frames, _frame_numbers(frames))):
            d = read_npz(f, DatasetError, keys=["v_posed", "pose", "transl", "trans", "betas"])
            if "v_posed" not in d:
                raise DatasetError(f"{f}: missing 'v_posed'")
            shape = d["v_posed"].shape
            if len(shape) != 2 or shape[1] != 3:
                raise DatasetError(f"{f}: v_posed: expected (V, 3) vertices, got shape {shape}")
            if shape[0] != body.num_vertices:
                raise DatasetError(f"{f}: v_posed has shape {shape}; CAPE needs the SMPL body with {shape[0]} vertices "
                                   f"(the given one has {body.num_vertices}): pass --body with SMPL's model file "
                                   "(the subject's gender; .pkl or .npz)")
            out.append(_record_from_params(f, {**d, "sequence": folder.name, "frame": num}, str(f), k, scale))
    return out


def clothseq_registrations(root: Path) -> Path | None:
    """A ClothSeq folder's registrations file, or None."""
    return next((root / n for n in CLOTHSEQ_REGISTRATIONS if (root / n).is_file()), None)


def _clothseq_styles(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.is_dir() and clothseq_registrations(p) is not None)


def detect_layout(root: Path) -> str:
    root = Path(root)
    if clothseq_registrations(root) is not None:
        return "clothseq"
    if not any(root.glob("*.ply")) and not any(root.glob("*.obj")) and not (root / "scans").is_dir():
        if styles := _clothseq_styles(root):
            raise DatasetError(f"{root}: ClothSeq styles ({', '.join(styles)}); a profile learns one: "
                               f"pass --data {root / styles[0]}")
        npz = _cape_frames(root)
        if npz:
            if "v_posed" in read_npz(npz[0], DatasetError, keys=["v_posed"]):
                return "cape"
        elif (root / "sequences").is_dir() or any(
                p.is_dir() and (q := _cape_frames(p)) and "v_posed" in read_npz(q[0], DatasetError, keys=["v_posed"])
                for p in root.iterdir()):
            return "cape"
        else:  # CAPE's sequences/ itself: subjects, each a folder of sequences
            subjects = sorted(p.name for p in root.iterdir() if p.is_dir() and any(
                q.is_dir() and (f := _cape_frames(q)) and "v_posed" in read_npz(f[0], DatasetError, keys=["v_posed"])
                for q in p.iterdir()))
            if subjects:
                raise DatasetError(f"{root}: CAPE's sequences folder ({', '.join(subjects[:6])}); a profile learns one "
                                   f"subject in one outfit: pass --data {root / subjects[0]} (a subject) or its "
                                   "sequence folders of one outfit")
    return "folder"


def open_dataset(root: Path, body: BodyModel | None = None, layout: str | None = None,
                 scale: float = 1.0) -> list[ScanRecord]:
    if not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale > 0):
        raise DatasetError(f"{root}: scale {scale!r}: expected a positive number (0.001 for millimetres); "
                           "a negative one would mirror the scans")
    layout = layout or detect_layout(root)
    if layout == "folder":
        recs = read_scan_folder(root, scale)
    elif layout == "clothseq":
        recs = read_clothseq(root, scale)
    elif layout == "cape":
        if body is None:
            raise DatasetError(f"{root}: CAPE needs an SMPL body model with 6890 vertices (--body)")
        recs = read_cape(root, body, scale)
    else:
        raise DatasetError(f"unknown layout {layout!r} (folder, clothseq, cape)")
    _warn_gender(root, recs, body)
    return recs


def _warn_gender(root: Path, records: list[ScanRecord], body: BodyModel | None) -> None:
    """Say where the scans' SMPL fits name a gender other than the SMPL model's (by its file name):
    the betas of a female fit pose another shape on the male model, centimetres off."""
    mine = body_gender(body) if body is not None else None
    theirs = sorted({r.gender for r in records if r.gender is not None})
    if mine is None or not theirs or theirs == [mine]:
        return
    import warnings
    other = [r for r in records if r.gender is not None and r.gender != mine]
    warnings.warn(f"{root}: {len(other)} of its {len(records)} scans' SMPL fits are {'/'.join(theirs)} "
                  f"({other[0].scan.name}, ...), the body {body.source} is SMPL's {mine} model (by its file name): "
                  "pass --body with the model the scans were fitted with", DatasetWarning, stacklevel=3)


def dataset_names(roots: list[Path]) -> list[str]:
    """A name per dataset folder for cache folders and sequence names: the folder's own, with a short
    hash of its resolved path where another folder of ``roots`` has that name too (``s1/subj`` and
    ``s2/subj``), so nothing of one is taken for the other's. The same folder twice is refused."""
    import hashlib
    paths = [Path(r).resolve() for r in roots]
    for k, p in enumerate(paths):
        if p in paths[:k]:
            raise DatasetError(f"{roots[k]}: given twice as a dataset (as {roots[paths.index(p)]} before)")
    names = [p.name or "root" for p in paths]
    return [n if names.count(n) == 1 else f"{n}-{hashlib.sha256(str(p).encode()).hexdigest()[:8]}"
            for n, p in zip(names, paths)]


def warn_guessed(records: list[ScanRecord]) -> None:
    """One warning for each parameter the records' files lack (``ScanRecord.missing``), naming their
    folder: said once their scans are known to be usable (a refusal says it in its own line)."""
    import os
    import warnings
    if not records:
        return
    root = os.path.commonpath([str(r.scan.parent) for r in records])
    for name, guess in (("trans", "taken as zero"), ("betas", "the mean body shape is used")):
        lack = [r.scan.name for r in records if name in r.missing]
        if lack:
            warnings.warn(f"{root}: {len(lack)} of {len(records)} scans' SMPL parameters have no {name} ({guess}): "
                          f"{', '.join(lack[:3])}{', ...' if len(lack) > 3 else ''}", DatasetWarning, stacklevel=3)


class ScanScaleError(DatasetError):
    """A scan is not in metres, or does not sit where its SMPL parameters put the body."""


COVERAGE_NEAR = 0.03
"""Metres outside the scan a body point may lie and still count as covered (registration error, tight
clothes, scanner noise)."""
MIN_COVERAGE = 0.75
"""Least share of the posed body's area inside the scan or within ``COVERAGE_NEAR`` of it. Aligned
scans cover all of it (1.00 for ``ngif synth``'s, holes, skirts and dresses included: legs inside a
skirt are inside it); 10 cm off, turned, mirrored or Z-up, 0.2-0.65."""

# How a scan may have been exported wrongly, as the map from the right scan to the one read
# (about their centres): tried on the body when the coverage check fails, to name the mistake.
_MISTAKES = (
    ("Z-up (SMPL is Y-up: export it Y-up, or rotate it -90 degrees about x)", np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])),
    ("Z-up (SMPL is Y-up: export it Y-up, or rotate it 90 degrees about x)", np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])),
    ("upside down (rotated 180 degrees about x)", np.diag([1, -1, -1])),
    ("facing backwards (SMPL faces +Z; rotated 180 degrees about y)", np.diag([-1, 1, -1])),
    ("mirrored left-right (x negated)", np.diag([-1, 1, 1])),
)


def body_coverage(body_vertices: np.ndarray, body_faces: np.ndarray, sdf: np.ndarray,
                  near: float = COVERAGE_NEAR, index: np.ndarray | None = None,
                  part: np.ndarray | None = None) -> float:
    """Share of the posed body's area (its vertices, each weighted by a third of its faces' area)
    whose signed distance ``sdf`` (V,) to the scan is below ``near``: inside it, or close outside.
    ``index``: the vertices ``sdf`` is for, when not all of them (an estimate from those); ``part``:
    (V,) bool over all the vertices, the share of that part of the body alone."""
    tri = body_vertices[body_faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    w = np.bincount(body_faces.reshape(-1), np.repeat(area, 3), minlength=len(body_vertices))
    if part is not None:
        w = w * part
    if index is not None:
        w = w[np.asarray(index)]
    return float(w[np.asarray(sdf) < near].sum() / max(w.sum(), 1e-12))


LIMBS = {"left arm": (16, 18, 20, 22), "right arm": (17, 19, 21, 23), "left leg": (1, 4, 7, 10),
         "right leg": (2, 5, 8, 11)}
"""SMPL joints whose body vertices (by their largest skinning weight) make each limb."""
MIN_LIMB_COVERAGE = 0.4
"""Least share of each limb's area the scan must cover: a fit whose shoulders are off by 45 degrees
(an A-pose scan fitted in a T-pose) covers 0.86 of the body but 0.31 of an arm (30 degrees: 0.39);
a whole-body turn of 10 degrees leaves an arm 0.50, and a scan without hands, feet or 25 % of its
area in holes passes. The head is not held to it (a scan may lack it)."""


def _likely_mistake(record: ScanRecord, vertices: np.ndarray, bv: np.ndarray) -> str:
    """What the scan's misalignment looks like: the body, centred on the scan and mapped each way a
    scan is exported wrongly, scored by the share near a scan vertex (no winding: cheap)."""
    from scipy.spatial import cKDTree
    tree = cKDTree(vertices)
    cs = 0.5 * (vertices.min(0) + vertices.max(0))
    cb = 0.5 * (bv.min(0) + bv.max(0))

    def near(p):
        return float(np.mean(tree.query(p, distance_upper_bound=0.05)[0] < 0.05))
    as_is = near(bv)
    tries = [(near((bv - cb) @ R.T + cs), what) for what, R in (("", np.eye(3)),) + _MISTAKES]
    best, what = max(tries, key=lambda t: t[0])
    off = float(np.linalg.norm(cs - cb))
    if best < max(as_is, tries[0][0]) + 0.15:  # no turn explains it better than a shift
        if tries[0][0] > as_is + 0.15:
            why_ = "its parameters have no trans" if "trans" in record.missing else "is trans (transl) this scan's?"
            return f"the scan sits {off:.2f} m from where its parameters put the body ({why_})"
        return "the scan and its body do not match (are the pose and trans this scan's?)"
    return f"the scan looks {what}" + (f", its centre {off:.2f} m from the body's" if off > 0.1 else "")


def _guessed(record: ScanRecord) -> str:
    return (f"; its parameters have no {' or '.join(record.missing)} (trans taken as zero, betas as the mean shape)"
            if record.missing else "")


def check_scan_scale(record: ScanRecord, vertices: np.ndarray, body: BodyModel) -> float:
    """The ratio of the scan's height to its posed SMPL body's; raises when it is not about 1 (a
    unit mistake, named where it looks like one). Cheap: before any sampling."""
    bv = pose_body(body, record.pose, record.betas, record.trans, with_vertices=True).vertices[0]
    ext_b = np.ptp(bv, axis=0).max()
    ext_s = np.ptp(vertices, axis=0).max()
    ratio = float(ext_s / max(ext_b, 1e-9))
    if not 0.6 < ratio < 1.6:
        unit = next((f" (looks like {name}: pass scale={1 / f:g})" for name, f in
                     (("millimetres", 1000), ("centimetres", 100), ("decimetres", 10), ("inches", 39.37))
                     if 0.6 < ratio / f < 1.6), " (check its units: --scale)")
        raise ScanScaleError(f"{record.scan}: the scan is {ext_s:.3g} units across but its SMPL body is "
                             f"{ext_b:.2f} m, {ratio:.3g}x{unit}{_guessed(record)}; not using it")
    return ratio


def _centre_offset(vertices: np.ndarray, body_vertices: np.ndarray) -> tuple[float, float]:
    """(metres between a mesh's centre and its posed body's, the most allowed: 0.3 of the body's height)."""
    off = float(np.linalg.norm(np.asarray(vertices, float).mean(0) - body_vertices.mean(0)))
    return off, 0.3 * float(np.ptp(body_vertices, axis=0).max())


def check_truth_placement(record: ScanRecord, path: Path, vertices: np.ndarray, body: BodyModel) -> None:
    """A ground-truth mesh (``gt/``) must lie where its scan's SMPL body is: its centre within 0.3 of
    the body's height of the body's (one triangle 100 km away scored IoU 1.0 and F-score 0)."""
    bv = pose_body(body, record.pose, record.betas, record.trans, with_vertices=True).vertices[0]
    off, limit = _centre_offset(vertices, bv) if len(vertices) else (np.inf, 0.0)
    if not off <= limit:
        raise ScanScaleError(f"{path}: the ground truth's centre is {off:.3g} m from its SMPL body's (expected the "
                             f"subject's surface about the body{_guessed(record)}); not using it")


def check_scan_alignment(record: ScanRecord, vertices: np.ndarray, body: BodyModel, faces: np.ndarray | None = None,
                         body_sdf: np.ndarray | None = None, body_index: np.ndarray | None = None) -> float:
    """Compare the scan with the SMPL body its parameters pose; raise on a unit or placement mistake.

    The scan's height against the body's catches units (:func:`check_scan_scale`). With the scan's
    ``faces`` (or ``body_sdf``, the body vertices' (Vb,) signed distances to the scan, or those of
    the vertices ``body_index`` when given, which :func:`training.data.sampling.sample_scan` finds in
    its own query), the scan must also cover
    its body (:func:`body_coverage`): a shifted, turned, mirrored or Z-up scan does not. Without
    either, only the centres are compared. Returns the ratio of the scan's height to the body's.
    """
    ratio = check_scan_scale(record, vertices, body)
    bv = pose_body(body, record.pose, record.betas, record.trans, with_vertices=True).vertices[0]
    guessed = _guessed(record)
    if body_sdf is None and faces is not None:
        from training.data.sampling import signed_distance
        body_sdf = signed_distance(bv, vertices, faces)[0]
    if body_sdf is None:
        off, limit = _centre_offset(vertices, bv)
        if off > limit:
            raise ScanScaleError(f"{record.scan}: the scan's centre is {off:.2f} m from its SMPL body's; "
                                 f"check trans (or a Z-up scan?){guessed}")
        return ratio
    share = body_coverage(bv, body.faces, body_sdf, index=body_index)
    if share < MIN_COVERAGE:
        hint = _likely_mistake(record, vertices, bv)
        raise ScanScaleError(f"{record.scan}: only {share:.0%} of its SMPL body lies inside the scan or within "
                             f"{COVERAGE_NEAR * 100:g} cm of it (expected {MIN_COVERAGE:.0%} or more): {hint}{guessed}. "
                             "Check the units (--scale), the axes (SMPL: Y up, facing +Z) and that the pose and "
                             "trans are this scan's; not using it")
    owner = np.asarray(body.weights).argmax(1)
    for name, joints in LIMBS.items():
        part = np.isin(owner, joints)
        limb = body_coverage(bv, body.faces, body_sdf, index=body_index, part=part)
        if part.any() and limb < MIN_LIMB_COVERAGE:
            raise ScanScaleError(f"{record.scan}: only {limb:.0%} of its SMPL body's {name} lies inside the scan or "
                                 f"within {COVERAGE_NEAR * 100:g} cm of it (expected {MIN_LIMB_COVERAGE:.0%} or more; "
                                 f"{share:.0%} of the whole body): is the pose this scan's (an A-pose scan fitted "
                                 f"in a T-pose?){guessed}; not using it")
    return ratio
