"""Coarse-to-fine evaluation of a signed distance function on a regular grid.

Only cells that can hold the surface are refined: a cell whose smallest corner |SDF| is
under ``margin`` times its diagonal is split in eight, level after level, down to the target
spacing. Nodes never refined get trilinear values from the level above (right sign, rough
magnitude), and ``mask`` marks the fine cells that were refined, which is all marching cubes
needs. The same evaluator serves synthetic scans (an analytic SDF) and the runtime (a network).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

SdfFn = Callable[[np.ndarray], np.ndarray]
"""points (N, 3) float -> signed distances (N,), negative inside."""


@dataclass(frozen=True)
class GridSpec:
    """Where the grid lies and how fine it is."""

    lo: np.ndarray
    """(3,) lower corner, metres."""
    hi: np.ndarray
    """(3,) upper corner, metres (grown to fit whole coarse cells)."""
    spacing: float
    """Finest node spacing, metres."""
    levels: int = 3
    """Coarse levels above the finest: the coarsest spacing is spacing * 2**levels."""

    @staticmethod
    def around(lo: np.ndarray, hi: np.ndarray, spacing: float, levels: int = 3, pad: float = 0.02) -> "GridSpec":
        lo = np.asarray(lo, float) - pad
        hi = np.asarray(hi, float) + pad
        stride = spacing * 2 ** levels
        cells = np.ceil((hi - lo) / stride).astype(int)
        return GridSpec(lo=lo, hi=lo + cells * stride, spacing=float(spacing), levels=int(levels))

    @property
    def shape(self) -> tuple[int, int, int]:
        n = np.round((self.hi - self.lo) / self.spacing).astype(int) + 1
        return int(n[0]), int(n[1]), int(n[2])


@dataclass(frozen=True)
class SparseGrid:
    """The result of :func:`evaluate_sparse`."""

    values: np.ndarray
    """(nx, ny, nz) float32 SDF at every fine node (exact where evaluated, interpolated elsewhere)."""
    mask: np.ndarray
    """(nx, ny, nz) bool: nodes of refined fine cells (where the surface can be)."""
    spec: GridSpec
    queries: int
    """SDF evaluations spent, all levels."""

    def node_positions(self, index: np.ndarray) -> np.ndarray:
        """(N, 3) index-space coordinates (may be fractional) -> world positions."""
        return self.spec.lo + np.asarray(index) * self.spec.spacing


def _upsample(a: np.ndarray) -> np.ndarray:
    """Trilinear upsampling of node values: (m1, m2, m3) -> (2m1-1, 2m2-1, 2m3-1)."""
    for ax in range(3):
        shape = list(a.shape)
        shape[ax] = 2 * shape[ax] - 1
        out = np.empty(shape, dtype=a.dtype)
        even = [slice(None)] * 3
        even[ax] = slice(0, None, 2)
        odd = [slice(None)] * 3
        odd[ax] = slice(1, None, 2)
        lo_s = [slice(None)] * 3
        lo_s[ax] = slice(0, -1)
        hi_s = [slice(None)] * 3
        hi_s[ax] = slice(1, None)
        out[tuple(even)] = a
        out[tuple(odd)] = 0.5 * (a[tuple(lo_s)] + a[tuple(hi_s)])
        a = out
    return a


def _cell_min_abs(v: np.ndarray) -> np.ndarray:
    """(m1, m2, m3) node values -> (m1-1, m2-1, m3-1) smallest |value| over each cell's 8 corners."""
    a = np.abs(v)
    m = np.minimum(a[:-1], a[1:])
    m = np.minimum(m[:, :-1], m[:, 1:])
    return np.minimum(m[:, :, :-1], m[:, :, 1:])


def _dilate_cells_to_nodes(active: np.ndarray) -> np.ndarray:
    """Cells (c1, c2, c3) at stride 2 in the new lattice -> node mask (2c1+1, 2c2+1, 2c3+1)."""
    c = active.shape
    nodes = np.zeros((2 * c[0] + 1, 2 * c[1] + 1, 2 * c[2] + 1), dtype=bool)
    for a in range(3):
        for b in range(3):
            for d in range(3):
                nodes[a:a + 2 * c[0]:2, b:b + 2 * c[1]:2, d:d + 2 * c[2]:2] |= active
    return nodes


def evaluate_sparse(f: SdfFn, spec: GridSpec, margin: float = 0.6, chunk: int = 65536) -> SparseGrid:
    """Evaluate ``f`` coarse to fine on ``spec``; see the module docstring.

    ``margin`` scales the refinement threshold, in cell diagonals. A cell the surface crosses
    has a corner within half a diagonal of it, so 0.5 is the bound for an exact SDF; the default
    0.6 adds a safety factor; use more for functions that only bound the distance loosely.
    """
    n = np.array(spec.shape)
    L = spec.levels
    s = 2 ** L
    if np.any((n - 1) % s):
        raise ValueError(f"grid shape {tuple(n)} does not fit whole coarse cells of {s}; use GridSpec.around")
    queries = 0

    def run(idx: np.ndarray) -> np.ndarray:
        nonlocal queries
        pts = spec.lo + idx * spec.spacing
        out = np.empty(len(pts), dtype=np.float32)
        for i in range(0, len(pts), chunk):
            out[i:i + chunk] = f(pts[i:i + chunk])
        queries += len(pts)
        return out

    coarse_shape = (n - 1) // s + 1
    idx = np.stack(np.meshgrid(*[np.arange(k) * s for k in coarse_shape], indexing="ij"), -1).reshape(-1, 3)
    vals = run(idx).reshape(coarse_shape)
    active_nodes = np.ones(coarse_shape, dtype=bool)
    for level in range(L, 0, -1):
        h = spec.spacing * 2 ** level
        cells = _cell_min_abs(vals) < margin * h * np.sqrt(3.0)
        # Cells touching an unrefined region carry interpolated corners: refine only those with exact corners.
        new_nodes = _dilate_cells_to_nodes(cells)
        vals = _upsample(vals)
        stride = 2 ** (level - 1)
        exact = np.zeros(vals.shape, dtype=bool)
        exact[::2, ::2, ::2] = active_nodes
        todo = new_nodes & ~exact
        ii = np.argwhere(todo)
        if len(ii):
            vals[todo] = run(ii * stride)
        active_nodes = new_nodes | exact
        final_cells = cells
    mask = _dilate_cells_to_nodes(final_cells) if L > 0 else np.ones(vals.shape, dtype=bool)
    return SparseGrid(values=vals.astype(np.float32), mask=mask, spec=spec, queries=queries)


def evaluate_dense(f: SdfFn, spec: GridSpec, chunk: int = 65536) -> np.ndarray:
    """Every node, for reference and tests: (nx, ny, nz) float32."""
    n = spec.shape
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    pts = spec.lo + idx * spec.spacing
    out = np.empty(len(pts), dtype=np.float32)
    for i in range(0, len(pts), chunk):
        out[i:i + chunk] = f(pts[i:i + chunk])
    return out.reshape(n)
