"""Subject profiles: the training -> runtime contract, one versioned ``.ngif`` file (a zip).

    profile.json   format, version, the graphs' inputs and outputs, the body reference and betas,
                   bounds and garment margin, the training configuration, evaluation figures,
                   the identities of the training poses, and the command that produced it
    sdf.onnx       posed points + per-frame constants -> signed distance (the SDF path); from
                   version 2 optionally also each point's blend weights and offset (``weights``,
                   ``offsets``), what the normal head takes
    normal.onnx    posed points + per-frame constants -> unit normal (the normal path, f_norm)
    normal_head.onnx  (optional, with the sdf graph's features) posed points, blend weights and
                   offsets + per-frame constants -> the same unit normal without f_w and f_def: the
                   runtime interpolates a vertex's features along its grid edge from the SDF pass
    body.npz       rest_joints (24, 3) of the subject's shape, parents (24,), betas (B,),
                   joint_template (24, 3) and joint_shapedirs (24, 3, B) (rest joints for other betas);
                   for graphs that take the nearest body vertex's weights also skin_vertices (V, 3)
                   (rest vertices for betas), skin_weights (V, 24) and, multi-subject, skin_shapedirs
                   (V, 3, B)

:func:`load_profile` checks the version, every graph input and output (name and shape, in the
manifest and in the ONNX files themselves) and the body arrays, and names what is wrong.
"""
from __future__ import annotations

import math

import functools
import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime import bundled
from runtime.fileio import EXPANSION_FLOOR, MAX_EXPANSION, ZIP_ERRORS, atomic_write, is_number, read_npz, why
from runtime.skeleton import NUM_JOINTS, PARENTS, POSE_DIM

PROFILE_FORMAT = "ngif-profile"
PROFILE_VERSION = 2
"""2: the sdf graph may give ``weights`` and ``offsets`` and the profile may hold ``normal_head``;
version 1 profiles (neither) load as they are."""
PROFILE_SUFFIX = ".ngif"

FRAME_INPUTS: dict[str, tuple[Any, ...]] = {
    "points": ("N", 3),  # the only input every graph must take
    "transforms": (NUM_JOINTS, 4, 4),
    "joints": (NUM_JOINTS, 3),
    "rest_joints": (NUM_JOINTS, 3),
    "pose": (POSE_DIM,),
}
"""What a graph may take: the query points and the per-frame constants (bone transforms B_i,
posed joints, rest joints, the 72 axis-angle pose values). A graph declares the ones it uses."""
OPTIONAL_INPUTS: dict[str, tuple[Any, ...]] = {"betas": ("B",), "point_weights": ("N", NUM_JOINTS),
                                              "body_weights": ("N", NUM_JOINTS), "offsets": ("N", 3)}
"""``betas`` for multi-subject models; ``point_weights`` for models without f_w (nearest-body
ablation) and for the normal head, with ``offsets`` (p_c - p_bar); ``body_weights``, the skinning
weights of each point's nearest posed body vertex, for models whose f_w refines them."""
GRAPH_OUTPUTS: dict[str, dict[str, tuple[Any, ...]]] = {"sdf": {"sdf": ("N",)}, "normal": {"normals": ("N", 3)}}
"""The graphs every profile holds and what each gives."""
FEATURE_OUTPUTS: dict[str, tuple[Any, ...]] = {"weights": ("N", NUM_JOINTS), "offsets": ("N", 3)}
"""What the sdf graph may give besides ``sdf`` (both or neither): each point's blend weights and
offset p_c - p_bar (f_def's, plus f_def-beta's)."""
HEAD_GRAPH = "normal_head"
HEAD_OUTPUTS: dict[str, tuple[Any, ...]] = {"normals": ("N", 3)}
HEADED_OUTPUTS: dict[str, dict[str, tuple[Any, ...]]] = {
    **GRAPH_OUTPUTS, "sdf": {**GRAPH_OUTPUTS["sdf"], **FEATURE_OUTPUTS}, HEAD_GRAPH: HEAD_OUTPUTS}
"""Every graph of a profile with a normal head, and what each gives (what the exporter writes)."""
HEAD_INPUTS = ("points", "point_weights", "offsets")
"""The optional normal head: it takes these (and the frame's constants) and needs the sdf graph's features."""


class ProfileError(ValueError):
    """A profile is missing, truncated or malformed; the message names the file and the field."""


@dataclass(frozen=True)
class Profile:
    """A loaded, validated subject profile."""

    path: Path
    meta: dict[str, Any]
    """profile.json."""
    graphs: dict[str, bytes]
    """``sdf``, ``normal`` and optionally ``normal_head``: serialised ONNX models."""
    rest_joints: np.ndarray
    """(24, 3) rest joints of the subject's shape, metres, Y up."""
    parents: np.ndarray
    """(24,)"""
    betas: np.ndarray
    """(B,) the subject's shape coefficients."""
    joint_template: np.ndarray
    """(24, 3) rest joints of the mean shape."""
    joint_shapedirs: np.ndarray
    """(24, 3, B) rest-joint offsets per beta: rest joints = template + shapedirs @ betas."""
    skin_vertices: np.ndarray | None = None
    """(V, 3) the body's rest vertices for ``betas``: for graphs that take the nearest posed body
    vertex's weights (``point_weights`` in the sdf graph, or ``body_weights``), else None."""
    skin_weights: np.ndarray | None = None
    """(V, 24) their skinning weights."""
    skin_shapedirs: np.ndarray | None = None
    """(V, 3, B) how the rest vertices move with betas (multi-subject profiles), else None."""
    inputs: dict[str, dict[str, tuple[Any, ...]]] = field(default_factory=dict)
    """Graph name -> its input names and shapes."""
    outputs: dict[str, dict[str, tuple[Any, ...]]] = field(default_factory=dict)
    """Graph name -> its output names and shapes."""

    @property
    def name(self) -> str:
        return str(self.meta.get("name", self.path.stem))

    @property
    def margin(self) -> float:
        """Metres the subject's surface reaches beyond the box of its posed joints (garments, head, hands)."""
        return float(self.meta["bounds"]["margin"])

    @property
    def needs_point_weights(self) -> bool:
        return "point_weights" in self.inputs["sdf"]

    @property
    def takes_body_weights(self) -> bool:
        """The graphs take each point's nearest posed body vertex's weights: as its blend weights
        (``point_weights``, no f_w) or as what f_w refines (``body_weights``)."""
        return self.needs_point_weights or any("body_weights" in spec for spec in self.inputs.values())

    @property
    def contact_radius(self) -> float:
        """Metres (``model.contact_radius``): a point whose nearest body vertex is on an arm, and that
        lies this close to a vertex off the arms, is skinned both ways and keeps the smaller signed
        distance (``runtime.skin.FrameSkin.contact``); 0: one skinning, the nearest vertex's."""
        return float((self.meta.get("model") or {}).get("contact_radius", 0.0))

    @property
    def contact_margin(self) -> float:
        """Metres (``model.contact_margin``): a point whose vertex off the arms is at most this much
        farther than its nearest (arm) vertex is in contact too, at any depth
        (``runtime.skin.contact_alternatives``); 0 (profiles before it): the radius alone."""
        return float((self.meta.get("model") or {}).get("contact_margin", 0.0))

    @property
    def has_skin(self) -> bool:
        """The profile holds the body's vertices and weights, so the runtime finds those weights itself."""
        return self.skin_vertices is not None

    def require_skin(self, needed: bool | None = None) -> None:
        """Refuse, naming the fix, a profile that holds no body to find the nearest body vertex's
        weights with (exported before profiles held it) when they are ``needed`` (default: when its
        graphs take them)."""
        if (self.takes_body_weights if needed is None else needed) and not self.has_skin:
            raise ProfileError(f"{self.path}: body.npz: skin_vertices: missing (this profile's graphs take the "
                               "nearest body vertex's weights; exported before profiles held the body: ngif export "
                               "--run RUN --like PROFILE --out NEW adds it; or give SubjectField a weights_fn)")

    def full_betas(self, betas: np.ndarray) -> np.ndarray:
        """(B,) ``betas`` as this profile's B coefficients: fewer given are padded with zeros, more are cut."""
        b = np.zeros(len(self.betas))
        given = np.asarray(betas, dtype=np.float64).reshape(-1)[: len(b)]
        b[: len(given)] = given
        return b

    @functools.cached_property
    def skin_weights64(self) -> np.ndarray:
        """``skin_weights`` in float64, made once, for posing the body each frame: numpy's einsum
        on float32 weights beside float64 transforms ran at half the speed (3.7 against 1.8 ms for
        the body's 13,718 vertices here), for the same values."""
        self.require_skin(needed=True)
        return np.asarray(self.skin_weights, dtype=np.float64)

    def skin_rest_vertices(self, betas: np.ndarray | None) -> np.ndarray:
        """(V, 3) the body's rest vertices for ``betas`` (the profile's own when None)."""
        self.require_skin(needed=True)
        if betas is None or self.skin_shapedirs is None:
            return self.skin_vertices
        return self.skin_vertices + self.skin_shapedirs @ (self.full_betas(betas) - self.betas).astype(np.float32)

    @property
    def has_normal_head(self) -> bool:
        """The sdf graph gives each point's blend weights and offset, and the normal head takes them."""
        return HEAD_GRAPH in self.graphs

    @property
    def takes_betas(self) -> bool:
        return "betas" in self.inputs["sdf"]

    def rest_joints_for(self, betas: np.ndarray | None) -> np.ndarray:
        """(24, 3) rest joints for ``betas`` (the profile's own when None)."""
        if betas is None:
            return self.rest_joints
        return self.joint_template + self.joint_shapedirs @ self.full_betas(betas)


def resolve_profile_path(name_or_path: str | Path | None) -> Path:
    """``default`` (or another bundled name, or None) -> its file; a path stays a path."""
    return bundled.resolve(bundled.PROFILES, name_or_path)


def _fail(path: Path, what: str) -> ProfileError:
    return ProfileError(f"{path}: {what}")


def _shape_ok(spec: tuple[Any, ...], declared: list[Any]) -> bool:
    if len(spec) != len(declared):
        return False
    return all((isinstance(d, (str, int)) and not isinstance(d, bool)) if isinstance(s, str) else
               (type(d) is int and s == d) for s, d in zip(spec, declared))


def _read_members(path: Path) -> dict[str, bytes]:
    """Every member of the profile's zip, with the archive's expansion bounded (no zip bombs)."""
    try:
        size = path.stat().st_size
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
            total = sum(i.file_size for i in infos)
            budget = max(EXPANSION_FLOOR, MAX_EXPANSION * size)
            if total > budget:
                raise _fail(path, f"its members would expand to {total} bytes from a {size}-byte file; not a profile")
            out = {}
            for i in infos:
                try:
                    out[i.filename] = z.read(i)
                except (*ZIP_ERRORS, RuntimeError) as e:
                    raise _fail(path, f"{i.filename}: unreadable ({why(e)})") from None
            return out
    except ProfileError:
        raise
    except ZIP_ERRORS as e:
        raise _fail(path, f"not a profile (a .ngif file is a zip archive; {why(e)})") from None


def load_profile(name_or_path: str | Path | None = None) -> Profile:
    """Read and validate a profile (a path or a bundled name such as ``default``)."""
    path = resolve_profile_path(name_or_path)
    if not path.exists():
        raise ProfileError(f"{path}: no such profile (bundled profiles: {bundled.names(bundled.PROFILES)})")
    members = _read_members(path)
    for need in ("profile.json", "body.npz"):
        if need not in members:
            raise _fail(path, f"{need}: missing (a profile holds profile.json, body.npz and its ONNX graphs)")
    try:
        meta = json.loads(members["profile.json"].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise _fail(path, f"profile.json: not valid JSON ({why(e)})") from None
    if not isinstance(meta, dict):
        raise _fail(path, "profile.json: expected a JSON object")
    _check_header(path, meta)
    graphs, inputs, outputs = {}, {}, {}
    declared = meta["graphs"] if isinstance(meta.get("graphs"), dict) else {}
    for g in [*GRAPH_OUTPUTS, *([HEAD_GRAPH] if HEAD_GRAPH in declared else [])]:
        spec = declared.get(g)
        if not isinstance(spec, dict) or not isinstance(spec.get("file"), str):
            raise _fail(path, f"graphs.{g}: missing (expected file, inputs, outputs)")
        if spec["file"] not in members:
            raise _fail(path, f"graphs.{g}.file: {spec['file']!r} is not in the profile")
        graphs[g] = members[spec["file"]]
        inputs[g], outputs[g] = _check_graph_spec(path, g, spec)
    if HEAD_GRAPH in graphs:
        if set(FEATURE_OUTPUTS) - set(outputs["sdf"]):
            raise _fail(path, f"graphs.{HEAD_GRAPH}: needs the sdf graph's outputs {sorted(FEATURE_OUTPUTS)}, "
                              f"which it does not give")
        lacking = [n for n in HEAD_INPUTS if n not in inputs[HEAD_GRAPH]]
        if lacking:
            raise _fail(path, f"graphs.{HEAD_GRAPH}.inputs: missing {', '.join(lacking)}")
    body = _read_body(path, members["body.npz"])
    takers = [g for g in inputs if "body_weights" in inputs[g]]
    if takers and "skin_vertices" not in body:
        raise _fail(path, f"body.npz: skin_vertices: missing (graphs.{takers[0]} takes body_weights, found from the "
                          "body's vertices and weights)")
    if "skin_vertices" in body and "betas" in inputs["sdf"] and "skin_shapedirs" not in body:
        raise _fail(path, "body.npz: skin_shapedirs: missing (a multi-subject profile's body vertices must follow "
                          "its betas)")
    prof = Profile(path=path, meta=meta, graphs=graphs, inputs=inputs, outputs=outputs, **body)
    _check_onnx(prof)
    return prof


def _check_header(path: Path, meta: dict) -> None:
    if meta.get("format") != PROFILE_FORMAT:
        raise _fail(path, f"format: expected {PROFILE_FORMAT!r}, got {meta.get('format')!r}")
    v = meta.get("version")
    if isinstance(v, bool) or not isinstance(v, int):  # JSON true is no version 1
        raise _fail(path, f"version: expected an integer, got {v!r}")
    if v > PROFILE_VERSION:
        raise _fail(path, f"version: {v} is newer than this ngif reads ({PROFILE_VERSION}); update ngif")
    if v < 1:
        raise _fail(path, f"version: {v} is not a profile version")
    tp = meta.get("training_poses", [])
    if not isinstance(tp, list) or not all(isinstance(x, str) for x in tp):
        raise _fail(path, "training_poses: expected a list of pose identities (strings)")
    model = meta.get("model", {})
    r = model.get("contact_radius", 0.0) if isinstance(model, dict) else None
    if not is_number(r) or not (0 <= r <= 0.5):
        raise _fail(path, f"model.contact_radius: expected metres in [0, 0.5], got {r!r}"
                    if isinstance(model, dict) else f"model: expected an object, got {type(model).__name__}")
    m = model.get("contact_margin", 0.0)
    if not is_number(m) or not (0 <= m <= 0.5):
        raise _fail(path, f"model.contact_margin: expected metres in [0, 0.5], got {m!r}")
    b = meta.get("bounds")
    if not isinstance(b, dict) or not is_number(b.get("margin")) or not (0 < b["margin"] < 2):
        raise _fail(path, f"bounds.margin: expected metres in (0, 2), got {None if not isinstance(b, dict) else b.get('margin')!r}")
    r = b.get("bone_radii")
    if r is not None and (not isinstance(r, list) or len(r) != 24 or not all(
            is_number(x) and math.isfinite(x) and x >= 0 for x in r)):
        raise _fail(path, "bounds.bone_radii: expected 24 radii in metres (finite, 0 or more)")
    if not isinstance(meta.get("body", {}), dict):
        raise _fail(path, f"body: expected an object (the body's name, hash and vertex count), got "
                          f"{type(meta.get('body')).__name__}")


def _allowed_outputs(g: str) -> list[dict[str, tuple[Any, ...]]]:
    """The output sets graph ``g`` may declare."""
    if g == "sdf":  # version 1 gives the distance alone
        return [GRAPH_OUTPUTS["sdf"], HEADED_OUTPUTS["sdf"]]
    return [HEADED_OUTPUTS[g]]


def _check_graph_spec(path: Path, g: str, spec: dict) -> tuple[dict[str, tuple[Any, ...]], dict[str, tuple[Any, ...]]]:
    declared = spec.get("inputs")
    if not isinstance(declared, dict):
        raise _fail(path, f"graphs.{g}.inputs: expected an object of name -> shape")
    if "points" not in declared:
        raise _fail(path, f"graphs.{g}.inputs.points: missing (expected shape {list(FRAME_INPUTS['points'])})")
    known = {**FRAME_INPUTS, **OPTIONAL_INPUTS}
    inputs: dict[str, tuple[Any, ...]] = {}
    for name, value in declared.items():
        if name not in known:
            raise _fail(path, f"graphs.{g}.inputs.{name}: unknown input (known: {', '.join(known)})")
        if not isinstance(value, list) or not _shape_ok(known[name], value):
            raise _fail(path, f"graphs.{g}.inputs.{name}: shape {value!r}, expected {list(known[name])}")
        inputs[name] = tuple(value)
    declared_out = spec.get("outputs")
    allowed = _allowed_outputs(g)
    outs = next((o for o in allowed if isinstance(declared_out, dict) and set(declared_out) == set(o)), None)
    if outs is None:
        expected = " or ".join(str(sorted(o)) for o in allowed)
        raise _fail(path, f"graphs.{g}.outputs: expected {expected}, got {declared_out!r}")
    for name, shape in outs.items():
        if not isinstance(declared_out[name], list) or not _shape_ok(shape, declared_out[name]):
            raise _fail(path, f"graphs.{g}.outputs.{name}: shape {declared_out[name]!r}, expected {list(shape)}")
    return inputs, dict(outs)


BODY_BOUNDS = {"rest_joints": 10.0, "joint_template": 10.0, "betas": 10.0, "joint_shapedirs": 10.0,
               "skin_vertices": 10.0, "skin_shapedirs": 10.0}
"""Largest magnitude each body array may hold: a body's joints within 10 m of its origin (1e300 made
the grid's cell counts overflow, a traceback), betas within +-10 as --betas takes them."""


def _check_bound(path: Path, k: str, a: np.ndarray) -> None:
    """Refuse body array ``k`` where it holds a value past :data:`BODY_BOUNDS` (no bound: nothing to check)."""
    if k in BODY_BOUNDS and a.size and np.abs(a).max() > BODY_BOUNDS[k]:
        raise _fail(path, f"body.npz: {k}: values up to {np.abs(a).max():.3g}, expected within "
                          f"+-{BODY_BOUNDS[k]:g}{' m' if k in ('rest_joints', 'joint_template') else ''}")


def _read_body(path: Path, raw: bytes) -> dict[str, np.ndarray]:
    arrays = read_npz(raw, ProfileError, name=f"{path}: body.npz")
    need = {"rest_joints": (NUM_JOINTS, 3), "parents": (NUM_JOINTS,), "betas": None,
            "joint_template": (NUM_JOINTS, 3), "joint_shapedirs": None}
    out = {}
    for k, shape in need.items():
        if k not in arrays:
            raise _fail(path, f"body.npz: {k}: missing")
        a = arrays[k]
        if shape is not None and a.shape != shape:
            raise _fail(path, f"body.npz: {k}: shape {a.shape}, expected {shape}")
        if a.dtype.kind not in "fiu":
            raise _fail(path, f"body.npz: {k}: not numeric ({a.dtype})")
        if not np.all(np.isfinite(a)):
            raise _fail(path, f"body.npz: {k}: NaN/inf")
        _check_bound(path, k, a)
        out[k] = a.astype(np.int64 if k == "parents" else np.float64)
    if out["betas"].ndim != 1:
        raise _fail(path, f"body.npz: betas: expected (B,), got {out['betas'].shape}")
    nb = out["betas"].shape[0]
    if out["joint_shapedirs"].shape != (NUM_JOINTS, 3, nb):
        raise _fail(path, f"body.npz: joint_shapedirs: shape {out['joint_shapedirs'].shape}, expected {(NUM_JOINTS, 3, nb)}")
    out["parents"][0] = -1
    if tuple(out["parents"].tolist()) != PARENTS:
        raise _fail(path, f"body.npz: parents: {out['parents'].tolist()} differ from SMPL's {list(PARENTS)}")
    out.update(_read_skin(path, arrays, nb))
    return out


MAX_SKIN_VERTICES = 200_000
"""Most body vertices a profile may hold (SMPL has 6,890, the default body 13,718, SMPL-X 10,475):
the runtime builds a search tree over them every frame."""


def _read_skin(path: Path, arrays: dict[str, np.ndarray], nb: int) -> dict[str, np.ndarray]:
    """The optional body vertices and skinning weights (both or neither), and their shape directions."""
    have = [k for k in ("skin_vertices", "skin_weights") if k in arrays]
    if not have:
        if "skin_shapedirs" in arrays:
            raise _fail(path, "body.npz: skin_shapedirs without skin_vertices and skin_weights")
        return {}
    if len(have) == 1:
        raise _fail(path, f"body.npz: {have[0]} without {'skin_weights' if have[0] == 'skin_vertices' else 'skin_vertices'}")
    sv = arrays["skin_vertices"]
    V = sv.shape[0] if sv.ndim == 2 else -1
    want = {"skin_vertices": (V, 3), "skin_weights": (V, NUM_JOINTS), "skin_shapedirs": (V, 3, nb)}
    out = {}
    for k in ("skin_vertices", "skin_weights", "skin_shapedirs"):
        if k not in arrays:
            continue
        a = arrays[k]
        if not 1 <= V <= MAX_SKIN_VERTICES or a.shape != want[k]:
            expected = want[k] if 1 <= V <= MAX_SKIN_VERTICES else f"(V, 3), 1 <= V <= {MAX_SKIN_VERTICES}"
            raise _fail(path, f"body.npz: {k}: shape {a.shape}, expected {expected}")
        if a.dtype.kind != "f":
            raise _fail(path, f"body.npz: {k}: expected floats, got {a.dtype}")
        b = np.ascontiguousarray(a, dtype=np.float32)
        if not np.all(np.isfinite(b)):  # after the cast: 1e300 in float64 is inf in float32
            raise _fail(path, f"body.npz: {k}: NaN/inf (as float32)")
        _check_bound(path, k, b)
        out[k] = b
    w = out["skin_weights"]
    if w.min() < 0 or np.abs(w.sum(1) - 1).max() > 1e-3:
        raise _fail(path, "body.npz: skin_weights: expected non-negative rows summing to 1")
    return out


REFUSED_OPS = frozenset({"Loop", "If", "Scan", "SequenceMap"})
"""ONNX operators a profile's graphs may not use: the exporter writes none of them, and a loop of
10^12 iterations hung ``ngif record`` past SIGTERM (onnxruntime holds the main thread)."""


def _varint(b: bytes, i: int) -> tuple[int, int]:
    n = shift = 0
    while True:
        if i >= len(b) or shift > 63:
            raise ValueError("a truncated or overlong varint")
        n |= (b[i] & 0x7F) << shift
        i += 1
        if not b[i - 1] & 0x80:
            return n, i
        shift += 7


def _fields(b: bytes):
    """(field number, wire type, value) of a protobuf message: ints for varints, bytes for the rest."""
    i = 0
    while i < len(b):
        key, i = _varint(b, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(b, i)
        elif wire == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        elif wire in (1, 5):
            v, i = b[i:i + (8 if wire == 1 else 4)], i + (8 if wire == 1 else 4)
        else:
            raise ValueError(f"wire type {wire}")
        yield field, wire, v


def onnx_operators(blob: bytes) -> tuple[set[str], bool]:
    """(the operator types of an ONNX model's graph, whether anything runs outside it): read from the
    protobuf itself (the runtime installs without the onnx package). ModelProto.graph is field 7,
    ModelProto.functions 25; GraphProto.node 1; NodeProto.op_type 4, .domain 7, .attribute 5, whose
    subgraphs are fields 6 and 11."""
    ops, other = set(), False
    for f, w, v in _fields(blob):
        if f == 25 and w == 2:
            other = True  # local functions: operators defined in the file
        if f != 7 or w != 2:
            continue
        for nf, nw, node in _fields(v):
            if nf != 1 or nw != 2:
                continue
            for kf, kw, kv in _fields(node):
                if kf == 4 and kw == 2:
                    ops.add(kv.decode("utf-8", "replace"))
                elif kf == 7 and kw == 2 and kv not in (b"", b"ai.onnx"):
                    other = True  # a custom domain's operator
                elif kf == 5 and kw == 2 and any(af in (6, 11) for af, _, _ in _fields(kv)):
                    other = True  # a subgraph in an attribute
    return ops, other


def _check_onnx(prof: Profile) -> None:
    """The ONNX files themselves must take and give what the manifest says, with no operator that
    loops (:data:`REFUSED_OPS`), runs a subgraph or comes from outside ONNX's own set."""
    import onnxruntime as ort
    for g, blob in prof.graphs.items():
        try:
            ops, other = onnx_operators(blob)
        except ValueError as e:
            raise _fail(prof.path, f"graphs.{g}: not a readable ONNX model ({e})") from None
        if ops & REFUSED_OPS:
            raise _fail(prof.path, f"graphs.{g}: uses {sorted(ops & REFUSED_OPS)[0]}, which a profile may not "
                                   f"(no exported graph loops or branches)")
        if other:
            raise _fail(prof.path, f"graphs.{g}: holds a subgraph, a local function or an operator outside ONNX's "
                                   "own set, which a profile may not")
        try:
            sess = ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for a broken model
            raise _fail(prof.path, f"graphs.{g}: not a loadable ONNX model ({type(e).__name__}: {str(e)[:200]})") from None
        got = {i.name: i.shape for i in sess.get_inputs()}
        want = prof.inputs[g]
        if set(got) != set(want):
            raise _fail(prof.path, f"graphs.{g}: the ONNX graph takes {sorted(got)}, the manifest says {sorted(want)}")
        for name, shape in want.items():
            if not _shape_ok(shape, [d if isinstance(d, int) else str(d) for d in got[name]]):
                raise _fail(prof.path, f"graphs.{g}.inputs.{name}: the ONNX graph has shape {got[name]}, "
                                       f"the manifest {list(shape)}")
        outs = {o.name for o in sess.get_outputs()}
        if outs != set(prof.outputs[g]):
            raise _fail(prof.path, f"graphs.{g}: the ONNX graph gives {sorted(outs)}, the manifest says {sorted(prof.outputs[g])}")


def write_profile(path: str | Path, meta: dict[str, Any], graphs: dict[str, bytes], body: dict[str, np.ndarray]) -> Path:
    """Write a profile atomically (a temporary name, then a rename). ``meta`` gets format and version."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": PROFILE_FORMAT, "version": PROFILE_VERSION, **meta}
    meta["graphs"] = {g: {**meta["graphs"][g], "file": f"{g}.onnx"} for g in graphs}
    buf = io.BytesIO()
    np.savez(buf, **body)
    with atomic_write(path) as f, zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("profile.json", json.dumps(meta, indent=1, sort_keys=True))
        for g, blob in graphs.items():
            z.writestr(f"{g}.onnx", blob)
        z.writestr("body.npz", buf.getvalue())
    return path


def update_profile_meta(path: str | Path, changes: dict[str, Any]) -> Path:
    """Merge ``changes`` into a profile's profile.json (evaluation figures, say), atomically."""
    path = resolve_profile_path(path)
    prof = load_profile(path)
    meta = {**prof.meta, **changes}
    with zipfile.ZipFile(path) as z:
        body = read_npz(z.read("body.npz"), ProfileError, name=f"{path}: body.npz")
    return write_profile(path, meta, prof.graphs, body)
