"""A subject's learned field in onnxruntime: signed distance and normals at posed points.

``SubjectField.set_frame`` poses the profile's rest joints once per frame (``runtime.body``'s
forward kinematics, the code training uses) and keeps the per-frame constants; ``sdf`` and
``normals`` then run the profile's ONNX graphs in cache-sized chunks.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import Callable

import numpy as np

from runtime.body.lbs import pose_joints
from runtime.profile import HEAD_GRAPH, Profile, ProfileError
from runtime.skeleton import NUM_JOINTS, POSE_DIM

WeightsFn = Callable[[np.ndarray], np.ndarray]
"""posed points (N, 3) -> the nearest body vertex's weights (N, 24), for profiles whose graphs take
them and hold no body vertices to find them (:mod:`runtime.skin` does it for those that do)."""


@dataclass(frozen=True)
class FieldConfig:
    """How the graphs run."""

    chunk: int = 8192
    """Points per graph call: 2k-16k beat one large batch here (cache-sized activations)."""
    threads: int = 0
    """CPU threads the field uses (0: one per core): that many workers, or with ``workers=1`` the
    size of onnxruntime's own thread pool."""
    workers: int = 0
    """Python threads that run graph calls side by side, each on its own share of the points, with
    every operator on one thread, so the field uses ``workers`` threads (0: as many as ``threads``;
    on CUDA always one). 1: a single caller whose operators use onnxruntime's thread pool of
    ``threads``. The chunks' Gemms (8k x 128 @ 128 x 128) and the operators between them split
    poorly over onnxruntime's threads: on two cores here two workers make a tracked frame at 128
    cells 1.4x faster (``ngif bench runtime --workers``)."""
    min_split: int = 512
    """Smallest share of a call worth handing to another worker (fewer points run in one piece)."""
    providers: tuple[str, ...] = ()
    """Execution providers in order of preference; empty: CUDA when available (``onnxruntime-gpu``
    and a GPU), then CPU."""
    precision: str = "fp32"
    """``fp32`` (the profile's graphs as exported) or ``int8`` (dynamic int8 quantisation of the
    constant-weight layers at load, through onnxruntime.quantization, which needs the ``onnx``
    package). ``ngif bench runtime --precision int8`` measures what it costs in accuracy."""
    spin: bool = True
    """Let onnxruntime's worker threads spin between calls (with ``workers=1``: faster for the many
    small calls of a frame; off saves CPU when idle)."""
    tree: str = "auto"
    """Profiles that take the nearest posed body vertex's weights (ablation (a), residual f_w): the
    k-d tree that finds it, ``pykdtree`` (about 2x as fast as cKDTree on one thread here; one
    thread per field worker, each on its share of the points), ``scipy`` (cKDTree) or ``auto``
    (pykdtree when installed). Both give the same vertices."""
    flush_denormals: bool = True
    """Flush subnormal floats to zero in the graphs (onnxruntime's ``session.set_denormal_as_zero``):
    the softmax of f_w and the leaky slopes make them, and a CPU takes many cycles for each."""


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
    origin: np.ndarray | None = None
    """(3,) float64: the world point the graphs' inputs are taken relative to (the posed pelvis), so a
    subject far from the world's 0 keeps float32's precision (the networks see only positions
    relative to the joints and the pelvis, so the answers do not change)."""
    local_transforms: np.ndarray | None = None
    """(24, 4, 4) ``transforms`` with their translations relative to ``origin``."""
    local_joints: np.ndarray | None = None
    """(24, 3) ``joints`` relative to ``origin``."""

    def feeds(self) -> dict[str, np.ndarray]:
        """The graphs' per-frame inputs (positions relative to ``origin``)."""
        local = self.local_transforms is not None
        d = {"transforms": self.local_transforms if local else self.transforms,
             "joints": self.local_joints if local else self.joints, "rest_joints": self.rest_joints, "pose": self.pose}
        if self.betas is not None:
            d["betas"] = self.betas
        return d


def frame_constants(profile: Profile, pose: np.ndarray, trans: np.ndarray | None = None,
                    betas: np.ndarray | None = None) -> FrameConstants:
    """Pose the profile's rest joints (for ``betas``, or the profile's own shape)."""
    pose = np.asarray(pose, dtype=np.float64).reshape(-1)
    if pose.shape != (POSE_DIM,):
        raise ValueError(f"pose: expected {POSE_DIM} values, got {pose.shape}")
    if betas is not None and not profile.takes_betas and not np.allclose(profile.full_betas(betas), profile.betas):
        # its networks learned one body: another skeleton under them makes no surface worth showing
        raise ValueError(f"betas: {profile.path} is a single-subject profile (its body shape is fixed); "
                         "pass betas=None")
    rest = profile.rest_joints_for(betas)
    joints, A = pose_joints(rest, pose, trans, profile.parents)
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    b = None
    if profile.takes_betas:
        b = f32(profile.betas if betas is None else profile.full_betas(betas))
    origin = np.asarray(joints[0, 0], dtype=np.float64).copy()
    local = np.array(A[0], dtype=np.float64)
    local[:, :3, 3] -= origin
    return FrameConstants(transforms=f32(A[0]), joints=f32(joints[0]), rest_joints=f32(rest), pose=f32(pose), betas=b,
                          origin=origin, local_transforms=f32(local), local_joints=f32(joints[0] - origin))


def quantize_int8(blob: bytes) -> bytes:
    """Dynamic int8 quantisation of an ONNX graph's constant-weight MatMul/Gemm layers (the folded
    first layers take per-frame weights and stay float32), with a scale per output channel: on the
    walk 0.33-0.51 mm Point2Surface against the fp32 mesh, where one scale per layer gave 0.52-0.87
    mm, at the same speed (``ngif bench --compare-precision int8``)."""
    import os
    import tempfile
    try:
        from onnxruntime.quantization import QuantType, quantize_dynamic
    except ImportError as e:  # onnxruntime.quantization imports the onnx package
        raise ValueError(f"precision int8 needs the onnx package ({e})") from None
    import logging
    with tempfile.TemporaryDirectory(prefix="ngif-int8-") as d:
        src, dst = os.path.join(d, "f32.onnx"), os.path.join(d, "int8.onnx")
        with open(src, "wb") as f:
            f.write(blob)
        level = logging.getLogger().level
        logging.getLogger().setLevel(logging.ERROR)  # its advice to pre-process is for image models
        try:
            quantize_dynamic(src, dst, weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"],
                             per_channel=True)
        finally:
            logging.getLogger().setLevel(level)
        with open(dst, "rb") as f:
            return f.read()


def cpu_cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def split_points(n: int, chunk: int, workers: int, min_split: int) -> list[tuple[int, int]]:
    """(start, stop) of the pieces a call of ``n`` points runs in: at most ``chunk`` points each,
    of equal size (but the last), about a multiple of ``workers`` of them so each worker gets the
    same share, and no more pieces under ``min_split`` points than the chunk alone makes."""
    if n <= 0:
        return []
    k = -(-n // max(1, chunk))
    if workers > 1:
        k = max(k, min(-(-k // workers) * workers, n // max(1, min_split)))
    size = -(-n // k)
    return [(i, min(i + size, n)) for i in range(0, n, size)]


class ProviderError(ValueError):
    """None of the execution providers asked for is in this onnxruntime (the CLI reports it in one line)."""


GPU_PROVIDER_HINT = {"CUDAExecutionProvider": "the onnxruntime-gpu package and an NVIDIA GPU with its driver",
                     "TensorrtExecutionProvider": "the onnxruntime-gpu package, TensorRT and an NVIDIA GPU",
                     "DmlExecutionProvider": "the onnxruntime-directml package on Windows",
                     "CoreMLExecutionProvider": "onnxruntime on macOS"}
"""What each accelerated provider needs installed, for the error when it is missing."""


def available_providers(wanted: tuple[str, ...] = ()) -> list[str]:
    """The providers of ``wanted`` that this onnxruntime has, in their order (empty ``wanted``: CUDA
    when present, then the CPU). :class:`ProviderError`, naming what each missing one needs, when
    none is there."""
    import onnxruntime as ort
    available = ort.get_available_providers()
    providers = [p for p in (wanted or ("CUDAExecutionProvider", "CPUExecutionProvider")) if p in available]
    if not providers:
        needs = "; ".join(f"{p} needs {GPU_PROVIDER_HINT[p]}" for p in wanted if p in GPU_PROVIDER_HINT)
        raise ProviderError(f"providers: none of {', '.join(wanted)} is available (onnxruntime {ort.__version__} "
                            f"has {', '.join(available)})" + (f"; {needs}" if needs else ""))
    return providers


class SubjectField:
    """The profile's SDF and normal graphs (and its normal head), evaluated for one frame at a time."""

    def __init__(self, profile: Profile, cfg: FieldConfig = FieldConfig(), weights_fn: WeightsFn | None = None) -> None:
        import onnxruntime as ort
        self.profile, self.cfg, self.weights_fn = profile, cfg, weights_fn
        if weights_fn is None:  # else the caller finds the nearest body vertex's weights itself
            profile.require_skin()
        if cfg.precision not in ("fp32", "int8"):
            raise ValueError(f"precision: expected 'fp32' or 'int8', got {cfg.precision!r}")
        providers = available_providers(cfg.providers)
        from runtime.skin import check_tree_kind
        check_tree_kind(cfg.tree, "tree")
        if cfg.workers < 0 or cfg.threads < 0:
            raise ValueError(f"workers, threads: expected 0 (automatic) or more, got {cfg.workers}, {cfg.threads}")
        cpu_workers = cfg.workers or cfg.threads or cpu_cores()
        graphs = {g: (quantize_int8(blob) if cfg.precision == "int8" else blob) for g, blob in profile.graphs.items()}

        def sessions(workers: int) -> dict:
            opts = ort.SessionOptions()
            # Beside several workers every operator runs on one thread: a session with a thread pool
            # of its own splits each small operator, and spins its threads after each call against
            # the workers and the frame's numpy work (half the points per second here).
            threads = 1 if workers > 1 else cfg.threads
            if threads:
                opts.intra_op_num_threads = threads
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if cfg.spin else "0")
            if cfg.flush_denormals:
                opts.add_session_config_entry("session.set_denormal_as_zero", "1")
            # one session serves every worker: onnxruntime's run is thread-safe
            return {g: ort.InferenceSession(blob, opts, providers=providers) for g, blob in graphs.items()}

        self.workers = 1 if providers[0] != "CPUExecutionProvider" else cpu_workers
        self.sessions = sessions(self.workers)
        if self.workers == 1 < cpu_workers and self.sessions["sdf"].get_providers()[0] == "CPUExecutionProvider":
            self.workers = cpu_workers  # CUDA was asked for but is not there: the CPU's way after all
            self.sessions = sessions(self.workers)
        self.providers = self.sessions["sdf"].get_providers()
        self.frame: FrameConstants | None = None
        self.queries = 0
        self.contact_queries = 0
        """Points of contact evaluated a second time, with their second skinning (``model.contact_radius``)."""
        self._count_lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()

    def close(self) -> None:
        """Stop the worker threads once the pieces under way are done (the field still works: a
        later call starts them again)."""
        with self._pool_lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def set_frame(self, pose: np.ndarray, trans: np.ndarray | None = None, betas: np.ndarray | None = None) -> FrameConstants:
        frame = frame_constants(self.profile, pose, trans, betas)
        skin = None
        if self.profile.takes_body_weights and self.weights_fn is None:
            from runtime.skin import FrameSkin
            skin = FrameSkin(self.profile, frame.local_transforms, None if betas is None else np.array(betas, dtype=np.float64),
                             tree=self.cfg.tree)
        self._skin, self.frame = skin, frame  # the body first: a frame is never paired with another's body
        return frame

    _skin = None
    """This frame's posed body (:mod:`runtime.skin`), for graphs that take its nearest vertex's weights."""

    def body_weights(self, points: np.ndarray, workers: int | None = None) -> np.ndarray:
        """(N, 3) posed points -> (N, 24) the nearest posed body vertex's skinning weights (the
        ``weights_fn`` given, else the profile's body posed for this frame); ``workers``: threads of
        scipy's search (default: the CPU's cores)."""
        if self.weights_fn is not None:
            return np.asarray(self.weights_fn(points), dtype=np.float32).reshape(len(points), -1)
        if self._skin is None:
            raise RuntimeError("set_frame() first")
        return self._skin.weights(self._local(points), cpu_cores() if workers is None else workers)

    def _local(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> float32, relative to the frame's origin (what the graphs and this
        frame's body take)."""
        o = self.frame.origin
        p = np.asarray(points).reshape(-1, 3)
        if o is None:
            return np.ascontiguousarray(p, dtype=np.float32)
        return np.ascontiguousarray(p.astype(np.float64, copy=False) - o, dtype=np.float32)

    def _run(self, graph: str, points: np.ndarray, outputs: dict[str, int],
             per_point: dict[str, np.ndarray] | None = None) -> list[np.ndarray]:
        """Run ``graph`` on ``points`` in chunks; ``outputs``: name -> values per point;
        ``per_point``: further inputs with a row per point."""
        if self.frame is None:
            raise RuntimeError("set_frame() first")
        pts = self._local(points)
        outs = {k: np.empty((len(pts), w), dtype=np.float32) for k, w in outputs.items()}
        takes = self.profile.inputs[graph]
        frame_feeds = self.frame.feeds()
        feeds = {k: v for k, v in frame_feeds.items() if k in takes}
        rows = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in (per_point or {}).items() if k in takes}
        # the nearest body vertex's weights: each piece finds its own on its worker's thread from the
        # profile's body (a single caller, as beside a GPU, with all the cores' threads); a caller's
        # ``weights_fn`` (which need not be thread-safe) finds them for the whole call
        derive = [k for k in ("point_weights", "body_weights") if k in takes and k not in rows]
        bounds = split_points(len(pts), self.cfg.chunk, self.workers, self.cfg.min_split)
        parallel = len(bounds) >= 2 and self.workers >= 2
        if derive and self.weights_fn is not None:  # the caller's function takes world points
            w = np.ascontiguousarray(self.body_weights(points), dtype=np.float32)
            rows.update({k: w for k in derive})
            derive = []
        tree_workers = 1 if parallel else cpu_cores()
        names = list(outputs)
        sess = self.sessions[graph]
        radius = self.profile.contact_radius if derive else 0.0

        def call(s, want: list[str], f: dict) -> list[np.ndarray]:
            try:
                return s.run(want, f)
            except Exception as e:  # onnxruntime's errors (its own classes): a graph that loads but cannot run
                if not (isinstance(e, RuntimeError) or type(e).__module__.startswith("onnxruntime")):
                    raise
                raise ProfileError(f"{self.profile.path}: graphs.{graph}: fails to run ({str(e)[:200]})") from None

        W = self.profile.skin_weights
        per_row = {"points", *derive, *rows}

        def rows_of(f: dict, sel: np.ndarray, graph_: str) -> dict:
            """``f``'s per-point inputs at rows ``sel`` with ``graph_``'s constants."""
            want = self.profile.inputs[graph_]
            return {**{k: v for k, v in frame_feeds.items() if k in want},
                    **{k: v[sel] for k, v in f.items() if k in per_row and k in want}}

        def stacked(a: dict, b: dict) -> dict:
            """One call's feeds for the rows of ``a`` then those of ``b`` (the same frame's constants):
            a call costs ~0.5 ms however short, so a second skinning joins its first's call."""
            return {k: (np.concatenate([v, b[k]]) if k in per_row else v) for k, v in a.items()}

        def piece(lo: int, hi: int) -> None:
            chunk = pts[lo:hi]
            f = {**feeds, "points": chunk, **{k: v[lo:hi] for k, v in rows.items()}}
            sel = fa = None
            if derive:
                idx = self._skin.nearest(chunk, tree_workers)
                f.update({k: np.take(W, idx, axis=0) for k in derive})
            if radius > 0:  # points in contact: a second skinning, the smaller signed distance kept
                sel, alt = self._skin.contact(chunk, idx, radius, tree_workers, self.profile.contact_margin)
                with self._count_lock:
                    self.contact_queries += len(sel)
                fa = {k: np.take(W, alt, axis=0) for k in derive}  # the second skinning, rows ``sel``
                if not len(sel):
                    sel = None
                elif "sdf" not in outputs:
                    # a graph without the distance (the normal path): the SDF graph picks each
                    # point's skinning, and the graph runs once with the winners
                    first = rows_of(f, sel, "sdf")
                    sdf_takes = self.profile.inputs["sdf"]
                    d = call(self.sessions["sdf"], ["sdf"], stacked(first, {**first, **{
                        k: v for k, v in fa.items() if k in sdf_takes}}))[0].reshape(-1)
                    win = d[len(sel):] < d[:len(sel)]
                    for k in derive:
                        f[k] = f[k].copy()
                        f[k][sel[win]] = fa[k][win]
                    sel = None
            n = len(chunk)
            if sel is not None:  # the second skinning's rows after the chunk's, in the same call
                f = stacked(f, {**rows_of(f, sel, graph), **fa})
            m = n + (0 if sel is None else len(sel))
            res = call(sess, names, f)
            for name, r in zip(names, res):
                width = outputs[name]
                if r.size != m * width:
                    raise ProfileError(f"{self.profile.path}: graphs.{graph}: gave {name} of shape {r.shape} for "
                                       f"{m} points (expected {m} x {width})")
            res = [r.reshape(m, outputs[name]) for name, r in zip(names, res)]
            if sel is not None:
                alt_res, res = [r[n:] for r in res], [r[:n] for r in res]
                k = names.index("sdf")
                better = alt_res[k][:, 0] < res[k][sel, 0]
                for r, a in zip(res, alt_res):
                    r[sel[better]] = a[better]
            for name, r in zip(names, res):
                outs[name][lo:hi] = r

        if not parallel:
            for lo, hi in bounds:
                piece(lo, hi)
        else:
            with self._pool_lock:
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="ngif-field-worker")
                futures = [self._pool.submit(piece, lo, hi) for lo, hi in bounds]
            try:
                for fut in futures:
                    fut.result()  # in order, so the first failing piece's error is the one raised
            except BaseException:
                for fut in futures:
                    fut.cancel()
                wait(futures)  # nothing of this call runs on after it has failed
                raise
        self.queries += len(pts)
        if "sdf" in outs and not np.isfinite(outs["sdf"]).all():  # a broken or hostile graph: an empty mesh
            bad = int((~np.isfinite(outs["sdf"])).sum())  # every frame (a blank video, exit 0) otherwise
            raise ProfileError(f"{self.profile.path}: graphs.{graph}: gave NaN/inf signed distances at {bad} of "
                               f"{len(pts)} points")
        return [outs[k] for k in names]

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) posed points -> (N,) signed distance, metres, negative inside."""
        return self._run("sdf", points, {"sdf": 1})[0][:, 0]

    def sdf_features(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) posed points -> (N,) signed distance and (N, 27) features: the blend weights (24)
        and the offset p_c - p_bar (3) the SDF pass computed there, what :meth:`head_normals` takes
        (profiles with a normal head)."""
        if not self.profile.has_normal_head:
            raise ProfileError(f"{self.profile.path}: this profile has no normal head (version 1, or "
                               "exported without it); use normals()")
        s, w, off = self._run("sdf", points, {"sdf": 1, "weights": NUM_JOINTS, "offsets": 3})
        return s[:, 0], np.concatenate([w, off], axis=1)

    def normals(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) posed points -> (N, 3) unit outward normals predicted by f_norm."""
        return self._run("normal", points, {"normals": 3})[0]

    def head_normals(self, points: np.ndarray, features: np.ndarray) -> np.ndarray:
        """(N, 3) posed points and their (N, 27) features (:meth:`sdf_features`, or interpolated
        from it) -> (N, 3) f_norm's unit normals, without running f_w and f_def again."""
        feats = np.asarray(features, dtype=np.float32).reshape(-1, NUM_JOINTS + 3)
        if len(feats) != len(points):
            raise ValueError(f"features: {len(feats)} rows for {len(points)} points")
        return self._run(HEAD_GRAPH, points, {"normals": 3},
                         {"point_weights": feats[:, :NUM_JOINTS], "offsets": feats[:, NUM_JOINTS:]})[0]

    def posed_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box of this frame's posed joints grown by the profile's garment margin: where the surface can be."""
        if self.frame is None:
            raise RuntimeError("set_frame() first")
        m = self.profile.margin
        return self.frame.joints.min(0) - m, self.frame.joints.max(0) + m
