"""``ngif bench runtime`` (also plain ``ngif bench --profile P --motion FILE``): the streaming
runtime frame by frame at 128 and 256, beside dense evaluation and MISE on the same networks.

Per frame: the body posed, the SDF evaluated on the sparse band, marching cubes on the crossed
cells, f_norm at the vertices. Baselines, on the same frames and graphs, each evaluated in chunks of
1M points then meshed by marching cubes: the whole grid of the per-axis box our band lives in
(``dense``, ``speedup_vs_dense``, ``query_fraction``), the official code's full (resolution+1)^3
cube around the posed subject (``dense_cube``, ``speedup_vs_dense_cube``, ``query_fraction_of_cube``:
issue 9's "dense 256^3 grid"), and MISE from a 32-cell grid; speed-ups compare like with like,
SDF to mesh (the baselines neither pose a body nor run f_norm: ``sparse_ms_same_frames`` is our
field + grid + marching cubes on those frames, the whole frame is in ``fps``). The sparse mesh is
compared with the dense one cell by cell (area missing and extra). The field's matrix work is set
against this machine's matmul peak on the networks' own layer shapes.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.verbs.common import (FIELD_THREADS_HELP, FIELD_WORKERS_HELP, PLOT_SUFFIXES, UsageError, add_json_flag, bounded,
                              emit, image_path, int_list)


def add_arguments(p: argparse.ArgumentParser, dest_prefix: str = "") -> None:
    """The runtime benchmark's options (``dest_prefix`` keeps them apart from a subcommand's own)."""
    from runtime.grid import REUSE_MODES
    from runtime.skin import TREE_KINDS
    from runtime.surface import NORMAL_SOURCES
    d = dest_prefix
    p.add_argument("--profile", dest=d + "profile", metavar="PROFILE", default="default",
                   help="profile file or bundled name (default: %(default)s)")
    p.add_argument("--motion", dest=d + "motion", metavar="FILE", type=Path, default=None,
                   help="BVH, AMASS .npz or AIST++ .pkl motion (default: the bundled CMU walk)")
    p.add_argument("--frames", dest=d + "frames", metavar="N", type=bounded(int, 1), default=12,
                   help="frames timed per resolution: consecutive frames of the motion played at --rate "
                        "(default: %(default)s)")
    p.add_argument("--rate", dest=d + "rate", metavar="FPS", type=bounded(float, 0, 1000, above=True), default=30.0,
                   help="playback rate the timed frames are taken at: every (motion fps / rate)-th frame, so "
                        "consecutive frames are as far apart as in a live stream (default: %(default)s)")
    p.add_argument("--start", dest=d + "start", metavar="FRAME", type=bounded(int, 0), default=0,
                   help="first motion frame timed (default: %(default)s)")
    p.add_argument("--resolutions", dest=d + "resolutions", metavar="LIST", type=int_list(16, 1024), default="128,256",
                   help="grid resolutions, cells along the subject's height, 16 to 1024 (default: %(default)s)")
    p.add_argument("--dense-frames", dest=d + "dense_frames", metavar="N", type=bounded(int, 0, 10000), default=2,
                   help="frames of the dense and MISE baselines at each resolution (default: %(default)s)")
    p.add_argument("--cube-frames", dest=d + "cube_frames", metavar="N", type=bounded(int, 0, 10000), default=2,
                   help="frames of the official code's dense baseline, a full (resolution+1)^3 cube around the "
                        "posed subject, at each resolution, which speedup_vs_dense_N and query_fraction_N count "
                        "against (default: %(default)s, the first of the dense frames; slow: 20-45 s a frame at 256 "
                        "on two cores; 0: no cube, and no speedup_vs_dense_N)")
    p.add_argument("--precision", dest=d + "precision", choices=("fp32", "int8"), default="fp32",
                   help="graph precision of the timed runtime (default: %(default)s)")
    p.add_argument("--compare-precision", dest=d + "compare", choices=("int8",), default=None,
                   help="also run this precision on the same frames and report its fps and Point2Surface "
                        "against the fp32 meshes")
    p.add_argument("--lipschitz", dest=d + "lipschitz", metavar="L", type=bounded(float, 0, 1000, above=True), default=None,
                   help="assumed bound of |grad SDF| at the finest two levels (default: BandConfig's)")
    p.add_argument("--coarse-lipschitz", dest=d + "coarse_lipschitz", metavar="L", type=bounded(float, 0, 1000, above=True), default=None,
                   help="the same for the coarser levels (default: BandConfig's)")
    p.add_argument("--no-reuse", dest=d + "no_reuse", action="store_true",
                   help="a full coarse-to-fine pass every frame (no temporal reuse)")
    p.add_argument("--reuse-mode", dest=d + "reuse_mode", choices=REUSE_MODES, default="track",
                   help="temporal reuse: track the surface from seeds (the runtime's default: a new blob is found by "
                        "the probes, see --probe-every, or waits for the next full pass) or re-refine the carried band "
                        "(the full pass's mesh, more queries). "
                        "Default: %(default)s")
    p.add_argument("--probe-every", dest=d + "probe_every", metavar="N", type=bounded(int, 0, 1 << 20), default=None,
                   help="with tracking: one probe per N crossed cells a frame, looking for surface apart from the "
                        "tracked one (0: none, a new part waits for the next full pass; default: SurfaceConfig's)")
    p.add_argument("--normal-source", dest=d + "normal_source", choices=NORMAL_SOURCES, default="interpolated",
                   help="f_norm at the vertices on the SDF pass's blend weights and offsets interpolated along each "
                        "vertex's edge (the runtime's default; the angle to the exact path is reported), or the whole "
                        "normal path at every vertex. Default: %(default)s")
    p.add_argument("--threads", dest=d + "threads", metavar="N", type=bounded(int, 0, 1024), default=0, help=FIELD_THREADS_HELP)
    p.add_argument("--workers", dest=d + "workers", metavar="N", type=bounded(int, 0, 1024), default=0, help=FIELD_WORKERS_HELP)
    p.add_argument("--chunk", dest=d + "chunk", metavar="N", type=bounded(int, 1, 1 << 24), default=None,
                   help="points per graph call (default: FieldConfig's)")
    p.add_argument("--tree", dest=d + "tree", choices=TREE_KINDS, default="auto",
                   help="profiles that take the nearest body vertex's weights: the k-d tree that finds it "
                        "(default: %(default)s, pykdtree when installed)")
    p.add_argument("--cuda", dest=d + "cuda", action="store_true",
                   help="insist on onnxruntime's CUDA execution provider (an error when it is not there)")
    p.add_argument("--live-seconds", dest=d + "live_seconds", metavar="S", type=bounded(float, 0, 86400), default=4.0,
                   help="also stream the motion at its own rate through the frame loop for this long at the "
                        "first resolution: latency and skipped poses (0: skip; default: %(default)s)")
    p.add_argument("--plot", dest=d + "plot", metavar="PNG", type=image_path(PLOT_SUFFIXES), default=None,
                   help="write a PNG of per-frame time by stage")


def add_parser(bsub) -> None:
    r = bsub.add_parser("runtime", help="frames per second of the streaming runtime, against dense and MISE",
                        description=__doc__.split("\n\n")[0].replace("``", ""))
    add_arguments(r)
    add_json_flag(r)
    r.set_defaults(func=run)


def run(args: argparse.Namespace, prefix: str = "") -> int:
    a = {k[len(prefix):]: v for k, v in vars(args).items() if k.startswith(prefix)} if prefix else vars(args)
    res = bench_runtime(**{k: a[k] for k in ("profile", "motion", "frames", "rate", "start", "resolutions", "dense_frames", "cube_frames",
                                               "precision", "compare", "no_reuse", "lipschitz", "coarse_lipschitz", "threads", "workers", "chunk", "cuda", "reuse_mode",
                                               "normal_source", "live_seconds", "plot", "tree", "probe_every")},
                        progress=not a["json"])
    res["command"] = getattr(args, "command_line", "")
    emit(res, a["json"], _summary(res))
    return 0


# -- the measurement ----------------------------------------------------------------------------

def _field(prof, precision: str, threads: int, cuda: bool, chunk: int | None = None, workers: int = 0, tree: str = "auto"):
    from runtime.field import FieldConfig, ProviderError, SubjectField
    providers = ("CUDAExecutionProvider",) if cuda else ()
    extra = {"chunk": int(chunk)} if chunk else {}
    try:
        return SubjectField(prof, FieldConfig(precision=precision, threads=threads, workers=workers,
                                              providers=providers, tree=tree, **extra))
    except ProviderError as e:  # only --cuda names a provider: say which flag asked for it
        raise UsageError(f"--cuda: {e}") from None


def _tree_used(prof, tree: str) -> str | None:
    """The k-d tree a profile's nearest-body-vertex lookup runs on (None: its graphs need none)."""
    if not (prof.takes_body_weights and prof.has_skin):
        return None
    from runtime.skin import resolve_tree
    return resolve_tree(tree)


def _frames(n_frames: int, n: int) -> list[int]:
    """``n`` indices spread evenly over ``n_frames``."""
    n = max(1, min(n, n_frames))
    return [int(i) for i in np.linspace(0, n_frames - 1, n).round()]


def _playback_frames(n_frames: int, n: int, every: int, start: int) -> list[int]:
    """``n`` consecutive frames of a playback that takes every ``every``-th frame from ``start``
    (wrapping at the end, as a looping source does)."""
    return [int((start + k * every) % n_frames) for k in range(max(1, n))]


def _cell_area(mesh, spacing: float, origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Triangle areas and the grid cell each came from (its centroid's cell on the world lattice of
    ``spacing``, which every grid here is aligned to), as one int64 key per triangle: 21 bits an
    axis, counted from the cell ``origin`` (3,) (the compared meshes' lowest; the world's 0 is not:
    a subject 16 km from it at 128 cells would overflow the keys)."""
    if len(mesh.faces) == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    t = mesh.vertices[mesh.faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    c = np.floor(t.mean(1) / spacing).astype(np.int64)
    c -= c.min(0) if origin is None else np.asarray(origin, dtype=np.int64)
    if c.min() < 0 or c.max() >= 1 << 21:
        raise ValueError(f"meshes {c.max()} cells across: more than the keys hold (2**21)")
    return area, (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def _lowest_cell(meshes, spacing: float) -> np.ndarray:
    """(3,) the lowest cell any of ``meshes``' triangle centroids lies in."""
    lows = [np.floor(m.vertices[m.faces].astype(np.float64).mean(1) / spacing).min(0) for m in meshes if len(m.faces)]
    return np.min(lows, axis=0).astype(np.int64) if lows else np.zeros(3, np.int64)


def _enclosed(mesh, points: np.ndarray) -> np.ndarray | None:
    """(N,) bool: ``points`` inside the closed surface ``mesh`` (the evaluation's winding-number test,
    ``training.evaluate.metrics.inside``); None where libigl (the ``train`` extra) is not installed."""
    try:
        import igl  # noqa: F401  (what the test runs on)
    except ImportError:
        return None
    from training.evaluate.metrics import inside
    if not len(points) or not len(mesh.faces):
        return np.zeros(len(points), bool)
    return inside(points, mesh.vertices, mesh.faces)


def compare_meshes(sparse, dense, spacing: float) -> dict[str, float | None]:
    """Area of the dense mesh in cells the sparse one has no triangles in (missing), and the reverse
    (extra), as fractions of the dense mesh's area. ``hidden``: the part of ``missing`` enclosed by
    the sparse mesh (its triangles' centroids inside it), surface inside the subject that no render
    shows, such as a seam deep in the torso where the field jumps (None without libigl)."""
    o = _lowest_cell((sparse, dense), spacing)
    a_s, c_s = _cell_area(sparse, spacing, o)
    a_d, c_d = _cell_area(dense, spacing, o)
    total = float(a_d.sum()) or 1.0
    lost = ~np.isin(c_d, c_s)
    missing = float(a_d[lost].sum()) / total
    extra = float(a_s[~np.isin(c_s, c_d)].sum()) / total
    hidden: float | None = 0.0
    if lost.any():
        inside = _enclosed(sparse, dense.vertices[dense.faces[lost]].astype(np.float64).mean(1))
        hidden = None if inside is None else float(a_d[lost][inside].sum()) / total
    return {"missing": missing, "extra": extra, "both": missing + extra, "hidden": hidden,
            "area_ratio": float(a_s.sum()) / total}


def _round(v: float | None) -> float | None:
    return None if v is None else round(v, 6)


def _flops_per_point(meta: dict) -> dict[str, int]:
    """Multiply-adds x 2 per point of the exported graphs' matrix products (runtime_graph.py's shapes:
    features folded into the first layers)."""
    m = meta.get("model") or {}
    J = 24

    def mlp(cfg: dict, n_in: int, n_out: int) -> int:
        w, depth, skips = int(cfg["width"]), int(cfg["depth"]), set(cfg.get("skips", []))
        f, k_in = 0, n_in
        for k in range(depth):
            f += (k_in + (n_in if k in skips and k > 0 else 0)) * w
            k_in = w
        return 2 * (f + w * n_out)

    pe = lambda freqs: 3 + 6 * int(freqs)  # noqa: E731
    try:
        feat = J + J  # w (for w o theta, folded) and the joint distances
        w_net = mlp(m["weights_net"], pe(m["weights_freqs"]) + J, J) if m.get("skinning", "learned") != "nearest_body" else 0
        d_net = mlp(m["deform_net"], pe(m["deform_freqs"]) + feat, 3) if m.get("displacement", True) else 0
        s_net = mlp(m["sdf_net"], pe(m["sdf_freqs"]) + feat, 1)
        n_net = mlp(m["normal_net"], pe(m["normal_freqs"]) + feat, 3)
    except (KeyError, TypeError, ValueError):
        return {"sdf": 0, "normal": 0}
    blend = 2 * J * 12 + 2 * 3 * J * 2  # the blended transform, the distance products
    return {"sdf": w_net + d_net + s_net + blend + 2 * 3 * J * 2, "normal": w_net + d_net + n_net + blend}


MATMUL_PEAK_GRAPH = "matmul_peak.onnx"
"""The bundled graph the matmul peak is measured on without the ``onnx`` package (a runtime-only
install has onnxruntime alone; ``runtime/assets``, built by ``scripts/matmul_peak_graph.py``): the
same four Gemm + LeakyReLU layers with their weights as inputs, so it fits any width. onnxruntime
cannot pre-pack weights that are inputs, so it reads about a fifth lower than the graph with
constant weights that ``onnx`` builds (and the field's graphs have): the benchmark names which."""


def peak_model(weights: list[tuple[np.ndarray, np.ndarray]] | None = None) -> bytes:
    """Four Gemm + LeakyReLU(0.1) layers, (N, W) @ (W, W)^T + b, as an ONNX model (needs the ``onnx``
    package): with ``weights`` (W, b) per layer as constants, else as inputs W0, b0, ... of any width
    (the bundled :data:`MATMUL_PEAK_GRAPH`, which ``scripts/matmul_peak_graph.py`` writes)."""
    from onnx import TensorProto, helper, numpy_helper
    width = weights[0][0].shape[0] if weights else "W"
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", width])]
    nodes, inits, x = [], [], "x"
    for k in range(4):
        if weights:
            inits += [numpy_helper.from_array(weights[k][0], f"W{k}"), numpy_helper.from_array(weights[k][1], f"b{k}")]
        else:
            inputs += [helper.make_tensor_value_info(f"W{k}", TensorProto.FLOAT, ["W", "W"]),
                       helper.make_tensor_value_info(f"b{k}", TensorProto.FLOAT, ["W"])]
        nodes += [helper.make_node("Gemm", [x, f"W{k}", f"b{k}"], [f"g{k}"], transB=1),
                  helper.make_node("LeakyRelu", [f"g{k}"], [f"a{k}"], alpha=0.1)]
        x = f"a{k}"
    g = helper.make_graph(nodes, "peak" if weights else "peak_inputs", inputs,
                          [helper.make_tensor_value_info(x, TensorProto.FLOAT, ["N", width])], inits)
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)],
                              **({} if weights else {"producer_name": "ngif"}))
    model.ir_version = 8
    return model.SerializeToString()


def _peak_graph(width: int, rng) -> tuple[bytes, dict[str, np.ndarray], str]:
    """(model, its weight feeds, "constant weights" | "weights as inputs") for :func:`matmul_peak`."""
    weights = [((rng.normal(size=(width, width)) * 0.05).astype(np.float32), np.zeros(width, np.float32))
               for _ in range(4)]
    try:
        return peak_model(weights), {}, "constant weights"
    except ImportError:  # a runtime-only install: the bundled graph, the weights fed
        from runtime import ASSETS
        feeds = {name: a for k, (W, b) in enumerate(weights) for name, a in ((f"W{k}", W), (f"b{k}", b))}
        return (ASSETS / MATMUL_PEAK_GRAPH).read_bytes(), feeds, "weights as inputs"


def matmul_peak(width: int, chunk: int = 8192, threads: int = 0, seconds: float = 1.0) -> tuple[float, str]:
    """FLOP/s of onnxruntime on this machine for a stack of Gemm + LeakyReLU layers of the networks'
    hidden shape (chunk x width) @ (width x width): the ceiling the field can approach. The better
    of the two ways the field can run on ``threads`` threads (0: one per core): one session using
    them all, and as many single-threaded runs side by side, each on its own chunk. Returns it and
    which graph measured it (:func:`_peak_graph`)."""
    from concurrent.futures import ThreadPoolExecutor

    import onnxruntime as ort

    from runtime.field import cpu_cores
    rng = np.random.default_rng(0)
    model, feeds, kind = _peak_graph(width, rng)
    feeds = {"x": rng.normal(size=(chunk, width)).astype(np.float32), **feeds}

    def session(n_threads: int):
        opts = ort.SessionOptions()
        if n_threads:
            opts.intra_op_num_threads = n_threads
        return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])

    flop = 4 * 2 * chunk * width * width

    def best_rate(run, chunks: int) -> float:
        run()
        best, t_end = np.inf, time.perf_counter() + seconds / 2
        while time.perf_counter() < t_end:
            t = time.perf_counter()
            run()
            best = min(best, time.perf_counter() - t)
        return chunks * flop / best

    n = threads or cpu_cores()
    whole = session(n)
    rate = best_rate(lambda: whole.run(None, feeds), 1)
    del whole  # its thread pool would spin beside the runs below
    if n > 1:
        one = session(1)
        with ThreadPoolExecutor(n) as pool:
            side = best_rate(lambda: list(pool.map(lambda _: one.run(None, feeds), range(n))), n)
        rate = max(rate, side)
    return rate, kind


def _surface_cfg(res: int, timed):
    """``timed`` (a SurfaceConfig: the band and the reuse mode of every timed run) at ``res`` cells."""
    from dataclasses import replace
    return replace(timed, resolution=res)


def _timed_frames(fld, seq, idx: list[int], res: int, reuse: bool, keep: set[int], timed, progress: bool = False,
                  label: str = ""):
    from tqdm import tqdm
    from runtime.stream import run_sequence, surface_producer
    from runtime.surface import SurfaceExtractor, grid_for_frame
    ex = SurfaceExtractor(fld, _surface_cfg(res, timed), reuse=reuse)
    produce = surface_producer(ex)
    list(run_sequence(seq, produce, [idx[0]]))  # warm-up (sessions, caches)
    ex.reset()
    rows, meshes = [], {}
    for r in tqdm(run_sequence(seq, produce, idx), total=len(idx), desc=label or f"{res} cells", unit="frame",
                  disable=not progress, leave=False):
        row = {"frame": r.arrival, "total_ms": r.compute_ms, **{f"{k}_ms": v for k, v in r.timings.items()},
               **r.counters}
        # the work the baselines do too: SDF to mesh (they neither pose a body nor run f_norm)
        row["extract_ms"] = sum(r.timings.get(k, 0.0) for k in ("field", "grid", "mesh"))
        rows.append(row)
        if r.arrival in keep:
            meshes[r.arrival] = (r.mesh, grid_for_frame(fld, ex.cfg))
    return rows, meshes


def _dense_mesh(fld, spec):
    """(mesh, nodes) of the official code's extraction on ``spec``: every node in chunks of 1M
    points, then marching cubes."""
    from runtime.grid import SparseGrid, evaluate_dense
    from runtime.mesh import extract_surface
    vals = evaluate_dense(fld.sdf, spec, chunk=1 << 20)
    return extract_surface(SparseGrid(values=vals, mask=np.ones(vals.shape, bool), spec=spec, queries=vals.size)), \
        int(vals.size)


def _baselines(fld, seq, frames: list[int], res: int, meshes: dict) -> dict[str, Any]:
    """Dense and MISE on ``frames``, each compared with the sparse mesh of the same frame."""
    from runtime.grid import evaluate_mise
    from runtime.mesh import extract_surface
    from runtime.surface import SurfaceConfig, grid_for_frame
    out = {"frames": frames, "dense_ms": [], "dense_queries": [], "mise_ms": [], "mise_queries": [],
           "sparse_vs_dense": [], "mise_vs_dense": []}
    for i in frames:
        fld.set_frame(seq.poses[i], seq.trans[i])
        sparse, spec = meshes[i]
        t = time.perf_counter()
        dense, nodes = _dense_mesh(fld, spec)
        out["dense_ms"].append((time.perf_counter() - t) * 1e3)
        out["dense_queries"].append(nodes)
        # MISE from a 32-cell grid (along the subject's height) up to this resolution, on the same lattice
        levels = max(1, int(round(np.log2(res / 32))))
        mspec = grid_for_frame(fld, SurfaceConfig(resolution=res, levels=levels))
        t = time.perf_counter()
        mg = evaluate_mise(fld.sdf, mspec)
        mise = extract_surface(mg)
        out["mise_ms"].append((time.perf_counter() - t) * 1e3)
        out["mise_queries"].append(int(mg.queries))
        out["sparse_vs_dense"].append(compare_meshes(sparse, dense, spec.spacing))
        out["mise_vs_dense"].append(compare_meshes(mise, dense, spec.spacing))
        out.setdefault("dense_meshes", {})[i] = dense
    return out


def _cube_baseline(fld, seq, frames: list[int], res: int) -> list[float]:
    """Milliseconds of the official code's extraction: every node of a (res+1)^3 cube around the
    posed subject (its box's longest side) in chunks of 1M points, then marching cubes."""
    from runtime.grid import GridSpec
    out = []
    for i in frames:
        fld.set_frame(seq.poses[i], seq.trans[i])
        lo, hi = (np.asarray(b, float) for b in fld.posed_bounds())
        side = float((hi - lo).max())
        centre = (lo + hi) / 2
        spec = GridSpec(lo=centre - side / 2, hi=centre + side / 2, spacing=side / res, levels=0)
        t = time.perf_counter()
        _dense_mesh(fld, spec)
        out.append((time.perf_counter() - t) * 1e3)
    return out


def _normals_vs_exact(fld, seq, meshes: dict) -> dict[str, float]:
    """Angle (degrees) between the mesh's normals and the whole normal path run at its vertices."""
    ang = []
    for i, (mesh, _) in meshes.items():
        fld.set_frame(seq.poses[i], seq.trans[i])
        exact = fld.normals(mesh.vertices)
        ang.append(np.degrees(np.arccos(np.clip((exact * mesh.normals).sum(1), -1.0, 1.0))))
    a = np.concatenate(ang) if ang else np.zeros(1)
    return {"median": round(float(np.median(a)), 3), "mean": round(float(a.mean()), 3),
            "p95": round(float(np.percentile(a, 95)), 2), "p99": round(float(np.percentile(a, 99)), 2),
            "max": round(float(a.max()), 1), "frames": sorted(meshes)}


def _p2s_mm(a, b, samples: int = 30000) -> float:
    """Mean distance (mm) from points on mesh ``a`` to mesh ``b``."""
    try:
        from training.data.sampling import sample_surface
        from training.evaluate.metrics import point_to_mesh
    except ImportError:
        return float("nan")
    if len(a.faces) == 0 or len(b.faces) == 0:
        return float("nan")
    p, _, _ = sample_surface(a.vertices.astype(np.float64), a.faces, samples, np.random.default_rng(0))
    return float(point_to_mesh(p, b.vertices, b.faces).mean() * 1000)


def _live(fld, seq, res: int, reuse: bool, seconds: float, timed) -> dict[str, Any]:
    """The motion played at its own rate into the frame loop for ``seconds``."""
    from runtime.stream import FrameLoop, SequencePlayer, surface_producer
    from runtime.surface import SurfaceExtractor
    ex = SurfaceExtractor(fld, _surface_cfg(res, timed), reuse=reuse)
    with SequencePlayer(seq, loop=True) as player, FrameLoop(player, surface_producer(ex)) as loop:
        time.sleep(seconds)
        st = loop.stats()
    keep = ("frames", "skipped", "fps", "source_fps")
    out = {k: st.get(k) for k in keep}
    for k in ("latency_ms",):
        if isinstance(st.get(k), dict):
            out[k] = st[k]
    return out


def bench_runtime(profile: str = "default", motion: Path | None = None, frames: int = 12, rate: float = 30.0,
                  start: int = 0, resolutions: str | list[int] = "128,256", dense_frames: int = 2, cube_frames: int = 1, precision: str = "fp32",
                  compare: str | None = None, no_reuse: bool = False, lipschitz: float | None = None,
                  coarse_lipschitz: float | None = None, threads: int = 0, chunk: int | None = None, workers: int = 0,
                  cuda: bool = False, reuse_mode: str = "track", normal_source: str = "interpolated",
                  live_seconds: float = 4.0, plot: Path | None = None, tree: str = "auto",
                  probe_every: int | None = None, progress: bool = False) -> dict[str, Any]:
    """The runtime benchmark (``ngif bench``); ``progress``: a bar over the timed frames and a line on
    stderr before each slow stage (the dense and full-cube baselines, the live run)."""
    import os
    import sys

    def stage(msg: str) -> None:
        if progress:
            print(f"ngif bench: {msg}", file=sys.stderr, flush=True)
    import platform
    from runtime.poses import open_motion
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    from runtime.profile import load_profile
    if plot is not None:  # before the benchmark, so a bad path loses none of it
        from runtime.fileio import check_writable
        check_writable(plot, make_folder=True)
    prof = load_profile(profile)
    seq = open_motion(motion or DEFAULT_MOTION_PATH)
    fld = _field(prof, precision, threads, cuda, chunk, workers, tree)
    try:
        if isinstance(resolutions, (list, tuple)):
            resolutions = ",".join(str(r) for r in resolutions)
        res_list = int_list(16, 1024)(resolutions)
    except (ValueError, argparse.ArgumentTypeError) as e:
        raise UsageError(f"--resolutions: {e}") from None
    if not (rate > 0):
        raise UsageError(f"--rate: expected a positive rate, got {rate}")
    every = max(1, int(round(seq.fps / rate)))
    idx = _playback_frames(seq.num_frames, frames, every, max(0, start))
    dense_idx = _frames(len(idx), dense_frames)
    dense_frames_ = [idx[k] for k in dense_idx] if dense_frames > 0 else []
    from dataclasses import replace as _replace

    from runtime.grid import BandConfig
    band = BandConfig()
    if lipschitz is not None:
        band = _replace(band, lipschitz=float(lipschitz))
    if coarse_lipschitz is not None:
        band = _replace(band, coarse_lipschitz=float(coarse_lipschitz))
    from runtime.surface import SurfaceConfig
    # checks the modes before anything slow
    timed = SurfaceConfig(band=band, reuse_mode=reuse_mode, normal_source=normal_source,
                          **({} if probe_every is None else {"probe_every": int(probe_every)}))
    flops = _flops_per_point(prof.meta)
    widths = [int((prof.meta.get("model") or {}).get("sdf_net", {}).get("width", 128))]
    stage("this machine's matmul peak on the networks' layer shape")
    peak, peak_graph = matmul_peak(widths[0], threads=threads)
    out: dict[str, Any] = {
        "bench": "runtime", "profile": str(prof.path), "motion": str(seq.source), "motion_frames": seq.num_frames,
        "band": {"lipschitz": band.lipschitz, "coarse_lipschitz": band.coarse_lipschitz},
        "reuse_mode": reuse_mode, "probe_every": timed.probe_every, "normal_source": normal_source if prof.has_normal_head else "exact",
        "frames": idx, "every": every, "playback_fps": round(seq.fps / every, 2), "precision": precision, "reuse": not no_reuse, "providers": list(fld.providers), "workers": fld.workers,
        "nearest_vertex_tree": _tree_used(prof, tree),
        "cpu_count": os.cpu_count(), "machine": platform.machine(),
        "matmul_peak_gflops": round(peak / 1e9, 1), "matmul_peak_shape": f"8192x{widths[0]} @ {widths[0]}x{widths[0]}",
        "matmul_peak_graph": peak_graph,
        "flops_per_point": flops, "resolutions": {}}
    per_frame_rows = {}
    worst = 0.0
    visible: list[float | None] = []  # per resolution: worst (missing + extra - hidden), None if unknown
    for res in res_list:
        rows, meshes = _timed_frames(fld, seq, idx, res, not no_reuse, set(dense_frames_), timed, progress)
        per_frame_rows[res] = rows
        total = sum(r["total_ms"] for r in rows)
        q = np.array([r["queries"] for r in rows], float)
        dn = np.array([r["dense_nodes"] for r in rows], float)
        field_ms = sum(r["field_ms"] for r in rows)
        stages = {s: round(float(np.mean([r.get(f"{s}_ms", 0.0) for r in rows])), 2)
                  for s in ("pose", "field", "grid", "mesh", "normals")}
        r_out: dict[str, Any] = {
            "fps": round(1000 * len(rows) / total, 2), "ms_per_frame": round(total / len(rows), 1),
            "stage_ms": stages, "queries_per_frame": int(q.mean()), "queries_max": int(q.max()),
            "normal_queries_per_frame": int(np.mean([r["normal_queries"] for r in rows])),
            "normal_fallbacks_per_frame": round(float(np.mean([r.get("normal_fallbacks", 0) for r in rows])), 1),
            # points run through a graph a second time, with their contact skinning (model.contact_radius)
            "contact_queries_per_frame": int(np.mean([r.get("contact_queries", 0) for r in rows])),
            # points probed for surface apart from the tracked one, and the crossed cells they added
            "probe_queries_per_frame": int(np.mean([r.get("probe_queries", 0) for r in rows])),
            "probe_cells": int(sum(r.get("probe_cells", 0) for r in rows)),
            "query_fraction": round(float((q / dn).mean()), 5), "query_fraction_max": round(float((q / dn).max()), 5),
            "query_fraction_of_cube": round(float(q.mean() / (res + 1) ** 3), 5),
            "dense_nodes": int(dn.mean()), "reused_frames": int(sum(r["reused"] for r in rows)),
            # full passes taken because a part near a joint was missing from a tracked frame
            "lost_part_passes": int(sum(r.get("lost_part_passes", 0) for r in rows)),
            "latency_ms_mean": round(total / len(rows), 1), "latency_ms_max": round(max(r["total_ms"] for r in rows), 1),
            "vertices": int(np.mean([r["vertices"] for r in rows])),
            "field_points_per_s": int(q.sum() / (field_ms / 1000)) if field_ms else 0}
        # Frames of each kind, and the rate over one reuse cycle (a full pass every full_every frames)
        # that a long stream sees: the timed frames hold one full pass in len(rows), a stream one in full_every.
        kinds = {k: [r["total_ms"] for r in rows if bool(r["reused"]) == k] for k in (False, True)}
        if kinds[False]:
            r_out["full_pass_ms"] = round(float(np.mean(kinds[False])), 1)
        if kinds[True]:
            r_out["tracked_ms"] = round(float(np.mean(kinds[True])), 1)
        if kinds[False] and kinds[True]:
            n = timed.full_every
            r_out["fps_cycle"] = round(1000 * n / (r_out["full_pass_ms"] + (n - 1) * r_out["tracked_ms"]), 2)
        r_out["field_gflops"] = round(r_out["field_points_per_s"] * flops["sdf"] / 1e9, 1)
        r_out["peak_fraction"] = round(r_out["field_points_per_s"] * flops["sdf"] / peak, 3)
        if meshes and out["normal_source"] == "interpolated":
            r_out["normals_vs_exact_deg"] = _normals_vs_exact(fld, seq, meshes)
        if dense_frames_:
            stage(f"{res} cells: dense evaluation and MISE on {len(dense_frames_)} frame"
                  f"{'s' if len(dense_frames_) > 1 else ''} (the dense grid of the box)")
            b = _baselines(fld, seq, dense_frames_, res, meshes)
            sparse_ms = [next(r["extract_ms"] for r in rows if r["frame"] == i) for i in dense_frames_]
            r_out["dense"] = {"frames": dense_frames_, "ms": [round(x) for x in b["dense_ms"]],
                              "queries": b["dense_queries"]}
            r_out["mise"] = {"frames": dense_frames_, "ms": [round(x) for x in b["mise_ms"]],
                             "queries": b["mise_queries"],
                             "vs_dense": [{k: _round(v) for k, v in c.items()} for c in b["mise_vs_dense"]]}
            r_out["sparse_ms_same_frames"] = [round(x) for x in sparse_ms]
            r_out["speedup_vs_dense"] = round(float(np.mean(b["dense_ms"]) / np.mean(sparse_ms)), 2)
            r_out["speedup_vs_mise"] = round(float(np.mean(b["mise_ms"]) / np.mean(sparse_ms)), 2)
            r_out["vs_dense"] = [{k: _round(v) for k, v in c.items()} for c in b["sparse_vs_dense"]]
            r_out["missing_area_fraction"] = round(max(c["missing"] for c in b["sparse_vs_dense"]), 6)
            r_out["extra_area_fraction"] = round(max(c["extra"] for c in b["sparse_vs_dense"]), 6)
            worst = max(worst, max(c["both"] for c in b["sparse_vs_dense"]))
            known = all(c["hidden"] is not None for c in b["sparse_vs_dense"])
            visible.append(max(c["both"] - c["hidden"] for c in b["sparse_vs_dense"]) if known else None)
            if known:  # what a render could show: the missing area less the part inside the sparse surface
                r_out["missing_visible_area_fraction"] = round(
                    max(c["missing"] - c["hidden"] for c in b["sparse_vs_dense"]), 6)
        if cube_frames > 0:
            cf = dense_frames_[:cube_frames] if dense_frames_ else idx[:cube_frames]
            stage(f"{res} cells: the official code's dense cube on {len(cf)} frame{'s' if len(cf) > 1 else ''} "
                  f"({(res + 1) ** 3:,} points each)")
            cube_ms = _cube_baseline(fld, seq, cf, res)
            sparse_ms = [next(r["extract_ms"] for r in rows if r["frame"] == i) for i in cf]
            r_out["dense_cube"] = {"frames": cf, "ms": [round(x) for x in cube_ms], "nodes": (res + 1) ** 3}
            r_out["speedup_vs_dense_cube"] = round(float(np.mean(cube_ms) / np.mean(sparse_ms)), 2)
        if compare:
            fq = _field(prof, compare, threads, cuda, chunk, workers, tree)
            rows_q, meshes_q = _timed_frames(fq, seq, idx, res, not no_reuse, set(dense_frames_), timed, progress,
                                             f"{res} cells, {compare}")
            r_out[compare] = {
                "fps": round(1000 * len(rows_q) / sum(r["total_ms"] for r in rows_q), 2),
                "p2s_mm_vs_fp32": [round(_p2s_mm(meshes_q[i][0], meshes[i][0]), 3) for i in dense_frames_],
                "p2s_mm_vs_dense_fp32": [round(_p2s_mm(meshes_q[i][0], b["dense_meshes"][i]), 3)
                                         for i in dense_frames_]}
            fq.close()
        out["resolutions"][str(res)] = r_out
        out[f"fps_{res}"] = r_out["fps"]
        # Issue 9's figures name the official code's dense grid, the full (res+1)^3 cube: queries as a
        # share of it, and the speed-up over evaluating it (when --cube-frames ran). The stricter
        # figures against the whole grid of our own per-axis box go by the names ending in _box.
        out[f"query_fraction_{res}"] = r_out["query_fraction_of_cube"]
        out[f"query_fraction_box_{res}"] = r_out["query_fraction"]
        if "speedup_vs_dense_cube" in r_out:
            out[f"speedup_vs_dense_{res}"] = r_out["speedup_vs_dense_cube"]
        if "speedup_vs_dense" in r_out:
            out[f"speedup_vs_dense_box_{res}"] = r_out["speedup_vs_dense"]
            out[f"speedup_vs_mise_{res}"] = r_out["speedup_vs_mise"]
    # the worst frame over every resolution: (missing + extra) area against the dense mesh
    out["missing_area_fraction"] = round(worst, 6) if dense_frames_ else None
    # the same less what lies inside the sparse surface (None without libigl or dense frames)
    out["missing_visible_area_fraction"] = round(max(visible), 6) if visible and None not in visible else None
    out["peak_fraction"] = min(r["peak_fraction"] for r in out["resolutions"].values())  # the weaker resolution
    if live_seconds > 0:
        stage(f"{res_list[0]} cells: {live_seconds:g} s live through the frame loop")
        out["live"] = {"resolution": res_list[0], **_live(fld, seq, res_list[0], not no_reuse, live_seconds, timed)}
    fld.close()
    if plot is not None:
        out["plot"] = _plot(per_frame_rows, plot)
    return out


def _plot(rows_by_res: dict[int, list[dict]], path: Path) -> str | None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    stages = ("pose", "field", "grid", "mesh", "normals")
    fig, axes = plt.subplots(1, len(rows_by_res), figsize=(6 * len(rows_by_res), 4), squeeze=False)
    for ax, (res, rows) in zip(axes[0], rows_by_res.items()):
        x = np.arange(len(rows))
        bottom = np.zeros(len(rows))
        for s in stages:
            v = np.array([r.get(f"{s}_ms", 0.0) for r in rows])
            ax.bar(x, v, bottom=bottom, label=s)
            bottom += v
        ax.set_title(f"{res} cells: ms per frame by stage")
        ax.set_xlabel("benchmark frame")
        ax.set_ylabel("ms")
        ax.set_xticks(x, [str(r["frame"]) for r in rows], rotation=90, fontsize=7)
    axes[0][0].legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return str(path)


def _summary(r: dict) -> str:
    lines = [f"runtime on {r['profile']} ({r['precision']}, {', '.join(r['providers'])}), motion {r['motion']}, "
             f"{len(r['frames'])} frames; matmul peak {r['matmul_peak_gflops']} GFLOP/s"]
    for res, x in r["resolutions"].items():
        s = ", ".join(f"{k} {v:.0f}" for k, v in x["stage_ms"].items())
        cycle = f"; {x['fps_cycle']} fps over a reuse cycle" if "fps_cycle" in x else ""
        line = (f"  {res}: {x['fps']} fps{cycle} ({x['ms_per_frame']} ms: {s}), {x['queries_per_frame']:,} queries "
                f"({100 * x['query_fraction_of_cube']:.2f}% of the dense {int(res) + 1}^3 cube, "
                f"{100 * x['query_fraction']:.2f}% of the box's grid), field {x['field_points_per_s']:,} points/s = "
                f"{100 * x['peak_fraction']:.0f}% of peak")
        if "speedup_vs_dense" in x:
            line += (f"; {x['speedup_vs_dense']}x dense (same box)"
                     + (f", {x['speedup_vs_dense_cube']}x the official dense cube" if "speedup_vs_dense_cube" in x else "")
                     + f", {x['speedup_vs_mise']}x MISE; area vs dense: "
                     f"{100 * x['missing_area_fraction']:.3f}% missing"
                     + (f" ({100 * x['missing_visible_area_fraction']:.3f}% outside the sparse surface)"
                        if "missing_visible_area_fraction" in x else "")
                     + f", {100 * x['extra_area_fraction']:.3f}% extra")
        for prec in ("int8",):  # --compare-precision: the same frames through the other graphs
            q = x.get(prec)
            if isinstance(q, dict):
                off = q.get("p2s_mm_vs_fp32") or []
                line += f"\n    {prec}: {q['fps']} fps" + (
                    f", its mesh {min(off):.2f}-{max(off):.2f} mm from fp32's (Point2Surface, {len(off)} "
                    "frames)" if off else
                    " (no dense frames: no distance to fp32's mesh measured)")
        lines.append(line)
    if "live" in r:
        lv = r["live"]
        def num(x) -> str:
            return "?" if x is None else f"{x:.1f}"
        lines.append(f"  live at {lv['resolution']}: {num(lv.get('fps'))} fps while the motion played at "
                     f"{num(lv.get('source_fps'))} poses/s, {lv.get('skipped')} skipped")
    return "\n".join(lines)
