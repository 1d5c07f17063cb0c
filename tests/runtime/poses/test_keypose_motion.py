"""scripts/keypose_motion.py: a motion beyond the training poses, readable by every verb."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime.body import pose_body
from runtime.poses import open_motion

ROOT = Path(__file__).resolve().parents[3]


def test_keypose_motion_reads_back_standing_with_its_key_poses(tmp_path, default_body):
    out = tmp_path / "keys.npz"
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "keypose_motion.py"), "--out", str(out), "--steps", "4"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0, run.stderr
    seq = open_motion(out)
    assert len(seq.poses) == 5 * 4 + 1 and seq.fps == 30.0
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import keypose_motion
    finally:
        sys.path.pop(0)
    keys = keypose_motion.key_poses()
    for k in range(len(keys)):  # the key poses come back at every 4th frame, body standing (Y up)
        a = pose_body(default_body, seq.poses[4 * k], seq.trans[4 * k]).joints[0]
        b = pose_body(default_body, keys[k], np.zeros(3)).joints[0]
        np.testing.assert_allclose(a - a[0], b - b[0], atol=1e-5)
    j = pose_body(default_body, seq.poses[0], seq.trans[0]).joints[0]
    assert j[15, 1] - j[0, 1] > 0.4  # the head above the pelvis
    squat = pose_body(default_body, seq.poses[4], seq.trans[4]).joints[0]
    thigh = squat[4] - squat[1]  # left knee - left hip: near horizontal in the squat
    assert abs(thigh[1]) < 0.5 * np.linalg.norm(thigh)


@pytest.mark.parametrize("args,msg", [(["--steps", "0"], "--steps"), (["--fps", "inf"], "--fps"),
                                      (["--fps", "nan"], "--fps"), ([], "a folder")])
def test_keypose_motion_refuses_bad_arguments(tmp_path, args, msg):
    out = tmp_path if msg == "a folder" else tmp_path / "k"
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "keypose_motion.py"), "--out", str(out), *args],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 2 and msg in run.stderr
    assert not list(tmp_path.iterdir())


def test_keypose_motion_appends_npz_to_a_name_without_it(tmp_path):
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "keypose_motion.py"), "--out", str(tmp_path / "keys.v2")],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0, run.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["keys.v2.npz"]
