"""Mesh files (trimesh does the I/O) as plain arrays."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.fileio import atomic_write


class MeshFileError(ValueError):
    """A mesh file cannot be read or holds no triangles; the message names the file."""


def load_mesh(path: str | Path, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices (times ``scale``) and (F, 3) int64 triangles of an .obj/.ply/.off/.stl."""
    import trimesh
    path = Path(path)
    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception as e:
        raise MeshFileError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from None
    v = np.asarray(m.vertices, dtype=np.float64) * scale
    f = np.asarray(m.faces, dtype=np.int64)
    if f.ndim != 2 or len(f) == 0 or f.shape[1] != 3:
        raise MeshFileError(f"{path}: no triangles")
    if not np.all(np.isfinite(v)):
        raise MeshFileError(f"{path}: NaN/inf vertex coordinates")
    return v, f


def save_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> Path:
    """Write a mesh in the format of ``path``'s suffix, atomically."""
    import trimesh
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    m = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_normals=normals, process=False)
    with atomic_write(path) as f:
        m.export(f, file_type=path.suffix.lstrip(".").lower())
    return path
