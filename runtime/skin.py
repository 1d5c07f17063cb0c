"""The nearest posed body vertex's skinning weights at posed points, for profiles whose graphs take
them: a model without f_w copies them (the paper's ablation (a)), a residual f_w refines them.

The profile holds the body's rest vertices and weights; each frame poses them by linear blend
skinning with the frame's bone transforms (the same ``runtime.body`` code training poses bodies
with; pose correctives are left out, which the default body has none of) and a k-d tree finds each
point's nearest vertex: pykdtree's, which on the band points of a frame of the walk is about 2x as
fast as scipy's cKDTree on one thread, with the same answers (``ngif bench field`` times both), or
scipy's where pykdtree is not installed.
"""
from __future__ import annotations

import os
import threading

import numpy as np

from runtime.body.lbs import skin_points
from runtime.profile import Profile, ProfileError


TREE_KINDS = ("auto", "pykdtree", "scipy")

ARM_JOINTS = tuple(range(16, 24))
"""SMPL's shoulders, elbows, wrists and hands. A point near an arm and the rest of the body at once
(a hand on a skirt, an arm against the side) belongs to either; see :meth:`FrameSkin.contact`."""


def arm_vertices(weights: np.ndarray) -> np.ndarray:
    """(V, 24) skinning weights -> (V,) bool: the vertices whose largest weight is an arm joint's."""
    return np.isin(np.asarray(weights).argmax(1), ARM_JOINTS)


def contact_vertices(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, 24) skinning weights -> the arm mask (V,) and the indices of the vertices off the arms,
    where points in contact find their second skinning; ValueError when every vertex is an arm's."""
    arm = arm_vertices(weights)
    others = np.flatnonzero(~arm)
    if not len(others):
        raise ValueError("every vertex belongs to an arm joint, so contact has no second skinning")
    return arm, others


_PYKDTREE = None
_PYKDTREE_LOCK = threading.Lock()


def _pykdtree():
    """pykdtree's KDTree class (None where it is not installed), its queries on one thread: the
    field's workers share the points out themselves, and pykdtree's own OpenMP threads beside them
    made a frame of the walk at 128 cells 1.5x slower here. Its bundled OpenMP reads
    OMP_NUM_THREADS once, when it loads; the variable is set for that moment only."""
    global _PYKDTREE
    with _PYKDTREE_LOCK:
        if _PYKDTREE is None:
            saved = os.environ.get("OMP_NUM_THREADS")
            os.environ["OMP_NUM_THREADS"] = "1"
            try:
                from pykdtree.kdtree import KDTree
                _PYKDTREE = KDTree
            except ImportError:
                _PYKDTREE = False
            finally:
                if saved is None:
                    os.environ.pop("OMP_NUM_THREADS", None)
                else:
                    os.environ["OMP_NUM_THREADS"] = saved
        return _PYKDTREE or None


def have_pykdtree() -> bool:
    return _pykdtree() is not None


def check_tree_kind(kind: str, field: str = "kind") -> None:
    """Refuse a tree kind not in :data:`TREE_KINDS`, naming the setting ``field``."""
    if kind not in TREE_KINDS:
        raise ValueError(f"{field}: expected one of {', '.join(TREE_KINDS)}, got {kind!r}")


def resolve_tree(kind: str) -> str:
    """The tree ``kind`` means: ``auto`` is pykdtree when installed, else scipy."""
    check_tree_kind(kind)
    return ("pykdtree" if have_pykdtree() else "scipy") if kind == "auto" else kind


class NearestVertex:
    """Exact nearest neighbours among fixed vertices (float64): training's sample cache finds its
    blend-weight targets with it, and the runtime the weights those profiles take.

    ``kind``: ``pykdtree`` (one thread a query call), ``scipy`` (cKDTree, ``workers`` threads) or
    ``auto`` (pykdtree when installed). Queries release the GIL, so threads may share one tree."""

    def __init__(self, vertices: np.ndarray, kind: str = "auto") -> None:
        check_tree_kind(kind)
        v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
        if not len(v) or not np.isfinite(v).all():
            raise ValueError(f"vertices: expected finite (V, 3) values with V >= 1, got {v.shape}"
                             + ("" if not len(v) else " with non-finite values"))
        self.vertices = v
        self.kind = resolve_tree(kind)
        if self.kind == "pykdtree":
            KDTree = _pykdtree()
            if KDTree is None:
                raise ValueError("kind: pykdtree is not installed (pip install pykdtree), use 'scipy' or 'auto'")
            self._tree = KDTree(v, leafsize=16)
        else:
            from scipy.spatial import cKDTree
            self._tree = cKDTree(v)

    def query(self, points: np.ndarray, workers: int = 1) -> np.ndarray:
        """(N, 3) points -> (N,) index of the nearest vertex (int64)."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(pts).all():
            bad = int(np.flatnonzero(~np.isfinite(pts).all(1))[0])
            raise ValueError(f"points: expected finite coordinates, got {pts[bad].tolist()} at row {bad}")
        if self.kind == "scipy":
            idx = self._tree.query(pts, workers=workers if len(pts) >= 2048 else 1)[1].astype(np.int64)
        else:
            idx = self._tree.query(pts, k=1)[1].astype(np.int64)
        lost = np.flatnonzero(idx >= len(self.vertices))  # "none found": squared distances past float64's range
        if len(lost):  # argmin |p - v|^2 = argmin |v|^2 - 2 p.v, which does not overflow
            v = self.vertices
            idx[lost] = np.argmin((v * v).sum(1)[None] - 2 * pts[lost] @ v.T, axis=1)
        return idx

    def within(self, points: np.ndarray, radius: float, workers: int = 1) -> np.ndarray:
        """(N, 3) finite points -> (N,) index of the nearest vertex, -1 where none lies within ``radius``."""
        return self.within_distance(points, radius, workers)[0]

    def within_distance(self, points: np.ndarray, radius: float, workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`within` and the distance to that vertex ((N,) float64, inf where none is within)."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if not len(pts):
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        if self.kind == "scipy":
            dist, idx = self._tree.query(pts, distance_upper_bound=float(radius),
                                         workers=workers if len(pts) >= 2048 else 1)
        else:
            dist, idx = self._tree.query(pts, k=1, distance_upper_bound=float(radius))
        idx = idx.astype(np.int64)
        lost = (idx < 0) | (idx >= len(self.vertices))
        idx[lost] = -1
        dist = np.where(lost, np.inf, np.asarray(dist, dtype=np.float64))
        return idx, dist


def contact_alternatives(points: np.ndarray, nearest: np.ndarray, arm: np.ndarray, others: "NearestVertex",
                         others_index: np.ndarray, radius: float, workers: int = 1, margin: float = 0.0,
                         vertices: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The second skinning of points in contact: of the points (N, 3) whose ``nearest`` (N,) body
    vertex is an ``arm`` (V,) vertex, those within ``radius`` of a vertex off the arms (``others``,
    a tree over those vertices, ``others_index`` their indices in the body). Returns their rows
    (K,) and that vertex (K,). Training and the runtime take both skinnings for these points and
    keep the smaller signed distance: the union of the arm and what it touches.

    ``margin`` (metres, ``model.contact_margin``; needs the posed body ``vertices`` (V, 3)): a point
    also counts whose vertex off the arms is at most ``margin`` farther than its nearest vertex, at
    any depth. Without it a point deep inside the chest whose nearest vertex is on the arm beside it
    and whose nearest torso vertex lies just beyond ``radius`` is skinned with the arm alone, lands
    outside the canonical body and reads outside: a seam of the field inside the subject, where the
    radius runs out (the bundled contact profile's, 10-11.5 cm inside the chest)."""
    rows = np.flatnonzero(arm[nearest])
    if not len(rows) or radius <= 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if not margin > 0:
        j = others.within(points[rows], radius, workers)
        keep = j >= 0
        return rows[keep], others_index[j[keep]]
    if vertices is None:
        raise ValueError("margin: needs the posed body vertices, to measure each point's nearest distance")
    near = np.linalg.norm(points[rows] - vertices[nearest[rows]], axis=1)
    allowed = np.maximum(radius, near + margin)
    j, dist = others.within_distance(points[rows], float(allowed.max()), workers)
    keep = (j >= 0) & (dist <= allowed)
    return rows[keep], others_index[j[keep]]


class FrameSkin:
    """One frame's posed body vertices; ``weights(points)`` -> (N, 24). The tree is built at the
    first call (under a lock, so threads may share one frame) and kept for the frame's later calls."""

    def __init__(self, profile: Profile, transforms: np.ndarray, betas: np.ndarray | None = None,
                 tree: str = "auto") -> None:
        profile.require_skin(needed=True)
        if betas is not None and profile.skin_shapedirs is None and not np.allclose(profile.full_betas(betas),
                                                                                     profile.betas):
            raise ProfileError(f"{profile.path}: body.npz: skin_shapedirs: missing, so its body vertices cannot "
                               "follow other betas than the profile's own")
        self.profile = profile
        self._transforms = np.asarray(transforms, dtype=np.float64).reshape(-1, 4, 4)
        self._betas = betas
        self._tree: NearestVertex | None = None
        self._others: tuple[NearestVertex, np.ndarray, np.ndarray] | None = None
        self._tree_kind = tree
        self._lock = threading.Lock()

    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) the posed body vertices."""
        rest = self.profile.skin_rest_vertices(self._betas).astype(np.float64)
        # numpy's own loop, not a BLAS product: this runs on a field worker's thread, and a threaded
        # BLAS's threads spin after the product against the other workers (see skin_points)
        return skin_points(rest[None], self.profile.skin_weights64, self._transforms[None], blas=False)[0]

    def _get_tree(self):
        with self._lock:
            if self._tree is None:
                self._tree = NearestVertex(self.vertices, self._tree_kind)
            return self._tree

    def _get_others(self) -> tuple[NearestVertex, np.ndarray, np.ndarray]:
        """(tree over the vertices off the arms, their body indices, the arm mask), built once a frame."""
        with self._lock:
            if self._others is None:
                try:
                    arm, index = contact_vertices(self.profile.skin_weights)
                except ValueError as e:
                    raise ProfileError(f"{self.profile.path}: body.npz: skin_weights: {e}") from None
                v = self._tree.vertices if self._tree is not None else self.vertices
                self._others = (NearestVertex(v[index], self._tree_kind), index, arm)
            return self._others

    def contact(self, points: np.ndarray, nearest: np.ndarray, radius: float, workers: int = 1,
                margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Points in contact (:func:`contact_alternatives`): their rows and second body vertex."""
        others, index, arm = self._get_others()
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        return contact_alternatives(pts, np.asarray(nearest), arm, others, index, radius, workers, margin,
                                    self._get_tree().vertices if margin > 0 else None)

    def nearest(self, points: np.ndarray, workers: int = 1) -> np.ndarray:
        """(N, 3) posed points -> (N,) index of the nearest posed body vertex (``workers`` threads)."""
        return self._get_tree().query(points, workers)

    def weights(self, points: np.ndarray, workers: int = 1) -> np.ndarray:
        """(N, 3) posed points -> (N, 24) the skinning weights of their nearest posed body vertex."""
        return self.profile.skin_weights[self.nearest(points, workers)]
