"""Bundled motion data (named in ``runtime.bundled.MOTIONS``)."""
from runtime.bundled import MOTIONS

DEFAULT_MOTION_PATH = MOTIONS["default"]
"""CMU subject 12, trial 1 (walk), MotionBuilder-friendly BVH; see cmu_12_01_walk.SOURCE.txt."""
