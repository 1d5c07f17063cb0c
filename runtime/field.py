"""A subject's learned field in onnxruntime: signed distance and normals at posed points.

``SubjectField.set_frame`` poses the profile's rest joints once per frame (``runtime.body``'s
forward kinematics, the code training uses) and keeps the per-frame constants; ``sdf`` and
``normals`` then run the profile's ONNX graphs in cache-sized chunks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from runtime.body.lbs import pose_joints
from runtime.profile import Profile, ProfileError
from runtime.skeleton import POSE_DIM

WeightsFn = Callable[[np.ndarray], np.ndarray]
"""posed points (N, 3) -> blend weights (N, 24), for profiles without f_w."""


@dataclass(frozen=True)
class FieldConfig:
    """How the graphs run."""

    chunk: int = 8192
    """Points per graph call: 2k-16k beat one large batch here (cache-sized activations)."""
    threads: int = 0
    """onnxruntime intra-op threads (0: its default, all cores)."""
    providers: tuple[str, ...] = ()
    """Execution providers in order of preference; empty: CUDA when available, then CPU."""


@dataclass(frozen=True)
class FrameConstants:
    """What the graphs need besides the points, for one pose (float32)."""

    transforms: np.ndarray
    """(24, 4, 4) bone transforms B_i, rest -> posed, translation included."""
    joints: np.ndarray
    """(24, 3) posed joints."""
    rest_joints: np.ndarray
    """(24, 3)"""
    pose: np.ndarray
    """(72,) axis-angle."""
    betas: np.ndarray | None = None

    def feeds(self) -> dict[str, np.ndarray]:
        d = {"transforms": self.transforms, "joints": self.joints, "rest_joints": self.rest_joints, "pose": self.pose}
        if self.betas is not None:
            d["betas"] = self.betas
        return d


def frame_constants(profile: Profile, pose: np.ndarray, trans: np.ndarray | None = None,
                    betas: np.ndarray | None = None) -> FrameConstants:
    """Pose the profile's rest joints (for ``betas``, or the profile's own shape)."""
    pose = np.asarray(pose, dtype=np.float64).reshape(-1)
    if pose.shape != (POSE_DIM,):
        raise ValueError(f"pose: expected {POSE_DIM} values, got {pose.shape}")
    rest = profile.rest_joints_for(betas)
    joints, A = pose_joints(rest, pose, trans, profile.parents)
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    b = None
    if profile.takes_betas:
        b = f32(profile.betas if betas is None else np.resize(np.asarray(betas, float), profile.betas.shape))
    return FrameConstants(transforms=f32(A[0]), joints=f32(joints[0]), rest_joints=f32(rest), pose=f32(pose), betas=b)


class SubjectField:
    """The profile's SDF and normal graphs, evaluated for one frame at a time."""

    def __init__(self, profile: Profile, cfg: FieldConfig = FieldConfig(), weights_fn: WeightsFn | None = None) -> None:
        import onnxruntime as ort
        self.profile, self.cfg, self.weights_fn = profile, cfg, weights_fn
        if profile.needs_point_weights and weights_fn is None:
            raise ProfileError(f"{profile.path}: this profile copies blend weights from the nearest body vertex "
                               "(no f_w); it needs a weights_fn to evaluate")
        opts = ort.SessionOptions()
        if cfg.threads:
            opts.intra_op_num_threads = cfg.threads
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        available = ort.get_available_providers()
        providers = [p for p in (cfg.providers or ("CUDAExecutionProvider", "CPUExecutionProvider")) if p in available]
        self.sessions = {g: ort.InferenceSession(blob, opts, providers=providers) for g, blob in profile.graphs.items()}
        self.frame: FrameConstants | None = None
        self.queries = 0

    def set_frame(self, pose: np.ndarray, trans: np.ndarray | None = None, betas: np.ndarray | None = None) -> FrameConstants:
        self.frame = frame_constants(self.profile, pose, trans, betas)
        return self.frame

    def _run(self, graph: str, points: np.ndarray, width: int) -> np.ndarray:
        if self.frame is None:
            raise RuntimeError("set_frame() first")
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        out = np.empty((len(pts), width), dtype=np.float32)
        sess = self.sessions[graph]
        takes = self.profile.inputs[graph]
        feeds = {k: v for k, v in self.frame.feeds().items() if k in takes}
        name = sess.get_outputs()[0].name
        for i in range(0, len(pts), self.cfg.chunk):
            chunk = pts[i:i + self.cfg.chunk]
            f = {**feeds, "points": chunk}
            if "point_weights" in takes:
                f["point_weights"] = np.ascontiguousarray(self.weights_fn(chunk), dtype=np.float32)
            try:
                res = sess.run([name], f)[0]
            except RuntimeError as e:  # onnxruntime's errors: a graph that loads but cannot run
                raise ProfileError(f"{self.profile.path}: graphs.{graph}: fails to run ({str(e)[:200]})") from None
            if res.size != len(chunk) * width:
                raise ProfileError(f"{self.profile.path}: graphs.{graph}: gave shape {res.shape} for "
                                   f"{len(chunk)} points (expected {len(chunk)} x {width})")
            out[i:i + len(chunk)] = res.reshape(len(chunk), width)
        self.queries += len(pts)
        return out

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) posed points -> (N,) signed distance, metres, negative inside."""
        return self._run("sdf", points, 1)[:, 0]

    def normals(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) posed points -> (N, 3) unit outward normals predicted by f_norm."""
        return self._run("normal", points, 3)

    def posed_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box of this frame's posed joints grown by the profile's garment margin: where the surface can be."""
        if self.frame is None:
            raise RuntimeError("set_frame() first")
        m = self.profile.margin
        return self.frame.joints.min(0) - m, self.frame.joints.max(0) + m
