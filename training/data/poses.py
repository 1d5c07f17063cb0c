"""Training poses: the bundled walk, random poses within plausible joint limits, and smooth
interpolations between them, grouped into named sequences that are split into train and test
as whole sequences (never by frame)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from runtime.body.rotations import axis_angle_to_quaternion, euler_to_matrix, matrix_to_axis_angle, \
    quaternion_to_axis_angle
from runtime.poses.frame import PoseSequence, slerp
from runtime.skeleton import JOINT_NAMES, NUM_JOINTS

# Plausible local rotation ranges, degrees, as intrinsic XYZ Euler angles (SMPL joint frames:
# X to the body's left, Y up, Z forward in the rest pose). Loose on purpose: variety, not anatomy.
_SYM = {
    "hip": ((-90, 25), (-30, 30), (-25, 40)),
    "knee": ((0, 120), (-5, 5), (-5, 5)),
    "ankle": ((-30, 30), (-15, 15), (-15, 15)),
    "foot": ((-15, 15), (0, 0), (0, 0)),
    "collar": ((-10, 10), (-15, 15), (-15, 15)),
    "shoulder": ((-60, 60), (-50, 50), (-40, 80)),
    "elbow": ((0, 0), (0, 130), (0, 0)),
    "wrist": ((-40, 40), (-20, 20), (-50, 50)),
    "hand": ((-10, 10), (0, 0), (-10, 10)),
}
JOINT_LIMITS_DEG: dict[str, tuple[tuple[float, float], ...]] = {
    "pelvis": ((0, 0), (0, 0), (0, 0)),
    "spine1": ((-10, 35), (-15, 15), (-15, 15)),
    "spine2": ((-10, 25), (-15, 15), (-10, 10)),
    "spine3": ((-10, 20), (-15, 15), (-10, 10)),
    "neck": ((-20, 30), (-30, 30), (-15, 15)),
    "head": ((-20, 25), (-40, 40), (-15, 15)),
}
for _j, _lim in _SYM.items():
    JOINT_LIMITS_DEG[f"left_{_j}"] = _lim
    # The mirror image: X is shared, rotations about Y and Z change sign.
    JOINT_LIMITS_DEG[f"right_{_j}"] = (_lim[0], (-_lim[1][1], -_lim[1][0]), (-_lim[2][1], -_lim[2][0]))
# Arms rest along +-X: lowering the left arm is a negative rotation about Z, the right a positive one.
JOINT_LIMITS_DEG["left_shoulder"] = ((-60, 60), (-60, 40), (-85, 40))
JOINT_LIMITS_DEG["right_shoulder"] = ((-60, 60), (-40, 60), (-40, 85))
JOINT_LIMITS_DEG["left_elbow"] = ((0, 0), (-130, 0), (0, 0))
JOINT_LIMITS_DEG["right_elbow"] = ((0, 0), (0, 130), (0, 0))


DEFAULT_SPREAD = 0.6
"""How far random poses reach by default: this fraction of each joint's range (what the bundled
profiles were trained on)."""


def random_poses(n: int, rng: np.random.Generator, spread: float = DEFAULT_SPREAD) -> np.ndarray:
    """(n, 72) axis-angle poses within the joint limits shrunk toward the rest pose by ``spread``
    (1: the full ranges), a random heading each."""
    lim = np.array([JOINT_LIMITS_DEG[name] for name in JOINT_NAMES])  # (24, 3, 2)
    u = rng.uniform(size=(n, NUM_JOINTS, 3))
    eul = spread * (lim[..., 0] + u * (lim[..., 1] - lim[..., 0]))
    R = euler_to_matrix(eul, "XYZ")
    aa = matrix_to_axis_angle(R)
    aa[:, 0] = np.array([0.0, 1.0, 0.0]) * rng.uniform(-np.pi, np.pi, size=(n, 1))
    return aa.reshape(n, 72)


def interpolate_keyposes(keys: np.ndarray, steps: int) -> np.ndarray:
    """(K, 72) key poses -> ((K-1)*steps + 1, 72), slerp per joint between consecutive keys."""
    q = axis_angle_to_quaternion(keys.reshape(len(keys), NUM_JOINTS, 3))
    out = [keys[:1].reshape(1, NUM_JOINTS, 3)]
    a = (np.arange(1, steps + 1) / steps)[:, None, None]
    for k in range(len(keys) - 1):
        out.append(quaternion_to_axis_angle(slerp(q[k][None], q[k + 1][None], a)))
    return np.concatenate(out).reshape(-1, 72)


def random_sequence(name: str, rng: np.random.Generator, keys: int = 5, steps: int = 12,
                    spread: float = DEFAULT_SPREAD, fps: float = 30.0) -> PoseSequence:
    """A smooth motion through ``keys`` random poses (standing in place, pelvis at rest height)."""
    poses = interpolate_keyposes(random_poses(keys, rng, spread), steps)
    return PoseSequence(poses=poses, trans=np.zeros((len(poses), 3)), fps=fps, source=name,
                        meta={"sequence": name, "kind": "random", "keys": keys, "spread": spread})


@dataclass
class PoseCollection:
    """Named sequences; the unit of the train/test split."""

    sequences: dict[str, PoseSequence] = field(default_factory=dict)

    def add(self, name: str, seq: PoseSequence) -> None:
        if name in self.sequences:
            raise ValueError(f"sequence {name!r} added twice")
        self.sequences[name] = seq

    def split(self, test: list[str] | None = None, test_fraction: float = 0.2, seed: int = 0
              ) -> tuple[list[str], list[str]]:
        """(train names, test names): whole sequences; ``test`` names them, else a seeded draw."""
        names = sorted(self.sequences)
        if test is None:
            k = max(1, int(round(test_fraction * len(names)))) if len(names) > 1 else 0
            test = sorted(np.random.default_rng(seed).choice(names, size=k, replace=False).tolist())
        unknown = set(test) - set(names)
        if unknown:
            raise KeyError(f"unknown test sequences {sorted(unknown)}; have {names}")
        return [n for n in names if n not in test], sorted(test)


def default_collection(walk: PoseSequence | None = None, random_sequences: int = 4, seed: int = 0,
                       fps: float = 30.0, spread: float = DEFAULT_SPREAD) -> PoseCollection:
    """The bundled CMU walk plus ``random_sequences`` random sequences (joint limits shrunk by
    ``spread``, as :func:`random_poses`)."""
    rng = np.random.default_rng(seed)
    col = PoseCollection()
    if walk is not None:
        col.add("cmu_12_01_walk", walk)
    for i in range(random_sequences):
        name = f"random_{i:03d}"
        col.add(name, random_sequence(name, rng, spread=spread, fps=fps))
    return col
