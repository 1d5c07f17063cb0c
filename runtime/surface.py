"""One frame's surface from a subject field: a grid over the posed bounds, coarse-to-fine SDF
evaluation, marching cubes on the refined band, and f_norm's normals at the vertices."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.field import SubjectField
from runtime.grid import GridSpec, SparseGrid, evaluate_sparse
from runtime.mesh import Mesh, extract_surface


@dataclass(frozen=True)
class SurfaceConfig:
    """How finely and how carefully the surface is extracted."""

    resolution: int = 256
    """Cells along the longest axis of the posed bounds (the grid's finest level)."""
    levels: int = 4
    """Coarse levels above the finest (the coarsest cell is 2**levels fine cells)."""
    margin: float = 1.0
    """Refinement threshold in cell diagonals: a learned SDF is not an exact distance, so more than
    the exact bound of 0.5."""
    predicted_normals: bool = True
    """Normals from f_norm at the vertices (else the SDF gradient that marching cubes gives)."""


def grid_for_frame(field: SubjectField, cfg: SurfaceConfig) -> GridSpec:
    lo, hi = field.posed_bounds()
    spacing = float((hi - lo).max()) / cfg.resolution
    return GridSpec.around(lo, hi, spacing, levels=cfg.levels, pad=0.0)


def frame_surface(field: SubjectField, cfg: SurfaceConfig = SurfaceConfig()) -> tuple[Mesh, SparseGrid]:
    """The mesh of the frame ``field`` is set to, and the sparse grid it came from."""
    grid = evaluate_sparse(field.sdf, grid_for_frame(field, cfg), margin=cfg.margin)
    mesh = extract_surface(grid)
    if cfg.predicted_normals and len(mesh.vertices):
        mesh = Mesh(mesh.vertices, mesh.faces, field.normals(mesh.vertices))
    return mesh, grid
