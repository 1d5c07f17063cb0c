"""Coarse-to-fine evaluation of a signed distance function on a regular grid.

Only cells that can hold the surface are refined: a cell whose smallest corner |SDF| is
under ``margin`` times its diagonal is split in eight, level after level, down to the target
spacing. Nodes never refined get trilinear values from the level above (right sign, rough
magnitude), and ``mask`` marks the fine cells that were refined, which is all marching cubes
needs. The same evaluator serves synthetic scans (an analytic SDF) and the runtime (a network).
"""
from __future__ import annotations

import threading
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


class _Runner:
    """Calls ``f`` on lattice indices in chunks and counts the points."""

    def __init__(self, f: SdfFn, spec: GridSpec, chunk: int) -> None:
        self.f, self.spec, self.chunk, self.queries = f, spec, chunk, 0

    def __call__(self, idx: np.ndarray, level: int = 0) -> np.ndarray:
        """(K, 3) indices on the lattice of ``level`` (spacing x 2**level) -> (K,) float32 values."""
        pts = self.spec.lo + idx * (self.spec.spacing * 2 ** level)
        out = np.empty(len(pts), dtype=np.float32)
        for i in range(0, len(pts), self.chunk):
            out[i:i + self.chunk] = self.f(pts[i:i + self.chunk])
        self.queries += len(pts)
        return out


def _check_whole(spec: GridSpec) -> None:
    n = np.array(spec.shape)
    s = 2 ** spec.levels
    if np.any((n - 1) % s):
        raise ValueError(f"grid shape {tuple(n)} does not fit whole coarse cells of {s}; use GridSpec.around")


def _coarsest(run: _Runner) -> np.ndarray:
    """Check that ``run``'s spec holds whole coarse cells and evaluate its coarsest lattice."""
    spec = run.spec
    _check_whole(spec)
    s = 2 ** spec.levels
    shape = tuple(int(k) for k in (np.array(spec.shape) - 1) // s + 1)
    idx = np.stack(np.meshgrid(*[np.arange(k) * s for k in shape], indexing="ij"), -1).reshape(-1, 3)
    return run(idx).reshape(shape)


def evaluate_sparse(f: SdfFn, spec: GridSpec, margin: float = 0.6, chunk: int = 65536) -> SparseGrid:
    """Evaluate ``f`` coarse to fine on ``spec``; see the module docstring.

    ``margin`` scales the refinement threshold, in cell diagonals. A cell the surface crosses
    has a corner within half a diagonal of it, so 0.5 is the bound for an exact SDF; the default
    0.6 adds a safety factor; use more for functions that only bound the distance loosely.
    """
    run = _Runner(f, spec, chunk)
    vals = _coarsest(run)
    L, coarse_shape = spec.levels, np.array(vals.shape)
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
    return SparseGrid(values=vals.astype(np.float32), mask=mask, spec=spec, queries=run.queries)


def evaluate_dense(f: SdfFn, spec: GridSpec, chunk: int = 65536) -> np.ndarray:
    """Every node, for reference and tests: (nx, ny, nz) float32."""
    n = spec.shape
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    return _Runner(f, spec, chunk)(idx).reshape(n)


# -- The runtime's evaluator: bounds instead of values where the sign is certain, surface tracking
# at the finest level, temporal reuse ------------------------------------------------------------

_OFFS = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
"""(27, 3) node offsets of a cell's children lattice (a cell of 2 child spacings)."""
_CORNER_OFFS = np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), -1).reshape(-1, 3)
"""(8, 3) corner offsets of a cell."""
_NEW_OFFS = _OFFS[~np.all(_OFFS % 2 == 0, axis=1)]
"""(19, 3) the child nodes a cell adds."""
_CHILD_CELLS = _CORNER_OFFS
"""(8, 3) a cell's 8 child cells, as offsets of their base node (child lattice, from 2 x base)."""
_FACES = [(ax, side) for ax in range(3) for side in (0, 1)]


def _near_corners() -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The new nodes grouped by kind (edge midpoints, face centres, the centre): their offsets
    (n, 3), the indices of their nearest corners (n, m), and that distance in child spacings."""
    out = []
    odd = (_NEW_OFFS % 2 == 1).sum(1)
    for k in (1, 2, 3):
        offs = _NEW_OFFS[odd == k]
        dist = np.linalg.norm(offs[:, None, :] - 2 * _CORNER_OFFS[None], axis=-1)
        near = np.stack([np.flatnonzero(np.isclose(row, np.sqrt(k))) for row in dist])
        out.append((offs, near, float(np.sqrt(k))))
    return out


_NEAR = _near_corners()


@dataclass(frozen=True)
class BandConfig:
    """How :func:`evaluate_band` decides where the surface can be."""

    coarse_lipschitz: float = 3.0
    """The same bound for the levels above the last two, where a miss loses a whole blob and queries
    are cheap (few nodes)."""
    lipschitz: float = 1.5
    """Assumed bound of |grad f| at the two finest levels. A cell is refined when a corner value is within lipschitz x half its
    diagonal of zero, or its corners differ in sign; a node's sign is taken from a corner (without
    evaluating it) when that corner's |value| exceeds lipschitz x their distance. 1 is exact for a
    true distance; a learned SDF is steeper in places, hence the default."""
    chunk: int = 1 << 20
    """Points per call of the function (the field splits them further for its graphs)."""

    def lip(self, level: int) -> float:
        """The bound used for cells of ``level`` (0 finest)."""
        return self.lipschitz if level <= 1 else max(self.lipschitz, self.coarse_lipschitz)


@dataclass
class BandGrid:
    """The result of :func:`evaluate_band`: a fine grid, exact at the corners of every cell the
    surface crosses."""

    values: np.ndarray
    """(nx, ny, nz) float32: exact where ``exact``, else a signed lower bound or +1 (never looked at)."""
    exact: np.ndarray
    """(nx, ny, nz) bool: nodes the function was evaluated at."""
    crossed: np.ndarray
    """(K, 3) int: base nodes of the fine cells whose corners differ in sign (what marching cubes meshes)."""
    spec: GridSpec
    queries: int
    """Function evaluations, all levels."""
    level_queries: list[int]
    """Evaluations per level, coarsest first (a reused frame starts at :func:`reuse_level`)."""
    reused: bool = False
    """Started from the previous frame's band instead of the coarsest level."""

    @property
    def mask(self) -> np.ndarray:
        """(nx, ny, nz) bool for scikit-image's ``marching_cubes(mask=)``, which meshes the cell whose
        upper corner is a True node: the crossed cells only."""
        return self.box_mask(np.zeros(3, dtype=np.int64), self.values.shape)

    def box_mask(self, lo: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """:attr:`mask` on the nodes of a box starting at node ``lo`` (3,) of this grid, of ``shape``
        (holding every crossed cell)."""
        m = np.zeros(shape, dtype=bool)
        if len(self.crossed):
            c = self.crossed - lo + 1
            m[c[:, 0], c[:, 1], c[:, 2]] = True
        return m


class _Evaluator:
    """One call of :func:`evaluate_band`: the function, what was evaluated per level, and which nodes
    of the current level are exact (``exact``, set as the levels go)."""

    def __init__(self, f: SdfFn, spec: GridSpec, cfg: BandConfig) -> None:
        self.spec, self.cfg = spec, cfg
        self.runner = _Runner(f, spec, cfg.chunk)
        self.level_queries: list[int] = []
        self.exact: np.ndarray | None = None
        """None while the coarsest lattice (all exact) is the current one."""

    def run(self, idx: np.ndarray, level: int) -> np.ndarray:
        self.level_queries[-1] += len(idx)
        return self.runner(idx, level)

    @staticmethod
    def level_shape(n: np.ndarray, level: int) -> tuple[int, ...]:
        return tuple(int(k) for k in (n - 1) // 2 ** level + 1)


_ROW_VIEW = {8: (np.uint64, 0x0101010101010101), 4: (np.uint32, 0x01010101), 2: (np.uint16, 0x0101)}
"""Row width -> (unsigned type of that many bytes, the value of a row of all True)."""


def _rows(b: np.ndarray) -> tuple[np.ndarray, int]:
    """(K, m) bool, m in 2/4/8 -> (K,) integers whose bytes are the rows, and the value of all True:
    any/all along a row in one comparison (numpy's reductions along a short axis are 20-40x slower)."""
    tp, full = _ROW_VIEW[b.shape[1]]
    return np.ascontiguousarray(b).view(tp)[:, 0], full


def _any_row(b: np.ndarray) -> np.ndarray:
    if b.shape[1] not in _ROW_VIEW:
        return b.any(1)
    return _rows(b)[0] != 0


def _mixed(v: np.ndarray) -> np.ndarray:
    """(K, m) values -> (K,) bool: both sides of the surface among them (scikit-image counts v <= level
    as inside)."""
    if v.shape[1] not in _ROW_VIEW:
        return (v.min(1) <= 0) & (v.max(1) > 0)
    r, full = _rows(v <= 0)
    return (r != 0) & (r != full)


def _refine_rule(corner_vals: np.ndarray, threshold: float) -> np.ndarray:
    """(K, 8) corner values (exact or signed bounds) -> (K,) bool: the surface may cross the cell."""
    t = np.float32(threshold)
    return _mixed(corner_vals) | _any_row((corner_vals < t) & (corner_vals > -t))


def _largest_magnitude(v: np.ndarray) -> np.ndarray:
    """(..., m) values -> (...,) the value of largest magnitude along the last axis (the first of equals)."""
    best = v[..., 0]
    for j in range(1, v.shape[-1]):
        c = v[..., j]
        best = np.where(np.abs(c) > np.abs(best), c, best)
    return best


def evaluate_band(f: SdfFn, spec: GridSpec, cfg: BandConfig = BandConfig(),
                  start: np.ndarray | None = None) -> BandGrid:
    """Evaluate ``f`` coarse to fine on ``spec`` where the surface can be, and exactly at the corners
    of every fine cell the surface crosses (so marching cubes on those cells gives the same mesh as
    on the dense grid, as long as |grad f| stays under ``cfg.lipschitz``).

    Coarse levels refine a cell when its corners differ in sign or one is within lipschitz x half a
    diagonal of zero (where a surface inside the cell could be). A refined cell's new nodes are
    evaluated only where their corners do not already bound them: a node farther than |v_c| / L from
    corner c has c's sign and |value| >= |v_c| - L |p - c|, which is all the next level needs when
    that bound clears its threshold. At the finest level the crossed cells are found from signs,
    their corners evaluated, and the surface followed across every face with a sign change until it
    closes, so a component found anywhere is found whole.

    ``start`` (K, 3) int: cells of level :func:`reuse_level` (this spec's indices) to start from
    instead of the coarsest level (temporal reuse, see ``runtime.surface.SurfaceExtractor``); the
    band grows wherever the surface may reach its edge.
    """
    n = np.array(spec.shape)
    L = spec.levels
    if L < 1:
        raise ValueError("evaluate_band needs at least one coarse level")
    _check_whole(spec)
    ev = _Evaluator(f, spec, cfg)
    h = spec.spacing
    thr = lambda level: cfg.lip(level) * (h * 2 ** level) * np.sqrt(3.0) / 2  # noqa: E731  refine a cell of this level

    if start is None:
        vals = _coarsest(ev.runner)
        ev.level_queries.append(vals.size)
        cells = np.argwhere(np.ones(tuple(k - 1 for k in vals.shape), dtype=bool))
        level = L
        reused = False
    else:
        level = reuse_level(spec)
        vals, cells = _start_from(ev, n, start, level, thr(level))
        reused = True
    # cells: (K, 3) candidate cells at ``level``, every corner set in ``vals``.
    while level > 0:
        cv = vals.reshape(-1)[_cell_corner_flat(cells, vals.shape)]  # (K, 8)
        keep = _refine_rule(cv, thr(level))
        cells, cv = cells[keep], cv[keep]
        ev.level_queries.append(0)
        vals = _children(ev, vals, cells, cv, level, thr(level - 1) if level > 1 else 0.0)
        cells = (2 * cells[:, None, :] + _CHILD_CELLS[None]).reshape(-1, 3)
        level -= 1
    values, exact, crossed = _track(ev, vals, cells)
    return BandGrid(values=values, exact=exact, crossed=crossed, spec=spec, queries=sum(ev.level_queries),
                    level_queries=ev.level_queries, reused=reused)


# Per-level node state while refining: values (float32 array) hold exact values at evaluated nodes,
# signed lower bounds at bounded ones; the evaluator's ``exact`` marks the former.

_SCRATCH = threading.local()


def _unique(flat: np.ndarray, size: int) -> np.ndarray:
    """Sorted unique values of ``flat`` (indices below ``size``).

    Each index writes its position into a scratch array of ``size`` entries kept between calls (one
    per thread), and the positions that read back their own mark one copy of every value: the work
    follows ``len(flat)``, not the grid (a marker array that is zeroed and scanned cost 3-5 ms a
    call on a 256-cell grid, 30 ms a frame; np.unique sorts all of ``flat``, 300 ms for 600k)."""
    flat = np.asarray(flat)
    if len(flat) < 1024:
        return np.unique(flat)
    buf = getattr(_SCRATCH, "positions", None)
    if buf is None or len(buf) < size:
        buf = _SCRATCH.positions = np.empty(max(size, 1), dtype=np.int32)
    pos = np.arange(len(flat), dtype=np.int32)
    buf[flat] = pos  # any one of a value's positions is left: every value keeps exactly one
    return np.sort(flat[buf[flat] == pos])


def _strides(shp: tuple[int, ...]) -> np.ndarray:
    return np.array([shp[1] * shp[2], shp[2], 1], dtype=np.int64)


def _children(ev: _Evaluator, vals: np.ndarray, cells: np.ndarray, cv: np.ndarray, level: int,
              need: float) -> np.ndarray:
    """Values on the next finer lattice for the children of ``cells`` (K, 3) at ``level``: corners
    copied, new nodes bounded from the corners where the bound clears ``need`` (> 0 at the finest
    level: a known sign), evaluated elsewhere."""
    n = np.array(vals.shape)
    shp = tuple(int(k) for k in 2 * (n - 1) + 1)
    st = _strides(shp)
    out = np.ones(shp, dtype=np.float32)
    exact = np.zeros(shp, dtype=bool)
    of, ef = out.reshape(-1), exact.reshape(-1)
    base = (2 * cells) @ st  # (K,) flat base node of each cell on the finer lattice
    corner_flat = (base[:, None] + (2 * _CORNER_OFFS) @ st).reshape(-1)
    of[corner_flat] = cv.reshape(-1)
    prev_exact = ev.exact
    if prev_exact is None:
        ef[corner_flat] = True
    else:
        ef[corner_flat] = prev_exact.reshape(-1)[_cell_corner_flat(cells, vals.shape).reshape(-1)]
    # new nodes: the bound their nearest corners give (2 for an edge's midpoint, 4 for a face's
    # centre, 8 for the cell's centre; farther corners hardly ever bound better)
    hc = ev.spec.spacing * 2 ** (level - 1)
    lip = ev.cfg.lip(level) * hc
    lbs, negs, flats = [], [], []
    for offs, near, d in _NEAR:
        best = _largest_magnitude(cv[:, near])  # (K, n): the nearest corners' farthest from zero
        lbs.append((np.abs(best) - np.float32(lip * d)).reshape(-1))
        negs.append((best < 0).reshape(-1))
        flats.append((base[:, None] + offs @ st).reshape(-1))
    lb, neg, flat = np.concatenate(lbs), np.concatenate(negs), np.concatenate(flats)
    # A node shared by cells may be bounded by any of them (every bound is valid); one bounded with
    # both signs (|grad f| above the assumed bound), or by none, is evaluated.
    ok = np.flatnonzero(lb > need)
    bound = np.zeros(out.size, dtype=np.float32)
    has = np.zeros(out.size, dtype=np.uint8)
    fo, no = flat[ok], neg[ok]
    bound[fo] = np.where(no, -lb[ok], lb[ok])
    has[fo[~no]] |= 1
    has[fo[no]] |= 2
    todo = _unique(flat, out.size)
    h = has[todo]
    known = (h == 1) | (h == 2)
    of[todo[known]] = bound[todo[known]]
    ev_flat = todo[~known]
    if len(ev_flat):
        of[ev_flat] = ev.run(np.stack(np.unravel_index(ev_flat, shp), -1), level - 1)
        ef[ev_flat] = True
    ev.exact = exact
    return out


def _evaluate_missing(ev: _Evaluator, vf: np.ndarray, ef: np.ndarray, flat_nodes: np.ndarray,
                      shp: tuple[int, ...], level: int) -> None:
    """Evaluate the nodes among ``flat_nodes`` (flat indices into a lattice of shape ``shp`` at
    ``level``) that are not exact yet, each once, into the flat views ``vf`` (values), ``ef`` (exact)."""
    need = _unique(flat_nodes[~ef[flat_nodes]], vf.size)
    if len(need):
        vf[need] = ev.run(np.stack(np.unravel_index(need, shp), -1), level)
        ef[need] = True


def _face_table() -> np.ndarray:
    """(256,) uint8: for a cell's corner signs packed as bits (bit j: corner j of ``_CORNER_OFFS`` is
    <= 0, as ``np.packbits(..., bitorder="little")`` packs them), bit k set when face k of ``_FACES``
    has both signs among its four corners."""
    masks = [int(np.sum(1 << np.flatnonzero(_CORNER_OFFS[:, ax] == side))) for ax, side in _FACES]
    codes = np.arange(256)
    out = np.zeros(256, dtype=np.uint8)
    for k, m in enumerate(masks):
        out |= (((codes & m) != 0) & ((codes & m) != m)).astype(np.uint8) << k
    return out


_FACE_MIXED = _face_table()


def _sign_codes(v: np.ndarray) -> np.ndarray:
    """(K, 8) corner values -> (K,) uint8, bit j set when corner j is <= 0 (inside, as scikit-image counts)."""
    return np.packbits(v <= 0, axis=1, bitorder="little")[:, 0]


def _track(ev: _Evaluator, vals: np.ndarray, cells: np.ndarray, known: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Finest level: the cells among ``cells`` whose corner signs differ, their corners evaluated,
    then the surface followed through faces with a sign change until no new cell turns up.
    ``known``: flat base nodes of cells already found crossed (not followed again, and part of the
    result)."""
    shp = vals.shape
    st = _strides(shp)
    exact = ev.exact
    vf, ef = vals.reshape(-1), exact.reshape(-1)
    ncell = np.array(shp) - 1
    coff = _CORNER_OFFS @ st  # (8,)
    seen = np.zeros(vals.size, dtype=bool)  # by base node

    crossed_all = []
    cand = _unique(cells @ st, vals.size)
    if known is not None and len(known):
        seen[known] = True
        crossed_all.append(known)
        cand = cand[~seen[cand]]
    first = True
    while len(cand):
        corners = cand[:, None] + coff[None]  # (K, 8)
        cs = vf[corners]
        if first:  # signs known from bounds: evaluate the corners of the cells that may cross
            mixed = _mixed(cs)
            cand, corners = cand[mixed], corners[mixed]
            _evaluate_missing(ev, vf, ef, corners.reshape(-1), shp, 0)
            cs = vf[corners]
            first = False
        code = _sign_codes(cs)
        really = (code != 0) & (code != 255)
        cand, faces = cand[really], _FACE_MIXED[code[really]]
        seen[cand] = True
        crossed_all.append(cand)
        # follow the surface: a face whose four (exact) corners differ in sign is shared with a crossed cell
        nxt = []
        for k, (ax, side) in enumerate(_FACES):
            c = cand[(faces & np.uint8(1 << k)) != 0]
            coord = (c // st[ax]) % shp[ax]
            if side:
                nxt.append(c[coord + 1 < ncell[ax]] + st[ax])
            else:
                nxt.append(c[coord > 0] - st[ax])
        nb = _unique(np.concatenate(nxt), vals.size)
        cand = nb[~seen[nb]]
        _evaluate_missing(ev, vf, ef, (cand[:, None] + coff[None]).reshape(-1), shp, 0)
    crossed_flat = np.concatenate(crossed_all) if crossed_all else np.zeros(0, np.int64)
    crossed = np.stack(np.unravel_index(_unique(crossed_flat, vals.size), shp), -1)
    return vals, exact, crossed


def _cell_corner_flat(cells: np.ndarray, shp: tuple[int, ...]) -> np.ndarray:
    """(K, 3) cell bases -> (K, 8) flat node indices of their corners."""
    st = _strides(shp)
    return (cells @ st)[:, None] + _CORNER_OFFS @ st


def reuse_level(spec: GridSpec) -> int:
    """The level a reused frame starts at: 2 (cells of 4 fine cells) when there is one, so the finer
    levels still bound most of their nodes instead of evaluating them."""
    return min(2, spec.levels)


def _start_from(ev: _Evaluator, n: np.ndarray, start: np.ndarray, level: int,
                threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Values at ``level`` for temporal reuse: the corners of the ``start`` cells evaluated, and the
    region grown (26 neighbours at a time) until every cell the surface may cross is surrounded by
    evaluated cells it does not cross."""
    shp = _Evaluator.level_shape(n, level)
    st = _strides(shp)
    ncell = np.array(shp) - 1
    vals = np.ones(shp, dtype=np.float32)
    exact = np.zeros(shp, dtype=bool)
    vf, ef = vals.reshape(-1), exact.reshape(-1)
    ev.level_queries += [0] * (ev.spec.levels - level) + [0]
    have = np.zeros(vals.size, dtype=bool)  # cells, by base node
    start = start[np.all((start >= 0) & (start < ncell), axis=1)]
    cand = _unique(start @ st, vals.size)
    coff = _CORNER_OFFS @ st  # (8,) the corners of a cell, flat
    nboff = (_OFFS - 1) @ st  # (27,)
    all_cells = []
    while len(cand):
        have[cand] = True
        corners = cand[:, None] + coff[None]
        _evaluate_missing(ev, vf, ef, corners.reshape(-1), shp, level)
        all_cells.append(cand)
        active = cand[_refine_rule(vf[corners], threshold)]
        coords = np.stack(np.unravel_index(active, shp), -1)
        inner = np.all((coords > 0) & (coords < ncell - 1), axis=1)  # all 26 neighbours inside
        nb = [(active[inner][:, None] + nboff[None]).reshape(-1)]
        edge = coords[~inner]
        if len(edge):
            e = (edge[:, None, :] + (_OFFS - 1)[None]).reshape(-1, 3)
            e = e[np.all((e >= 0) & (e < ncell), axis=1)]
            nb.append(e @ st)
        nb = _unique(np.concatenate(nb), vals.size)
        cand = nb[~have[nb]]
    ev.exact = exact
    flat = np.concatenate(all_cells) if all_cells else np.zeros(0, np.int64)
    return vals, np.stack(np.unravel_index(flat, shp), -1)


REUSE_MODES = ("track", "band")
"""How a frame may start from the previous one: :func:`track_surface`, or :func:`evaluate_band`
with ``start`` (``runtime.surface.SurfaceConfig.reuse_mode``)."""


def _corner_gradient(cv: np.ndarray) -> np.ndarray:
    """(K, 8) corner values of cells -> (K, 3) their gradient, per cell spacing (upper face minus lower
    face, averaged over each face's four corners)."""
    return np.stack([cv[:, _CORNER_UP[:, a]].mean(1) - cv[:, ~_CORNER_UP[:, a]].mean(1) for a in range(3)], 1)


_CORNER_UP = _CORNER_OFFS == 1
"""(8, 3): the corners on each axis' upper face."""


def track_surface(f: SdfFn, spec: GridSpec, seeds: np.ndarray, cfg: BandConfig = BandConfig(),
                  steps: int = 3, max_step: float = 4.0) -> BandGrid:
    """Temporal reuse by surface tracking at the finest level alone: the corners of ``seeds`` (K, 3)
    fine cells (where the previous frame's surface is predicted to be, a few per region) evaluated;
    a seed whose corners agree in sign steps toward the surface along the gradient its corners give
    (``steps`` times at most, ``max_step`` cells a step); the crossed cells found start the surface
    following of :func:`evaluate_band`, which closes every component a seed reached. No coarse level
    is evaluated, so a component no seed reaches is not found: the caller takes full passes
    (``runtime.surface.SurfaceExtractor`` does, periodically and when the seeds find too little)."""
    n = np.array(spec.shape)
    _check_whole(spec)
    ev = _Evaluator(f, spec, cfg)
    ev.level_queries = [0] * (spec.levels + 1)
    shp = tuple(int(k) for k in n)
    vals = np.ones(shp, dtype=np.float32)
    ev.exact = np.zeros(shp, dtype=bool)
    vf, ef = vals.reshape(-1), ev.exact.reshape(-1)
    st = _strides(shp)
    ncell = n - 1
    coff = _CORNER_OFFS @ st
    cells = np.asarray(seeds, dtype=np.int64).reshape(-1, 3)
    found = []
    for step in range(steps + 1):
        cells = cells[np.all((cells >= 0) & (cells < ncell), axis=1)]
        if not len(cells):
            break
        flat = _unique(cells @ st, vals.size)
        corners = flat[:, None] + coff[None]
        _evaluate_missing(ev, vf, ef, corners.reshape(-1), shp, 0)
        cv = vf[corners]
        hit = _mixed(cv)
        found.append(flat[hit])
        if step == steps:
            break
        c = cv[~hit].astype(np.float64)
        g = _corner_gradient(c)
        gg = (g * g).sum(1)
        ok = gg > 1e-20
        move = np.clip(-c.mean(1)[ok, None] * g[ok] / gg[ok, None], -max_step, max_step)
        base = np.stack(np.unravel_index(flat[~hit][ok], shp), -1)
        cells = np.floor(base + 0.5 + move).astype(np.int64)
    start = np.concatenate(found) if found else np.zeros(0, np.int64)
    values, exact, crossed = _track(ev, vals, np.stack(np.unravel_index(start, shp), -1))
    return BandGrid(values=values, exact=exact, crossed=crossed, spec=spec, queries=sum(ev.level_queries),
                    level_queries=ev.level_queries, reused=True)


def probe_surface(f: SdfFn, grid: BandGrid, rng: np.random.Generator, every: int = 16,
                  reach: tuple[float, float] = (1.5, 6.0), stretch: float = 1.5, near: float = 2.0,
                  min_probes: int = 256, chunk: int = 1 << 16) -> tuple[np.ndarray, int]:
    """Look for surface near ``grid``'s that ``grid`` does not hold (a part that appeared apart from
    the tracked surface): points ``reach`` cells (drawn evenly between the two) off random crossed
    cells, along their normals either way, one per ``every`` crossed cells (``min_probes`` at
    least), evaluated; a point where ``f`` is within ``near`` cells of zero, and no crossed cell lies
    within ``stretch`` x |f| (plus a cell) of it, has surface nearer than any the grid holds, if the
    field understates distances by at most ``stretch``. A learned field also dips towards zero where
    it makes no surface yet (the precursors of its floaters), which these points find too: the
    caller watches them. Returns the (M, 3) cells holding such points and the points evaluated."""
    crossed = grid.crossed
    k = len(crossed)
    if k == 0:
        return np.zeros((0, 3), np.int64), 0
    spec = grid.spec
    h = spec.spacing
    n = min(k, max(min_probes, k // max(every, 1)))
    pick = crossed[rng.integers(0, k, n)]
    v = grid.values
    cv = np.stack([v[pick[:, 0] + o[0], pick[:, 1] + o[1], pick[:, 2] + o[2]] for o in _CORNER_OFFS], 1)
    u = _corner_gradient(cv.astype(np.float64))
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    u *= np.where(rng.random(n) < 0.5, -1.0, 1.0)[:, None]  # outside and inside
    u += 0.3 * rng.normal(size=(n, 3))  # and a little aside
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    r = rng.uniform(reach[0], reach[1], n)
    p = spec.lo + (pick + 0.5) * h + u * (r * h)[:, None]
    inside = np.all((p >= spec.lo) & (p < spec.hi), axis=1)
    p, r = p[inside], r[inside]
    d = np.empty(len(p), dtype=np.float32)
    for i in range(0, len(p), chunk):
        d[i:i + chunk] = f(p[i:i + chunk])
    rad = stretch * np.abs(d.astype(np.float64)) / h + 1.0  # cells: where the field puts the surface
    cand = (np.abs(d) < near * h) & (rad < r)
    if not cand.any():
        return np.zeros((0, 3), np.int64), len(p)
    from scipy.spatial import cKDTree
    pc, rad = p[cand], rad[cand]
    dist, _ = cKDTree(crossed, balanced_tree=False, compact_nodes=False).query((pc - spec.lo) / h - 0.5)
    explained = dist <= rad  # a crossed cell (its index is its centre, in cells) is as near as the field says
    return np.floor((pc[~explained] - spec.lo) / h).astype(np.int64), len(p)


def box_cells(centres: np.ndarray, radius: int) -> np.ndarray:
    """(K, 3) cells -> the cells within about ``radius`` of them: a box of (2 radius)^3 cells around
    each block of ``radius`` cells that holds one (at least one cell of margin on every side)."""
    radius = max(int(radius), 1)
    b = _unique_rows(np.floor_divide(np.asarray(centres, dtype=np.int64), radius))
    ax = np.arange(-radius, radius)
    offs = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    return ((b * radius + radius // 2)[:, None, :] + offs[None]).reshape(-1, 3)


def _row_keys(c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, 3) integers (K > 0) -> one int64 key per row, ordered like the rows lexically, and the
    (lo, extent) that decode it."""
    lo = c.min(0)
    ext = c.max(0) - lo + 1
    return ((c[:, 0] - lo[0]) * ext[1] + (c[:, 1] - lo[1])) * ext[2] + (c[:, 2] - lo[2]), lo, ext


def _unique_rows(c: np.ndarray) -> np.ndarray:
    """Unique rows of (K, 3) integers, sorted; by their keys (np.unique(axis=0) sorts rows
    lexically in Python-level passes: 50 ms for 100k rows here)."""
    if not len(c):
        return c.reshape(0, 3)
    key, lo, ext = _row_keys(c)
    u = np.unique(key)
    out = np.empty((len(u), 3), dtype=c.dtype)
    out[:, 2] = u % ext[2]
    u = u // ext[2]
    out[:, 1] = u % ext[1]
    out[:, 0] = u // ext[1]
    return out + lo


def extend_surface(f: SdfFn, grid: BandGrid, cells: np.ndarray, cfg: BandConfig = BandConfig()) -> BandGrid:
    """``grid`` with the surface found in ``cells`` (K, 3 fine cells) added: their corners evaluated
    where they are not yet, and every crossing among them that ``grid`` does not hold followed until
    it closes (``grid``'s value arrays are updated in place)."""
    spec = grid.spec
    shp = tuple(int(k) for k in spec.shape)
    st = _strides(shp)
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
    cells = cells[np.all((cells >= 0) & (cells < np.array(shp) - 1), axis=1)]
    if not len(cells):
        return grid
    ev = _Evaluator(f, spec, cfg)
    ev.level_queries = [0] * (spec.levels + 1)
    ev.exact = grid.exact
    vf, ef = grid.values.reshape(-1), grid.exact.reshape(-1)
    size = grid.values.size
    known = grid.crossed @ st
    flat = _unique(cells @ st, size)
    flat = flat[~np.isin(flat, known, assume_unique=True)]
    corners = flat[:, None] + (_CORNER_OFFS @ st)[None]
    _evaluate_missing(ev, vf, ef, corners.reshape(-1), shp, 0)
    hit = flat[_mixed(vf[corners])]
    crossed = grid.crossed
    if len(hit):
        _, _, crossed = _track(ev, grid.values, np.stack(np.unravel_index(hit, shp), -1), known=known)
    spent = sum(ev.level_queries)
    lq = list(grid.level_queries) or [0]
    lq[-1] += spent  # the finest level
    return BandGrid(values=grid.values, exact=grid.exact, crossed=crossed, spec=spec,
                    queries=grid.queries + spent, level_queries=lq, reused=grid.reused)


def evaluate_mise(f: SdfFn, spec: GridSpec, chunk: int = 1 << 20) -> SparseGrid:
    """Multiresolution iso-surface extraction (MISE, Occupancy Networks; also NASA, LEAP, SNARF), a
    baseline: evaluate the coarsest lattice of ``spec``, then at every level refine only the cells
    whose corners differ in sign (no distance bound: thin parts between coarse nodes are lost) and
    evaluate their new nodes; nodes never refined keep trilinear values. ``mask`` marks the nodes of
    the finest refined cells for marching cubes."""
    run = _Runner(f, spec, chunk)
    vals = _coarsest(run)
    L, coarse_shape = spec.levels, np.array(vals.shape)
    evaluated = np.ones(coarse_shape, dtype=bool)
    cells = np.zeros(tuple(coarse_shape - 1), dtype=bool)
    for level in range(L, 0, -1):
        neg = vals <= 0
        lo_ = np.minimum.reduce([neg[a:a + neg.shape[0] - 1, b:b + neg.shape[1] - 1, c:c + neg.shape[2] - 1]
                                 for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        hi_ = np.maximum.reduce([neg[a:a + neg.shape[0] - 1, b:b + neg.shape[1] - 1, c:c + neg.shape[2] - 1]
                                 for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        cells = lo_ != hi_
        new_nodes = _dilate_cells_to_nodes(cells)
        vals = _upsample(vals)
        ev = np.zeros(vals.shape, dtype=bool)
        ev[::2, ::2, ::2] = evaluated
        todo = new_nodes & ~ev
        ii = np.argwhere(todo)
        if len(ii):
            vals[todo] = run(ii * 2 ** (level - 1))
        evaluated = ev | todo
    mask = _dilate_cells_to_nodes(cells) if L > 0 else np.ones(vals.shape, dtype=bool)
    return SparseGrid(values=vals.astype(np.float32), mask=mask, spec=spec, queries=run.queries)
