"""Golden-image comparison with a tolerance; a failure writes the actual and diff images beside the golden."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def compare_to_golden(image: np.ndarray, golden: Path, max_mean_err: float = 2.0,
                      max_bad_fraction: float = 0.01, bad_threshold: int = 40) -> None:
    """Assert ``image`` (H, W, 3) uint8 matches the PNG ``golden`` within tolerance.

    Set NGIF_UPDATE_GOLDEN=1 to (re)write the golden file instead.
    """
    from PIL import Image
    if os.environ.get("NGIF_UPDATE_GOLDEN") == "1" or not golden.exists():
        if os.environ.get("NGIF_UPDATE_GOLDEN") != "1":
            raise AssertionError(f"no golden image {golden}; run with NGIF_UPDATE_GOLDEN=1 to create it")
        Image.fromarray(image).save(golden)
        return
    ref = np.asarray(Image.open(golden).convert("RGB"))
    assert ref.shape == image.shape, f"size {image.shape} != golden {ref.shape}"
    diff = np.abs(ref.astype(int) - image.astype(int)).max(axis=2)
    mean_err = float(diff.mean())
    bad = float((diff > bad_threshold).mean())
    if mean_err > max_mean_err or bad > max_bad_fraction:
        stem = golden.with_suffix("")
        Image.fromarray(image).save(f"{stem}_actual.png")
        Image.fromarray(np.clip(diff * 4, 0, 255).astype(np.uint8)).save(f"{stem}_diff.png")
        raise AssertionError(f"{golden.name}: mean error {mean_err:.2f} (max {max_mean_err}), "
                             f"{bad * 100:.2f}% pixels off (max {max_bad_fraction * 100}%); "
                             f"see {stem}_actual.png and {stem}_diff.png")
