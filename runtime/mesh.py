"""Surface extraction: marching cubes (scikit-image) on the refined band of a sparse grid."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.grid import SparseGrid


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray
    """(V, 3) float32 positions, metres."""
    faces: np.ndarray
    """(F, 3) int32 vertex indices, counter-clockwise seen from outside."""
    normals: np.ndarray | None = None
    """(V, 3) unit normals (from the SDF gradient unless replaced by predicted ones)."""


def extract_surface(grid: SparseGrid, level: float = 0.0) -> Mesh:
    """The ``level`` isosurface of ``grid`` (outward normals, faces oriented outward)."""
    from skimage.measure import marching_cubes
    v = grid.values
    if not (v.min() < level < v.max()):
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32))
    verts, faces, normals, _ = marching_cubes(v, level=level, spacing=(grid.spec.spacing,) * 3,
                                              mask=grid.mask, gradient_direction="descent")
    verts = verts + grid.spec.lo
    # With "descent" skimage winds faces outward for a field that grows outward (an SDF), and
    # its normals point down the field: negate them to point outward.
    return Mesh(verts.astype(np.float32), faces.astype(np.int32), (-normals).astype(np.float32))
