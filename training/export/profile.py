"""Export a trained model to a subject profile (``runtime.profile``): two ONNX graphs, the body's
joints and shape, the bounds, and the metadata that says how the profile was made.

The SDF path and the normal path are separate graphs (normals are needed only at mesh vertices);
both take the query points and the per-frame constants ``runtime.field`` computes. The export is
checked against torch on random points and poses before the profile is written.
"""
from __future__ import annotations

import hashlib
import io
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from runtime.body import BodyModel, shape_body
from runtime.profile import FRAME_INPUTS, GRAPH_OUTPUTS, OPTIONAL_INPUTS, write_profile
from runtime.skeleton import NUM_JOINTS
from training.model.config import ModelConfig
from training.export.runtime_graph import RuntimeGraph
from training.model.networks import Frames, NeuralGIF

OPSET = 17


class ExportError(RuntimeError):
    """The exported graphs disagree with torch, or a graph could not be exported."""


class FieldGraph(nn.Module):
    """One frame of ``model`` as an ONNX-friendly function of (points, per-frame constants)."""

    def __init__(self, model: nn.Module, output: str) -> None:
        super().__init__()
        self.model, self.output = model, output
        self.input_names = list(FRAME_INPUTS)
        if getattr(model, "cfg", None) is not None and model.cfg.num_betas:
            self.input_names.append("betas")
        if getattr(model, "f_w", 1) is None:
            self.input_names.append("point_weights")

    def forward(self, points, transforms, joints, rest_joints, pose, *extra):
        named = dict(zip(self.input_names[5:], extra))
        betas = named.get("betas")
        frames = Frames(transforms[None], joints[None], rest_joints[None], pose.reshape(1, NUM_JOINTS, 3),
                        None if betas is None else betas[None])
        pw = named.get("point_weights")
        r = self.model(points[None], frames, point_weights=None if pw is None else pw[None],
                       with_sdf=self.output == "sdf", with_normals=self.output == "normal",
                       bounded=self.output == "sdf")
        return r["sdf"][0] if self.output == "sdf" else r["normals"][0]


def _example_inputs(graph: FieldGraph, n: int, rest_joints: np.ndarray, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random points around the body and a random pose, posed by runtime.body."""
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
        else:
            w = rng.dirichlet(np.full(NUM_JOINTS, 0.3), size=n)
            args.append(f(w))
    return tuple(args)


FOLD_TOLERANCE = 1e-4
"""Largest difference (float64) allowed between the folded runtime graph and the model's forward:
the two compute the same algebra in different orders (about 5e-7 on the SDF; up to 1.3e-5 on
normals at random far points, where a near-singular blend of rotations is normalised); a folding
error is orders larger."""


def export_graph(model: nn.Module, output: str, rest_joints: np.ndarray, check_points: int = 4096,
                 tolerance: float = 1e-4) -> tuple[bytes, dict[str, list], float]:
    """ONNX bytes of ``model``'s ``output`` path ("sdf" or "normal"), its input spec, and the largest
    difference between onnxruntime and torch running the exported function over random points and
    poses (must stay under ``tolerance``); a folded graph must also equal the model's forward in
    float64 (to ``FOLD_TOLERANCE``)."""
    import onnxruntime as ort
    graph = FieldGraph(model, output).eval()  # the reference: the model's own forward
    # What is exported: for Neural-GIF the same function with its features folded into the first
    # layers (runtime_graph.py); the check below compares it with the reference.
    exported = RuntimeGraph(model, output).eval() if isinstance(model, NeuralGIF) else graph
    dtype = getattr(model, "autocast_dtype", None)
    if hasattr(model, "autocast_dtype"):
        model.autocast_dtype = None  # the exported graphs run in float32
    try:
        args = _example_inputs(graph, 64, rest_joints)
        out_name = next(iter(GRAPH_OUTPUTS[output]))
        buf = io.BytesIO()
        dyn = {"points": {0: "N"}, out_name: {0: "N"}}
        if "point_weights" in graph.input_names:
            dyn["point_weights"] = {0: "N"}
        with torch.no_grad():
            torch.onnx.export(exported, args, buf, input_names=graph.input_names, output_names=[out_name],
                              dynamic_axes=dyn, opset_version=OPSET, dynamo=False)
        blob = buf.getvalue()
        sess = ort.InferenceSession(blob, providers=["CPUExecutionProvider"])
        # Two checks: onnxruntime against torch running the exported function (float32 both), and,
        # when that function is the folded one, the folding against the model's own forward in float64
        # (exact algebra: float32 would only measure rounding, which normalising a short normal
        # amplifies at points far from any surface).
        folded = exported is not graph
        if folded:
            import copy
            ref64, exp64 = copy.deepcopy(graph).double(), copy.deepcopy(exported).double()
        # Normals are compared where f_norm's posed vector is not short (at least a tenth of the median):
        # normalising a near-zero vector (far from any surface, where f_norm never trained and no
        # mesh vertex lies) turns float32 rounding into any difference at all.
        raw = RuntimeGraph(model, "normal", normalize=False).eval() if folded and output == "normal" else None
        worst = fold = 0.0
        for seed in range(3):
            test = _example_inputs(graph, check_points, rest_joints, seed=seed + 1)
            with torch.no_grad():
                mine = exported(*test).numpy()
                if folded:
                    t64 = [a.double() for a in test]
                    fold_d = (exp64(*t64) - ref64(*t64)).abs().numpy()
                keep = np.ones(len(mine), dtype=bool)
                if raw is not None:
                    length = np.linalg.norm(raw(*test).numpy(), axis=-1)
                    keep = length >= 0.1 * np.median(length)
            kept = {i.name for i in sess.get_inputs()}
            got = sess.run(None, {n: a.numpy() for n, a in zip(graph.input_names, test) if n in kept})[0]
            worst = max(worst, float(np.abs(got - mine)[keep].max()))
            if folded:
                fold = max(fold, float(fold_d[keep].max()))
        if worst > tolerance:
            raise ExportError(f"{output} graph: onnxruntime differs from torch by {worst:.3g} (> {tolerance})")
        if fold > FOLD_TOLERANCE:
            raise ExportError(f"{output} graph: the folded runtime graph differs from the model by {fold:.3g} "
                              f"in float64 (> {FOLD_TOLERANCE})")
    finally:
        if hasattr(model, "autocast_dtype"):
            model.autocast_dtype = dtype
    # The graph declares the inputs it kept (an input the function never reads is pruned by the exporter).
    kept = [i.name for i in sess.get_inputs()]
    spec = {n: list(FRAME_INPUTS.get(n) or OPTIONAL_INPUTS[n]) for n in graph.input_names if n in kept}
    return blob, spec, worst


def body_arrays(body: BodyModel, betas: np.ndarray | None) -> dict[str, np.ndarray]:
    """The body part of a profile: rest joints of the subject and how joints move with betas."""
    nb = body.num_betas
    b = np.zeros(nb)
    if betas is not None:
        given = np.asarray(betas, dtype=np.float64).reshape(-1)[:nb]
        b[: len(given)] = given
    _, J = shape_body(body, b)
    jshape = np.einsum("jv,vcb->jcb", body.J_regressor, body.shapedirs)  # (24, 3, B)
    return {"rest_joints": J[0].astype(np.float64), "parents": np.asarray(body.parents, np.int64),
            "betas": b, "joint_template": body.J_regressor @ body.v_template, "joint_shapedirs": jshape}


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
    arrays = body_arrays(body, betas)
    graphs, specs, errors = {}, {}, {}
    for g in GRAPH_OUTPUTS:
        blob, spec, worst = export_graph(model, g, arrays["rest_joints"])
        graphs[g], errors[g] = blob, worst
        specs[g] = {"inputs": spec, "outputs": {k: list(v) for k, v in GRAPH_OUTPUTS[g].items()}}
    full = {**meta, "graphs": specs, "body": body_reference(body), "export_check_max_abs_diff": errors}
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


def load_run_model(run: str | Path, bone_radii: Any = None) -> NeuralGIF:
    """The model of a training run's work folder (its config.json and last checkpoint), in eval mode.
    ``bone_radii`` (24,) replaces the checkpoint's (they are fitted after training, kept in the profile)."""
    import json

    from training.config import load_config
    from training.train.config import TrainConfig
    from training.train.loop import CHECKPOINT, TrainError, load_model_state, read_checkpoint
    run = Path(run)
    for need in ("config.json", CHECKPOINT):
        if not (run / need).is_file():
            raise TrainError(f"{run}: not a training work folder (no {need})")
    try:
        cfg = load_config(TrainConfig, run / "config.json")
    except (OSError, json.JSONDecodeError) as e:
        raise TrainError(f"{run}: unreadable run ({e})") from None
    _, tensors = read_checkpoint(run / CHECKPOINT)
    model = NeuralGIF(cfg.model)
    load_model_state(model, tensors)
    if bone_radii is not None:
        model.bone_radii.copy_(torch.as_tensor(np.asarray(bone_radii, dtype=np.float32)))
    return model.eval()


def reexport_profile(run: str | Path, like: str | Path, out: str | Path, command: str = "") -> dict[str, Any]:
    """Export the run ``run`` again, keeping every piece of metadata of its profile ``like`` (bounds,
    figures, commands, training poses): new graphs for the same trained networks."""
    from runtime.body import load_body_model
    from runtime.profile import load_profile
    prof = load_profile(like)
    model = load_run_model(run, prof.meta.get("bounds", {}).get("bone_radii"))
    meta = {k: v for k, v in prof.meta.items() if k not in ("format", "version", "graphs", "body",
                                                            "export_check_max_abs_diff")}
    meta["exports"] = [*prof.meta.get("exports", []), {"command": command, "from": str(run),
                                                      "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}]
    return export_profile(model, out, load_body_model(), prof.betas, meta)
