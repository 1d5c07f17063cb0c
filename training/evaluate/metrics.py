"""Surface metrics of the evaluation protocol (shared/DESIGN.md), for one frame.

Point2Surface: mean distance (mm) from points uniform on the ground-truth surface to the
predicted mesh, point-to-triangle. Chamfer: the mean of that and the reverse. F-score at tau:
harmonic mean of precision (predicted samples within tau of the truth) and recall (the reverse).
IoU: occupancy of points uniform in the ground truth's padded box, and of points near its
surface; the truth by generalized winding number, the prediction by its SDF < 0.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from training.data.sampling import in_spatial_order, sample_surface


@dataclass(frozen=True)
class MetricsConfig:
    """Sample counts and thresholds."""

    surface_samples: int = 100_000
    """Points on each surface for Point2Surface, Chamfer and F-score."""
    iou_samples: int = 100_000
    """Points for each IoU (uniform, near-surface)."""
    near_sigma: float = 0.01
    """Spread of the near-surface IoU points around the truth's surface, metres."""
    box_padding: float = 0.1
    """The uniform IoU box is the truth's box grown by this fraction of its extent on every side."""
    fscore_tau: float = 0.01
    """F-score threshold, metres."""
    normal_samples: int = 10_000
    """Ground-truth surface points where the predicted normals (f_norm) are compared with the truth's."""
    body_bands: tuple[float, ...] = (0.01, 0.025)
    """Metres, increasing: Point2Surface is also given split by how far each truth point lies from
    the posed body (0 to the first edge, between edges, past the last), with each band's share of
    the truth's area: where the clothes follow the body and where they leave it (a skirt, an open
    jacket), which the nearest body vertex's weights do not describe. Empty: no split."""
    seed: int = 0


def point_to_mesh(points: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(N,) distance of each point to the triangle mesh (exact, point-to-triangle)."""
    import igl
    v, f = np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int64)
    d2 = in_spatial_order(lambda p: igl.point_mesh_squared_distance(p, v, f)[0], points)
    return np.sqrt(np.maximum(d2, 0.0))


def inside(points: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(N,) bool: inside the mesh by fast generalized winding number (robust to small holes)."""
    import igl
    v, f = np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int64)
    return in_spatial_order(lambda p: igl.fast_winding_number(v, f, p), points) > 0.5


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def body_band_keys(bands: tuple[float, ...]) -> list[tuple[float, float, str]]:
    """(low, high, name) of each band of :attr:`MetricsConfig.body_bands`, metres; the names are the
    JSON keys' middles, ``0_10mm``, ``10_25mm``, ``25mm_up``."""
    edges = [0.0, *bands]
    if not np.all(np.isfinite(edges)) or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"body_bands: expected increasing positive finite edges, got {list(bands)}")
    mm = [f"{1000 * e:g}".replace(".", "p") for e in edges]
    out = [(lo, hi, f"{a}_{b}mm") for lo, hi, a, b in zip(edges, edges[1:], mm, mm[1:])]
    return out + [(edges[-1], np.inf, f"{mm[-1]}mm_up")] if bands else []


def frame_metrics(gt_v: np.ndarray, gt_f: np.ndarray, pred_v: np.ndarray, pred_f: np.ndarray,
                  sdf: Callable[[np.ndarray], np.ndarray], cfg: MetricsConfig = MetricsConfig(),
                  normals: Callable[[np.ndarray], np.ndarray] | None = None, frame: int = 0,
                  body: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, float]:
    """Every metric of one frame; distances in mm. ``sdf`` is the predicted field (posed points -> (N,)).
    ``body``: the posed body's (vertices, faces), for Point2Surface by band of distance from it
    (``p2s_body_<band>_mm`` and ``share_body_<band>``; a band the truth has no point in is left out)."""
    rng = np.random.default_rng([cfg.seed, frame])
    out: dict[str, float] = {}
    gt_pts, gt_face, gt_bary = sample_surface(gt_v, gt_f, cfg.surface_samples, rng)
    if len(pred_f) == 0:
        return {"p2s_mm": float("inf"), "s2p_mm": float("inf"), "chamfer_mm": float("inf"), "fscore": 0.0,
                "iou": 0.0, "iou_near": 0.0, "empty_prediction": 1.0}
    pred_pts, _, _ = sample_surface(pred_v, pred_f, cfg.surface_samples, rng)
    d_gt = point_to_mesh(gt_pts, pred_v, pred_f)
    d_pred = point_to_mesh(pred_pts, gt_v, gt_f)
    out["p2s_mm"] = 1000 * float(d_gt.mean())
    out["s2p_mm"] = 1000 * float(d_pred.mean())
    out["chamfer_mm"] = 0.5 * (out["p2s_mm"] + out["s2p_mm"])
    out["p2s_p95_mm"] = 1000 * float(np.percentile(d_gt, 95))
    recall = float(np.mean(d_gt < cfg.fscore_tau))
    precision = float(np.mean(d_pred < cfg.fscore_tau))
    out["fscore"] = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    out["precision"], out["recall"] = precision, recall
    if body is not None and cfg.body_bands:
        d_body = point_to_mesh(gt_pts, *body)
        for lo, hi, name in body_band_keys(cfg.body_bands):
            m = (d_body >= lo) & (d_body < hi)
            if m.any():
                out[f"p2s_body_{name}_mm"] = 1000 * float(d_gt[m].mean())
                out[f"share_body_{name}"] = float(m.mean())

    lo, hi = gt_v.min(0), gt_v.max(0)
    pad = cfg.box_padding * (hi - lo)
    uni = rng.uniform(lo - pad, hi + pad, size=(cfg.iou_samples, 3))
    near_base, _, _ = sample_surface(gt_v, gt_f, cfg.iou_samples, rng)
    near = near_base + rng.normal(scale=cfg.near_sigma, size=near_base.shape)
    for key, pts in (("iou", uni), ("iou_near", near)):
        out[key] = iou(inside(pts, gt_v, gt_f), sdf(pts) < 0)

    if normals is not None and cfg.normal_samples:
        from runtime.mesh import vertex_normals
        k = cfg.normal_samples
        vn = vertex_normals(gt_v, gt_f)
        n_gt = np.einsum("nk,nkc->nc", gt_bary[:k], vn[gt_f[gt_face[:k]]])
        n_gt /= np.maximum(np.linalg.norm(n_gt, axis=1, keepdims=True), 1e-12)
        n_pred = normals(gt_pts[:k])
        cos = np.clip(np.sum(n_gt * n_pred, axis=1), -1, 1)
        out["normal_error_deg"] = float(np.degrees(np.arccos(cos)).mean())
    return out
