"""SMPL-format body models: loading, validation, and the typed object the rest of the code uses.

Two file layouts are read: the official SMPL ``.pkl`` (through the restricted unpickler) and
the ``.npz`` layout smplx users have (``v_template``, ``shapedirs``, ``posedirs``,
``J_regressor``, ``weights``, ``kintree_table``, ``f``). The project's own license-free
default body is stored in the same ``.npz`` layout, so every body poses through one path.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime import bundled
from runtime.fileio import float_array, read_npz, save_npz, why
from runtime.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS

DEFAULT_BODY_PATH = bundled.BODIES["default"]
"""The baked, license-free default body (see ``runtime/assets/default_body.PROVENANCE.md``)."""

REQUIRED_KEYS = ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f")
NUM_POSEDIRS = 9 * (NUM_JOINTS - 1)  # 207: one 3x3 (R - I) per non-root joint
MAX_VALUE = 1e6
"""Largest magnitude of a model array's entry (metres, weights): beyond it the file holds garbage."""


class BodyModelError(ValueError):
    """A body model file is malformed; the message names the file and the key."""


@dataclass(frozen=True)
class BodyModel:
    """An SMPL-format body. V vertices, F faces, B shape directions, 24 joints."""

    v_template: np.ndarray
    """(V, 3) rest (T-pose) vertices of the mean shape, metres, Y up."""
    shapedirs: np.ndarray
    """(V, 3, B) shape blend directions; vertex offset = shapedirs @ betas."""
    J_regressor: np.ndarray
    """(24, V) joint regressor; rest joints = J_regressor @ shaped vertices."""
    weights: np.ndarray
    """(V, 24) linear blend skinning weights, rows summing to 1."""
    faces: np.ndarray
    """(F, 3) triangle vertex indices (int64)."""
    posedirs: np.ndarray | None = None
    """(V, 3, 207) pose-corrective blend shapes, or None when the model has none."""
    parents: np.ndarray = field(default_factory=lambda: np.asarray(PARENTS, dtype=np.int64))
    """(24,) parent of each joint, SMPL's tree."""
    joint_names: tuple[str, ...] = JOINT_NAMES
    source: str = "<memory>"
    """Where the model came from (a path), for messages."""
    meta: dict[str, Any] = field(default_factory=dict)
    """Free-form extras from the file (provenance, licence, phenotype maps, gender)."""

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[2])

    @property
    def has_posedirs(self) -> bool:
        return self.posedirs is not None

    @property
    def shape_space(self) -> str:
        """Whose shape directions ``shapedirs`` are, so betas from elsewhere are applied only where
        they mean the same shape: ``"smpl"`` for an SMPL-format model file (SMPL, SMPL+H: AMASS's
        betas), else the body's own name and a hash of its directions (``ngif-default-body@...``: the
        default body's 10 directions are a PCA of MakeHuman phenotypes, its own, and each bake's are
        another's: an AMASS file's betas made it 11 cm taller or shorter a unit)."""
        if not str(self.meta.get("generator", "")).startswith("ngif body"):
            return SMPL_SHAPE_SPACE
        import hashlib  # each bake's directions are its own: named by their hash (a few ms)
        digest = hashlib.sha256(np.ascontiguousarray(self.shapedirs, dtype=np.float64).tobytes()).hexdigest()[:12]
        return f"{self.meta.get('name') or 'ngif body'}@{digest}"


SMPL_SHAPE_SPACE = "smpl"
"""The shape space of SMPL's own model files (and SMPL+H's, whose betas AMASS holds)."""


def load_body_model(path: str | Path | None = None) -> BodyModel:
    """Load an SMPL-format model (``.pkl`` or ``.npz``) or a bundled body by name (``"default"``);
    ``None`` loads the default body."""
    path = bundled.resolve(bundled.BODIES, path)
    if not path.exists():
        raise BodyModelError(f"{path}: no such body model file (nor a bundled body: {bundled.names(bundled.BODIES)})")
    suffix = path.suffix.lower()
    if suffix == ".pkl":
        from runtime.body.smpl_pickle import load_smpl_pickle
        arrays = load_smpl_pickle(path)
    elif suffix == ".npz":
        arrays = read_npz(path, BodyModelError)
    else:
        raise BodyModelError(f"{path}: unknown body model format {suffix!r} (expected .pkl or .npz)")
    return body_model_from_arrays(arrays, source=str(path))


def body_model_from_arrays(arrays: dict[str, Any], source: str = "<memory>") -> BodyModel:
    """Validate SMPL-layout arrays and build a :class:`BodyModel`; errors name the key."""
    def fail(key: str, msg: str) -> BodyModelError:
        return BodyModelError(f"{source}: {key}: {msg}")

    for key in REQUIRED_KEYS:
        if key not in arrays:
            raise fail(key, f"missing (an SMPL-format model needs {', '.join(REQUIRED_KEYS)})")

    def floats(key: str, ndim: int, max_abs: float | None = MAX_VALUE) -> np.ndarray:
        return float_array(arrays[key], f"{source}: {key}", BodyModelError, ndim=ndim, max_abs=max_abs)

    def array(key: str) -> np.ndarray:
        try:
            return np.asarray(arrays[key])
        except (TypeError, ValueError, OverflowError, RecursionError) as e:  # ragged lists from a pickle
            raise fail(key, f"not an array ({why(e)})") from None

    v = floats("v_template", 2)
    if v.shape[1] != 3:
        raise fail("v_template", f"expected shape (V, 3), got {v.shape}")
    V = v.shape[0]

    sd = array("shapedirs")
    if sd.ndim == 2 and sd.shape[0] == V * 3:  # some exports flatten (V*3, B)
        sd = sd.reshape(V, 3, -1)
    arrays = {**arrays, "shapedirs": sd}
    shapedirs = floats("shapedirs", 3)
    if shapedirs.shape[:2] != (V, 3):
        raise fail("shapedirs", f"expected shape ({V}, 3, B), got {shapedirs.shape}")

    J = floats("J_regressor", 2)
    if J.shape[0] != NUM_JOINTS:
        raise fail("J_regressor", f"has {J.shape[0]} joints; an SMPL body has {NUM_JOINTS}")
    if J.shape[1] != V:
        raise fail("J_regressor", f"expected shape ({NUM_JOINTS}, {V}), got {J.shape}")

    w = floats("weights", 2)
    if w.shape != (V, NUM_JOINTS):
        raise fail("weights", f"expected shape ({V}, {NUM_JOINTS}), got {w.shape}")
    bad = np.abs(w.sum(1) - 1.0) > 1e-3
    if bad.any():
        raise fail("weights", f"{bad.sum()} rows do not sum to 1 (first: vertex {np.argmax(bad)})")

    kt = floats("kintree_table", 2, max_abs=None)
    if kt.shape != (2, NUM_JOINTS) or np.any(kt != np.round(kt)):
        raise fail("kintree_table", f"expected integers of shape (2, {NUM_JOINTS}), got {kt.shape}")
    parents = kt[0].astype(np.int64)
    parents[0] = -1  # SMPL writes 4294967295 for the root
    if tuple(parents.tolist()) != PARENTS:
        raise fail("kintree_table", f"parents {parents.tolist()} differ from SMPL's {list(PARENTS)}")

    f = array("f")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise fail("f", f"expected integer shape (F, 3), got {f.dtype} {f.shape}")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= V):
        raise fail("f", f"face indices outside [0, {V})")

    posedirs = None
    if "posedirs" in arrays and arrays["posedirs"] is not None:
        pd = array("posedirs")
        if pd.ndim == 2 and pd.shape == (NUM_POSEDIRS, V * 3):  # smplx's processed layout
            pd = pd.reshape(NUM_POSEDIRS, V, 3).transpose(1, 2, 0)
        arrays = {**arrays, "posedirs": pd}
        posedirs = floats("posedirs", 3)
        if posedirs.shape != (V, 3, NUM_POSEDIRS):
            raise fail("posedirs", f"expected shape ({V}, 3, {NUM_POSEDIRS}), got {posedirs.shape}")
        if not np.any(posedirs):
            posedirs = None  # all-zero correctives: skip the work

    meta: dict[str, Any] = {}
    for key, value in arrays.items():
        if key in REQUIRED_KEYS or key == "posedirs":
            continue
        a = value.decode("latin1") if isinstance(value, bytes) else value
        if isinstance(a, np.ndarray) and a.dtype.kind in "US" and a.ndim == 0:
            a = str(a)
        if key == "meta_json":
            try:
                extra = json.loads(a) if isinstance(a, str) else None
            except (ValueError, RecursionError):
                extra = None
            if not isinstance(extra, dict):
                raise fail("meta_json", "is not a JSON object")
            meta.update(extra)
            continue
        meta[key] = a

    return BodyModel(v_template=v, shapedirs=shapedirs, J_regressor=J, weights=w, faces=f,
                     posedirs=posedirs, parents=parents, source=source, meta=meta)


def save_body_model(model: BodyModel, path: str | Path, extra: dict[str, np.ndarray] | None = None,
                    meta: dict[str, Any] | None = None) -> None:
    """Write ``model`` in the smplx ``.npz`` layout (float32), plus ``extra`` arrays and JSON meta."""
    kt = np.stack([model.parents, np.arange(NUM_JOINTS)]).astype(np.int64)
    kt[0, 0] = 4294967295  # as SMPL writes it
    out: dict[str, Any] = {
        "v_template": model.v_template.astype(np.float32),
        "shapedirs": model.shapedirs.astype(np.float32),
        "J_regressor": model.J_regressor.astype(np.float32),
        "weights": model.weights.astype(np.float32),
        "kintree_table": kt,
        "f": model.faces.astype(np.int32),
        "joint_names": np.asarray(model.joint_names),
    }
    if model.posedirs is not None:
        out["posedirs"] = model.posedirs.astype(np.float32)
    if meta:
        out["meta_json"] = np.asarray(json.dumps(meta, indent=1, sort_keys=True))
    out.update(extra or {})
    save_npz(path, compressed=True, **out)
