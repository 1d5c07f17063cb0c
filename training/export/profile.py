"""Export a trained model to a subject profile (``runtime.profile``): its ONNX graphs, the body's
joints and shape, the bounds, and the metadata that says how the profile was made.

The SDF path and the normal path are separate graphs (normals are needed only at mesh vertices);
both take the query points and the per-frame constants ``runtime.field`` computes. The SDF path
also gives each point's blend weights and offset, which the normal head takes in place of f_w and
f_def at a mesh vertex. The export is
checked against torch on random points and poses before the profile is written.
"""
from __future__ import annotations

import copy
import hashlib
import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from runtime.body import BodyModel, shape_body
from runtime.profile import FRAME_INPUTS, HEADED_OUTPUTS, OPTIONAL_INPUTS, write_profile
from runtime.skeleton import NUM_JOINTS
from training.model.config import ModelConfig
from training.export.runtime_graph import RuntimeGraph
from training.model.networks import Frames, NeuralGIF

OPSET = 17


class ExportError(RuntimeError):
    """The exported graphs disagree with torch, or a graph could not be exported."""


class FieldGraph(nn.Module):
    """One frame of ``model`` as an ONNX-friendly function of (points, per-frame constants): the
    reference the exported graph is checked against (the model's own forward)."""

    def __init__(self, model: nn.Module, output: str, features: bool = False) -> None:
        super().__init__()
        self.model, self.output, self.features = model, output, features
        self.input_names = list(FRAME_INPUTS)
        if getattr(model, "cfg", None) is not None and model.cfg.num_betas:
            self.input_names.append("betas")
        if getattr(model, "f_w", 1) is None:
            self.input_names.append("point_weights")
        if getattr(model, "takes_prior", False):
            self.input_names.append("body_weights")

    def forward(self, points, transforms, joints, rest_joints, pose, *extra):
        named = dict(zip(self.input_names[5:], extra))
        betas = named.get("betas")
        frames = Frames(transforms[None], joints[None], rest_joints[None], pose.reshape(1, NUM_JOINTS, 3),
                        None if betas is None else betas[None])
        pw = named.get("point_weights")
        prior = named.get("body_weights")
        extra = {} if prior is None else {"prior": prior[None]}  # stand-in models take no prior
        r = self.model(points[None], frames, point_weights=None if pw is None else pw[None], **extra,
                       with_sdf=self.output == "sdf", with_normals=self.output == "normal",
                       bounded=self.output == "sdf")
        if self.output == "normal":
            return r["normals"][0]
        if not self.features:
            return r["sdf"][0]
        off = r["offset"][0] + (r["shape_offset"][0] if "shape_offset" in r else 0.0)
        return r["sdf"][0], r["weights"][0], off


def _example_inputs(graph: nn.Module, n: int, rest_joints: np.ndarray, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random points around the body and a random pose, posed by runtime.body (and for the inputs a
    graph has beyond the frame's: random betas, blend weights, offsets)."""
    from runtime.body.lbs import pose_joints
    rng = np.random.default_rng(seed)
    pose = rng.normal(scale=0.3, size=72)
    trans = rng.normal(scale=0.2, size=3)
    joints, A = pose_joints(rest_joints, pose, trans)
    pts = joints[0][rng.integers(0, NUM_JOINTS, n)] + rng.normal(scale=0.15, size=(n, 3))
    f = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    args = [f(pts), f(A[0]), f(joints[0]), f(rest_joints), f(pose)]
    for name in graph.input_names[5:]:
        if name == "betas":  # random shapes: the check covers what the betas change
            args.append(f(rng.normal(size=graph.model.cfg.num_betas)))
        elif name == "offsets":
            args.append(f(rng.normal(scale=0.01, size=(n, 3))))
        else:
            args.append(f(rng.dirichlet(np.full(NUM_JOINTS, 0.3), size=n)))
    return tuple(args)


FOLD_TOLERANCE = 1e-4
"""Largest difference (float64) allowed between the folded runtime graph and the model's forward:
the two compute the same algebra in different orders (about 5e-7 on the SDF; up to 1.3e-5 on
normals at random far points, where a near-singular blend of rotations is normalised); a folding
error is orders larger."""

GRAPH_NAMES = {"sdf": ["sdf"], "normal": ["normals"], "normal_head": ["normals"]}
PER_POINT = ("points", "point_weights", "body_weights", "offsets")
"""Inputs with one row per point (the graph's dynamic axis)."""


def export_graph(model: nn.Module, output: str, rest_joints: np.ndarray, check_points: int = 4096,
                 tolerance: float = 1e-4, features: bool = False) -> tuple[bytes, dict[str, list], float]:
    """ONNX bytes of ``model``'s ``output`` path ("sdf", "normal", or for a Neural-GIF model
    "normal_head"; ``features``: the SDF path also gives ``weights`` and ``offsets``), its input
    spec, and the largest difference between onnxruntime and torch running the exported function
    over random points and poses.

    onnxruntime must agree with torch to ``tolerance`` beyond float32 rounding: at each point its
    error against the float64 function may exceed twice torch's own float32 error there by at most
    ``tolerance`` (a large network's normal at a near-singular blend of rotations differs by more
    than 1e-4 between any two float32 evaluations; a wrong graph differs where torch is exact). A
    folded graph must also equal the model's forward in float64 (to ``FOLD_TOLERANCE``); the normal
    head, fed the model's own blend weights and offsets, must equal its normal path."""
    import onnxruntime as ort
    neural = isinstance(model, NeuralGIF)
    if (output == "normal_head" or features) and not neural:
        raise ValueError(f"{output}: features and the normal head need a Neural-GIF model")
    # The reference: the model's own forward. What is exported: for Neural-GIF the same function with
    # its features folded into the first layers (runtime_graph.py).
    graph = FieldGraph(model, "normal" if output == "normal_head" else output, features=features).eval()
    exported = RuntimeGraph(model, output, features=features).eval() if neural else graph
    out_names = GRAPH_NAMES[output] + (["weights", "offsets"] if features else [])
    dtype = getattr(model, "autocast_dtype", None)
    if hasattr(model, "autocast_dtype"):
        model.autocast_dtype = None  # the exported graphs run in float32
    try:
        blob = _trace(exported, out_names, rest_joints)
        sess = ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
        kept = {i.name for i in sess.get_inputs()}
        exp64 = copy.deepcopy(exported).double()
        fold_check = _FoldCheck(model, output, graph, exp64) if exported is not graph else None
        worst = fold = excess = 0.0
        for seed in range(3):
            test = _example_inputs(exported, check_points, rest_joints, seed=seed + 1)
            t64 = [a.double() for a in test]
            with torch.no_grad():
                mine, exact = _arrays(exported(*test)), _arrays(exp64(*t64))
                keep = _long_normals(model, output, test) if neural and output != "sdf" else np.ones(len(test[0]), bool)
                if fold_check is not None:
                    fold = max(fold, fold_check(t64, keep))
            got = sess.run(out_names, {n: a.numpy() for n, a in zip(exported.input_names, test) if n in kept})
            for g, m, e in zip(got, mine, exact):
                g, m, e = (x.reshape(len(keep), -1)[keep] for x in (g, m, e))
                worst = max(worst, float(np.abs(g - m).max()))
                excess = max(excess, float((np.abs(g - e) - 2.0 * np.abs(m - e)).max()))
        if excess > tolerance:
            raise ExportError(f"{output} graph: onnxruntime differs from torch by {worst:.3g}, "
                              f"{excess:.3g} beyond float32 rounding (> {tolerance})")
        if fold > FOLD_TOLERANCE:
            what = "the normal head differs from the model's normal path" if output == "normal_head" else \
                "the folded runtime graph differs from the model"
            raise ExportError(f"{output} graph: {what} by {fold:.3g} in float64 (> {FOLD_TOLERANCE})")
    finally:
        if hasattr(model, "autocast_dtype"):
            model.autocast_dtype = dtype
    # The graph declares the inputs it kept (an input the function never reads is pruned by the exporter).
    spec = {n: list(FRAME_INPUTS.get(n) or OPTIONAL_INPUTS[n]) for n in exported.input_names if n in kept}
    return blob, spec, worst


def _trace(exported: nn.Module, out_names: list[str], rest_joints: np.ndarray) -> bytes:
    """The ONNX bytes of ``exported``, every per-point input and output with a dynamic length."""
    args = _example_inputs(exported, 64, rest_joints)
    buf = io.BytesIO()
    dyn = {**{n: {0: "N"} for n in exported.input_names if n in PER_POINT}, **{n: {0: "N"} for n in out_names}}
    with torch.no_grad():
        torch.onnx.export(exported, args, buf, input_names=exported.input_names, output_names=out_names,
                          dynamic_axes=dyn, opset_version=OPSET, dynamo=False)
    return buf.getvalue()


def _arrays(result: Any) -> list[np.ndarray]:
    """A graph's output or tuple of outputs as a list of arrays."""
    return [t.numpy() for t in (result if isinstance(result, tuple) else (result,))]


def _long_normals(model: NeuralGIF, output: str, args: list[torch.Tensor]) -> np.ndarray:
    """(P,) where the normal path's posed vector is at least a tenth of the median length: normalising a
    near-zero vector (far from any surface, where f_norm never trained and no mesh vertex lies) turns
    float32 rounding into any difference at all, so only these points are compared."""
    length = np.linalg.norm(RuntimeGraph(model, output, normalize=False).eval()(*args).numpy(), axis=-1)
    return length >= 0.1 * np.median(length)


class _FoldCheck:
    """The exported function against the model's own forward in float64 (exact algebra: float32 would
    only measure rounding). For the normal head: fed the SDF path's own weights and offsets, it must be
    the model's normal path."""

    def __init__(self, model: NeuralGIF, output: str, graph: FieldGraph, exp64: nn.Module) -> None:
        self.model, self.graph, self.exp64 = model, graph, exp64
        self.ref64 = copy.deepcopy(graph).double()
        self.sdf64 = copy.deepcopy(RuntimeGraph(model, "sdf", features=True)).double().eval() \
            if output == "normal_head" else None

    def __call__(self, t64: list[torch.Tensor], keep: np.ndarray) -> float:
        if self.sdf64 is None:
            pairs = list(zip(_arrays(self.exp64(*t64)), _arrays(self.ref64(*t64))))
        else:
            named = dict(zip(self.exp64.input_names, t64))
            if "body_weights" in self.graph.input_names:  # the head takes the blend, not what f_w refined
                rng = np.random.default_rng(len(t64[0]))
                named["body_weights"] = torch.as_tensor(rng.dirichlet(np.full(NUM_JOINTS, 0.3), size=len(t64[0])))
            ref_in = [named[n] for n in self.graph.input_names]
            _, named["point_weights"], named["offsets"] = self.sdf64(*ref_in)
            pairs = [(self.exp64(*(named[n] for n in self.exp64.input_names)).numpy(), self.ref64(*ref_in).numpy())]
            keep = _long_normals(self.model, "normal", [a.float() for a in ref_in])
        return max(float(np.abs(a - b).reshape(len(keep), -1)[keep].max()) for a, b in pairs)


def body_arrays(body: BodyModel, betas: np.ndarray | None, skin: bool = False,
                skin_shapes: bool = False) -> dict[str, np.ndarray]:
    """The body part of a profile: rest joints of the subject and how joints move with betas. With
    ``skin`` (graphs that take the nearest body vertex's weights) also the body's rest vertices for
    these betas and its skinning weights, which the runtime poses to find each point's nearest
    vertex; with ``skin_shapes`` (multi-subject) how those vertices move with betas."""
    nb = body.num_betas
    b = np.zeros(nb)
    if betas is not None:
        given = np.asarray(betas, dtype=np.float64).reshape(-1)[:nb]
        b[: len(given)] = given
    v, J = shape_body(body, b)
    jshape = np.einsum("jv,vcb->jcb", body.J_regressor, body.shapedirs)  # (24, 3, B)
    out = {"rest_joints": J[0].astype(np.float64), "parents": np.asarray(body.parents, np.int64),
           "betas": b, "joint_template": body.J_regressor @ body.v_template, "joint_shapedirs": jshape}
    if skin:
        out["skin_vertices"] = np.asarray(v[0], np.float32)
        out["skin_weights"] = np.asarray(body.weights, np.float32)
        if skin_shapes:
            out["skin_shapedirs"] = np.asarray(body.shapedirs, np.float32)
    return out


def body_reference(body: BodyModel) -> dict[str, Any]:
    """Which body the profile was trained on, by name and content hash (its arrays are not copied)."""
    from runtime.body.model import DEFAULT_BODY_PATH
    src = Path(body.source)
    ref: dict[str, Any] = {"source": "default" if src == DEFAULT_BODY_PATH else src.name,
                           "vertices": body.num_vertices, "num_betas": body.num_betas}
    if src.exists():
        ref["sha256"] = hashlib.sha256(src.read_bytes()).hexdigest()
    return ref


def export_profile(model: NeuralGIF, out: str | Path, body: BodyModel, betas: np.ndarray | None,
                   meta: dict[str, Any]) -> dict[str, Any]:
    """Write ``out`` (a .ngif profile); returns what was written (sizes, export check)."""
    t = time.perf_counter()
    arrays = body_arrays(body, betas, skin=model.f_w is None or model.takes_prior, skin_shapes=bool(model.cfg.num_betas))
    graphs, specs, errors = {}, {}, {}
    # The sdf graph also gives each point's blend weights and offset, and the normal head turns a
    # vertex's (interpolated from the SDF pass) into f_norm's normal without running f_w and f_def again.
    for g, outs in HEADED_OUTPUTS.items():
        blob, spec, worst = export_graph(model, g, arrays["rest_joints"], features=g == "sdf")
        graphs[g], errors[g] = blob, worst
        specs[g] = {"inputs": spec, "outputs": {k: list(v) for k, v in outs.items()}}
    full = {**meta, "graphs": specs, "body": body_reference(body), "export_check_max_abs_diff": errors}
    if model.cfg.contact_radius > 0:  # the runtime skins points in contact twice, as training did
        full["model"] = {**(meta.get("model") or {}), "contact_radius": float(model.cfg.contact_radius),
                         "contact_margin": float(model.cfg.contact_margin)}
    path = write_profile(out, full, graphs, arrays)
    return {"profile": str(path), "bytes": path.stat().st_size, "graph_bytes": {g: len(b) for g, b in graphs.items()},
            "export_max_abs_diff": errors, "seconds": round(time.perf_counter() - t, 2)}


def export_untrained(cfg: ModelConfig, out: str | Path, meta: dict[str, Any], seed: int = 0) -> dict[str, Any]:
    """A randomly initialised model of ``cfg`` (seeded) exported as a profile on the default body,
    by the same code as a trained one: a network size to time before training it, a fuzz seed."""
    from runtime.body import load_body_model
    torch.manual_seed(seed)
    return export_profile(NeuralGIF(cfg).eval(), out, load_body_model(), None, meta)


def pose_identity(pose: np.ndarray) -> str:
    """A short hash of a pose (rounded to 1e-5 rad), so evaluation can refuse frames a profile trained on."""
    q = np.round(np.asarray(pose, dtype=np.float64).reshape(-1)[:72] * 1e5).astype(np.int64)
    return hashlib.sha256(q.tobytes()).hexdigest()[:16]


def check_run_folder(run: str | Path) -> Path:
    """``run`` as a path, refused unless it holds a training work folder's config.json and checkpoint."""
    from training.train.loop import CHECKPOINT, TrainError
    run = Path(run)
    for need in ("config.json", CHECKPOINT):
        if not (run / need).is_file():
            raise TrainError(f"{run}: not a training work folder (no {need})")
    return run


def load_run_model(run: str | Path, bone_radii: Any = None) -> NeuralGIF:
    """The model of a training run's work folder (its config.json and last checkpoint), in eval mode.
    ``bone_radii`` (24,) replaces the checkpoint's (they are fitted after training, kept in the profile)."""
    import json

    from training.config import ConfigError, from_dict
    from training.model.config import saved_model_dict
    from training.train.config import TrainConfig
    from training.train.loop import CHECKPOINT, TrainError, checkpoint_model_config, load_model_state, read_checkpoint
    run = check_run_folder(run)
    meta, tensors = read_checkpoint(run / CHECKPOINT)
    try:
        saved = json.loads((run / "config.json").read_text())
        if isinstance(saved, dict):
            # the checkpoint's own model configuration, which always matches its tensors (config.json
            # is this folder's last command's); else config.json's, as that run was trained
            model = checkpoint_model_config(meta)
            if model is None and isinstance(saved.get("model"), dict):
                model = saved_model_dict(saved["model"])
            if model is not None:
                saved["model"] = model
        cfg = from_dict(TrainConfig, saved, str(run / "config.json") + ":")
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, ConfigError) as e:
        raise TrainError(f"{run}: unreadable run ({e})") from None
    model = NeuralGIF(cfg.model)
    load_model_state(model, tensors, str(run / CHECKPOINT))
    if bone_radii is not None:
        model.bone_radii.copy_(torch.as_tensor(np.asarray(bone_radii, dtype=np.float32)))
    return model.eval()


def from_dict_model(d: dict) -> Any:
    """A profile's recorded model settings as a ModelConfig (unknown or mistyped ones: ExportError)."""
    from training.config import ConfigError, from_dict
    from training.model.config import ModelConfig
    try:
        return from_dict(ModelConfig, d, "model")
    except ConfigError as e:
        raise ExportError(str(e)) from None


def reexport_profile(run: str | Path, like: str | Path, out: str | Path, command: str = "",
                     body_path: str | Path | None = None) -> dict[str, Any]:
    """Export the run ``run`` again, keeping every piece of metadata of its profile ``like`` (bounds,
    figures, commands, training poses): new graphs for the same trained networks. ``body_path``: the
    body it was trained on (the default body when None); a body other than the one ``like`` names is refused."""
    from runtime.body import load_body_model
    from runtime.profile import load_profile
    prof = load_profile(like)
    body = load_body_model(body_path)
    was, now = prof.meta.get("body") or {}, body_reference(body)
    if (was.get("sha256") and now.get("sha256") and was["sha256"] != now["sha256"]) or \
            was.get("vertices", now["vertices"]) != now["vertices"]:
        raise ExportError(f"{like} was trained on the body {was.get('source', '?')} ({was.get('vertices', '?')} "
                          f"vertices), not {now['source']} ({now['vertices']}): pass that body (--body)")
    # the same run: its schedule and seed, and the step it was exported at (another run of
    # the same networks, or this one stopped early, would carry that profile's figures and poses)
    from training.train.loop import CHECKPOINT, checkpoint_config, read_checkpoint_meta, schedule_dict
    ck = read_checkpoint_meta(check_run_folder(run) / CHECKPOINT)
    saved, train = checkpoint_config(ck), prof.meta.get("train")
    if saved and isinstance(train, dict):
        a, b = schedule_dict(saved), schedule_dict(train)
        diff = sorted(k for k in a if k in b and a[k] != b[k])
        if diff:
            k = diff[0]
            raise ExportError(f"{like}: its {k} is {json.dumps(b[k])}, the run {run}'s {json.dumps(a[k])}: "
                              "--like takes the profile this run made")
    steps = (prof.meta.get("training") or {}).get("steps")
    if isinstance(steps, int) and str(steps) != ck.get("step"):
        raise ExportError(f"{like} was made at step {steps}, the run {run}'s checkpoint is at step {ck.get('step')}: "
                          "--like takes the profile this run made (a stopped run: finish it with ngif train "
                          "... --resume, which exports it)")
    model = load_run_model(run, prof.meta.get("bounds", {}).get("bone_radii"))
    # ... and its networks, loaded once the header agrees: the profile this run made, not another
    # one's metadata (its training poses, figures, commands)
    from training.config import differing_fields, flat_dict, to_dict
    from training.model.config import saved_model_dict
    if isinstance(prof.meta.get("model"), dict):
        ran, made = to_dict(model.cfg), to_dict(from_dict_model(saved_model_dict(prof.meta["model"])))
        diff = differing_fields(ran, made)
        if diff:
            k = diff[0]
            raise ExportError(f"{like}: its model.{k} is {flat_dict(made).get(k)!r}, the run {run}'s is "
                              f"{flat_dict(ran).get(k)!r}: --like takes the profile this run made")
    meta = {k: v for k, v in prof.meta.items() if k not in ("format", "version", "graphs", "body",
                                                            "export_check_max_abs_diff")}
    meta["exports"] = [*prof.meta.get("exports", []), {"command": command, "from": str(run),
                                                      "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}]
    return export_profile(model, out, body, prof.betas, meta)
