"""Bundled motion data."""
from pathlib import Path

ASSETS = Path(__file__).resolve().parent.parent / "assets"
DEFAULT_MOTION_PATH = ASSETS / "cmu_12_01_walk.bvh"
"""CMU subject 12, trial 1 (walk), MotionBuilder-friendly BVH; see cmu_12_01_walk.SOURCE.txt."""
