"""Bundled motion data."""
from runtime import ASSETS

DEFAULT_MOTION_PATH = ASSETS / "cmu_12_01_walk.bvh"
"""CMU subject 12, trial 1 (walk), MotionBuilder-friendly BVH; see cmu_12_01_walk.SOURCE.txt."""
