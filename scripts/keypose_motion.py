"""Write a motion unlike the training poses, for held-out evaluation beyond the random sequences.

Key poses held between interpolated transitions (slerp per joint): a deep squat with the arms
forward, a high front kick with the arms raised, a wide stance with the elbows bent, a twist with
a step, and back to the rest pose. Several of them (hip flexion of 80-85 degrees, knees at 105)
lie beyond the random training poses, which stay within 60 % of the joint limits of
``training.data.poses``. The file is in AMASS's layout (``runtime.poses.amass.save_amass``: poses, trans, gender,
mocap_framerate; Z up, the body standing), so ``ngif synth --motion`` and every other verb read it:

    .venv/bin/python scripts/keypose_motion.py --out data/keyposes.npz
    .venv/bin/ngif synth --subject default --motion data/keyposes.npz --every 5 --out data/test-keyposes
    .venv/bin/ngif eval --profile default --data data/test-keyposes
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np


def key_pose(**degrees: tuple[float, float, float]) -> np.ndarray:
    """(72,) axis-angle pose from intrinsic XYZ Euler angles (degrees) per named SMPL joint."""
    from runtime.skeleton import JOINT_NAMES
    from training.data.poses import euler_to_matrix, matrix_to_axis_angle
    e = np.zeros((len(JOINT_NAMES), 3))
    for name, v in degrees.items():
        e[JOINT_NAMES.index(name)] = v
    return matrix_to_axis_angle(euler_to_matrix(e, "XYZ")).reshape(-1)


def key_poses() -> np.ndarray:
    return np.stack([
        key_pose(),
        key_pose(left_hip=(-80, 0, 5), right_hip=(-80, 0, -5), left_knee=(105, 0, 0), right_knee=(105, 0, 0),
                 left_ankle=(20, 0, 0), right_ankle=(20, 0, 0), spine1=(25, 0, 0),
                 left_shoulder=(0, -40, -30), right_shoulder=(0, 40, 30)),  # deep squat, arms forward
        key_pose(left_hip=(-85, 0, 0), left_knee=(10, 0, 0), right_knee=(10, 0, 0),
                 left_shoulder=(0, 0, 35), right_shoulder=(0, 0, -35), spine1=(-5, 0, 0)),  # high kick
        key_pose(left_hip=(-10, 0, 38), right_hip=(-10, 0, -38), left_knee=(35, 0, 0), right_knee=(35, 0, 0),
                 left_elbow=(0, -110, 0), right_elbow=(0, 110, 0)),  # wide stance, elbows bent
        key_pose(spine1=(0, 15, 0), spine2=(0, 15, 0), spine3=(0, 15, 0), left_shoulder=(50, 0, -60),
                 right_shoulder=(-50, 0, 60), left_hip=(-45, 0, 0), right_hip=(20, 0, 0),
                 left_knee=(60, 0, 0)),  # twist and step
        key_pose(),
    ])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[-1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="the .npz to write")
    ap.add_argument("--steps", type=int, default=10, help="frames from one key pose to the next (default: %(default)s)")
    ap.add_argument("--fps", type=float, default=30.0, help="frame rate written in the file (default: %(default)s)")
    args = ap.parse_args(argv)
    if args.steps < 1 or not (math.isfinite(args.fps) and args.fps > 0):
        ap.error("--steps must be at least 1 and --fps a finite number above 0")
    if args.out.is_dir():
        ap.error(f"--out {args.out}: a folder; give the file to write (e.g. {args.out / 'keyposes.npz'})")
    from runtime.poses.amass import save_amass
    from runtime.poses.frame import PoseSequence
    from training.data.poses import interpolate_keyposes
    poses = interpolate_keyposes(key_poses(), args.steps)
    n = len(poses)
    out = args.out if args.out.suffix == ".npz" else args.out.with_name(args.out.name + ".npz")
    out.parent.mkdir(parents=True, exist_ok=True)
    # Y up as SMPL's rest pose stands; save_amass turns it to AMASS's Z up (root and translation)
    save_amass(PoseSequence(poses=poses, trans=np.zeros((n, 3)), fps=args.fps, source="keyposes"), out)
    print(f"{out}: {n} frames at {args.fps:g} fps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
