"""Turning a subject's SDF into a "scan": marching cubes on a coarse-to-fine grid, then what real
scanners do to meshes: surface noise, holes (armpits, soles), uneven triangulation."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.grid import GridSpec, evaluate_sparse
from runtime.mesh import Mesh, extract_surface, vertex_normals
from training.data.synth.clothed import PosedSubject


@dataclass(frozen=True)
class ScannerConfig:
    """How scans are made; each realism effect can be switched off."""

    resolution: float = 0.006
    """Grid spacing of the surface extraction, metres."""
    noise: float = 0.001
    """Standard deviation of the surface noise along the normal, metres (0: off)."""
    holes: bool = True
    """Cut holes where scanners cannot see: under the arms, the soles."""
    uneven: float = 0.4
    """Strength of the uneven triangulation, 0 (uniform) to 0.9: the grid is warped smoothly so
    triangles are up to (1 + uneven) / (1 - uneven) times larger in some regions than in others."""
    seed: int = 0


@dataclass(frozen=True)
class ScanResult:
    clean: Mesh
    """The subject's surface before scanner effects (ground truth)."""
    scan: Mesh
    """With noise, holes and uneven triangulation."""
    queries: int
    """SDF evaluations spent."""


_PERIOD = 0.23  # metres: the warp's wavelength


def _warp(u: np.ndarray, amp: float, phase: np.ndarray) -> np.ndarray:
    k = 2 * np.pi / _PERIOD
    return u + amp / k * np.sin(k * u + phase)


def open_edges(faces: np.ndarray) -> int:
    """How many edges of the triangles ``faces`` (F, 3) belong to one triangle only (0: closed)."""
    f = np.asarray(faces, dtype=np.int64)
    if not len(f):
        return 0
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e[:, 0] * (int(f.max()) + 1) + e[:, 1], return_counts=True)
    return int((counts == 1).sum())


def scan(posed: PosedSubject, cfg: ScannerConfig = ScannerConfig(), frame: int = 0) -> ScanResult:
    """Extract the surface of ``posed`` and degrade it like a scanner would."""
    rng = np.random.default_rng([cfg.seed, frame])
    amp = float(np.clip(cfg.uneven, 0.0, 0.9))
    phase = rng.uniform(0, 2 * np.pi, size=3)
    lo, hi = posed.bounds()
    spec = GridSpec.around(lo, hi, cfg.resolution, levels=3, pad=0.03)
    f = (lambda p: posed.sdf(_warp(p, amp, phase))) if amp > 0 else posed.sdf
    # The subject's SDF bounds the distance only loosely where garments fold (an extreme pose), and
    # the coarse-to-fine pass can then skip a cell the surface crosses, leaving a slit in the truth:
    # a mesh with open edges is made again with twice the margin (twice at most).
    margin, queries = 0.75 * (1 + amp), 0
    for attempt in range(3):
        grid = evaluate_sparse(f, spec, margin=margin)
        queries += grid.queries
        m = extract_surface(grid)
        if not open_edges(m.faces) or attempt == 2:
            break
        margin *= 2
    verts = _warp(m.vertices.astype(np.float64), amp, phase) if amp > 0 else m.vertices.astype(np.float64)
    faces = m.faces.astype(np.int64)
    clean = Mesh(verts.astype(np.float32), faces.astype(np.int32), vertex_normals(verts, faces).astype(np.float32))
    v = verts.copy()
    if cfg.noise > 0:
        v += clean.normals * rng.normal(scale=cfg.noise, size=(len(v), 1))
    f_keep = faces
    if cfg.holes and posed.owner.hole_mask.any():
        from scipy.spatial import cKDTree
        dist, idx = cKDTree(posed.vertices).query(verts, workers=-1)
        in_hole = posed.owner.hole_mask[idx] & (dist < 0.03)
        f_keep = faces[~in_hole[faces].any(axis=1)]
    used = np.unique(f_keep)
    remap = -np.ones(len(v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    sv, sf = v[used], remap[f_keep]
    scanned = Mesh(sv.astype(np.float32), sf.astype(np.int32), vertex_normals(sv, sf).astype(np.float32))
    return ScanResult(clean=clean, scan=scanned, queries=queries)
