"""The nearest posed body vertex's skinning weights at posed points, for profiles whose graphs take
them: a model without f_w copies them (the paper's ablation (a)), a residual f_w refines them.

The profile holds the body's rest vertices and weights; each frame poses them by linear blend
skinning with the frame's bone transforms (the same ``runtime.body`` code training poses bodies
with; pose correctives are left out, which the default body has none of) and a k-d tree finds each
point's nearest vertex.
"""
from __future__ import annotations

import threading

import numpy as np

from runtime.body.lbs import skin_points
from runtime.profile import Profile, ProfileError


class FrameSkin:
    """One frame's posed body vertices; ``weights(points)`` -> (N, 24). The tree is built at the
    first call (under a lock, so threads may share one frame) and kept for the frame's later calls."""

    def __init__(self, profile: Profile, transforms: np.ndarray, betas: np.ndarray | None = None) -> None:
        profile.require_skin(needed=True)
        if betas is not None and profile.skin_shapedirs is None and not np.allclose(profile.full_betas(betas),
                                                                                     profile.betas):
            raise ProfileError(f"{profile.path}: body.npz: skin_shapedirs: missing, so its body vertices cannot "
                               "follow other betas than the profile's own")
        self.profile = profile
        self._transforms = np.asarray(transforms, dtype=np.float64).reshape(-1, 4, 4)
        self._betas = betas
        self._tree = None
        self._lock = threading.Lock()

    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) the posed body vertices."""
        rest = self.profile.skin_rest_vertices(self._betas).astype(np.float64)
        return skin_points(rest[None], self.profile.skin_weights, self._transforms[None])[0]

    def _get_tree(self):
        with self._lock:
            if self._tree is None:
                from scipy.spatial import cKDTree
                self._tree = cKDTree(self.vertices)
            return self._tree

    def nearest(self, points: np.ndarray, workers: int = 1) -> np.ndarray:
        """(N, 3) posed points -> (N,) index of the nearest posed body vertex (``workers`` threads)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return self._get_tree().query(pts, workers=workers if len(pts) >= 2048 else 1)[1]

    def weights(self, points: np.ndarray, workers: int = 1) -> np.ndarray:
        """(N, 3) posed points -> (N, 24) the skinning weights of their nearest posed body vertex."""
        return self.profile.skin_weights[self.nearest(points, workers)]
