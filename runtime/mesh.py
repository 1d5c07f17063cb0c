"""Surface extraction: marching cubes (scikit-image) on the refined band of a sparse grid."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.grid import BandGrid, SparseGrid


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray
    """(V, 3) float32 positions, metres."""
    faces: np.ndarray
    """(F, 3) int32 vertex indices, counter-clockwise seen from outside."""
    normals: np.ndarray | None = None
    """(V, 3) unit normals (from the SDF gradient unless replaced by predicted ones)."""


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals of a triangle mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(N, 3) barycentric coordinates of points ``p`` (N, 3) in triangles ``tri`` (N, 3, 3),
    clamped into the triangle (for closest points, which lie on it)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) < 1e-20, 1e-20, den)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    out = np.clip(np.stack([1 - v - w, v, w], axis=1), 0, 1)
    return out / np.maximum(out.sum(1, keepdims=True), 1e-12)


def _empty_mesh() -> Mesh:
    return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32))


def extract_surface(grid: SparseGrid | BandGrid, level: float = 0.0) -> Mesh:
    """The ``level`` isosurface of ``grid`` (outward normals, faces oriented outward).

    A band grid's surface (level 0) is meshed on the box of its crossed cells alone: marching
    cubes walks every cell of the volume it is given, mask or not, and that box is a part of the
    grid fitted around the posed subject (the same vertices, faces and normals as the whole grid)."""
    from skimage.measure import marching_cubes
    v = grid.values
    offset = np.zeros(3)
    if isinstance(grid, BandGrid) and level == 0.0:
        if not len(grid.crossed):
            return _empty_mesh()
        # a cell's nodes are its base and base + 1 (skimage takes a vertex's normal from its
        # cell's own corners, so nothing outside the box changes the mesh)
        lo = grid.crossed.min(0)
        hi = grid.crossed.max(0) + 2
        v = v[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        mask = grid.box_mask(lo, v.shape)
        offset = lo * grid.spec.spacing
    else:
        mask = grid.mask
        if not mask.any():
            return _empty_mesh()
    if not (v.min() < level < v.max()):
        return _empty_mesh()
    try:
        verts, faces, normals, _ = marching_cubes(v, level=level, spacing=(grid.spec.spacing,) * 3,
                                                  mask=mask, gradient_direction="descent")
    except RuntimeError:  # scikit-image: "No surface found" within the mask
        return _empty_mesh()
    verts = verts + (grid.spec.lo + offset)
    # With "descent" skimage winds faces outward for a field that grows outward (an SDF), and
    # its normals point down the field: negate them to point outward.
    return Mesh(verts.astype(np.float32), faces.astype(np.int32), (-normals).astype(np.float32))
