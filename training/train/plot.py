"""The loss-curve picture written beside a profile: every loss term, smoothed, against the step,
the validation error on a second axis, and the stage boundaries, so a person sees training."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from training.train.config import TrainConfig
from training.train.loop import read_log

TERMS = ("sdf", "weights_body", "weights_points", "offset", "normal")


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    if len(y) < k or k < 2:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    s = (c[k:] - c[:-k]) / k
    return np.concatenate([y[: k - 1], s])


def plot_losses(log: Path, png: Path, cfg: TrainConfig, title: str = "") -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = read_log(log)
    fig, ax = plt.subplots(figsize=(10, 5.5), dpi=110)
    k = max(1, len(rows) // 200)
    for term in TERMS:
        pts = [(r["step"], r[term]) for r in rows if term in r]
        if pts:
            s, v = map(np.asarray, zip(*pts))
            ax.plot(s, _smooth(v, k), lw=1.2, label=term)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss terms (smoothed)")
    ax.grid(alpha=0.3, which="both")
    start, total = 0, max(sum(st.steps for st in cfg.stages), 1)
    for i, st in enumerate(cfg.stages):  # each stage named above the plot, centred on its span
        ax.axvline(start, color="0.6", lw=0.8, ls="--")
        high = i % 2 == 1 and st.steps < 0.15 * total  # short neighbours: stagger the names
        ax.text(start + st.steps / 2, 1.045 if high else 1.005, st.name, transform=ax.get_xaxis_transform(),
                ha="center", va="bottom", fontsize=8, color="0.35", clip_on=False)
        start += st.steps
    val = [(r["step"], r["val_near_mm"], r.get("val_surface_mm")) for r in rows if "val_near_mm" in r]
    if val:
        ax2 = ax.twinx()
        s, near, surf = zip(*val)
        ax2.plot(s, near, "k.-", lw=1, ms=3, label="validation |SDF error|, near (mm)")
        if all(v is not None for v in surf):
            ax2.plot(s, surf, "k.:", lw=1, ms=3, label="validation |SDF|, surface (mm)")
        ax2.set_ylabel("validation error, mm")
        ax2.set_yscale("log")
        ax2.legend(loc="upper center", fontsize=8)
    ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=10, pad=22)
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)
    return png
