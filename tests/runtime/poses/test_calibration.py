"""A motion file that opens with a calibration pose (the rig's T-pose for a frame, then a jump into the
motion) is found, and the players start after it; motions that start smoothly, or jump about all
the time, keep every frame."""
import numpy as np
import pytest

from runtime.poses import open_motion
from runtime.poses.frame import PoseSequence, calibration_frames, joint_steps_deg


def _motion(n=120, fps=30.0, seed=0, amp=0.3):
    """A smooth motion with the arms down (the shoulders 70 degrees from a T-pose), every joint
    swinging on its own sine, a few degrees a frame as a walk at 30 fps."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None] / fps
    phase, freq = rng.uniform(0, 2 * np.pi, 72), rng.uniform(0.3, 1.0, 72)
    base = np.zeros(72)
    base[16 * 3 + 2], base[17 * 3 + 2] = -1.2, 1.2
    return base + amp * np.sin(2 * np.pi * freq * t + phase) * rng.uniform(0.3, 1.0, 72)


def _seq(poses, fps=30.0):
    return PoseSequence(poses=poses, trans=np.zeros((len(poses), 3)), fps=fps, source="test.bvh")


def test_the_bundled_walk_opens_with_one_calibration_frame(walk_seq):
    assert calibration_frames(walk_seq) == 1
    steps = joint_steps_deg(walk_seq.poses[:3])
    assert steps[0] > 60 and steps[1] < 5  # the T-pose to the walk, then the walk's own pace


@pytest.mark.parametrize("held", [1, 2, 5])
def test_a_rest_pose_held_then_a_jump_is_counted(held):
    poses = np.concatenate([np.zeros((held, 72)), _motion()])
    assert calibration_frames(_seq(poses)) == held


def test_motions_without_a_calibration_pose_keep_every_frame():
    smooth = _motion()
    assert calibration_frames(_seq(smooth)) == 0
    # starting in the T-pose and moving out of it smoothly: the T-pose is part of the motion
    ramp = np.linspace(0, 1, 120)[:, None] * smooth[60]  # the arms come down over 4 s
    assert calibration_frames(_seq(np.concatenate([np.zeros((1, 72)), ramp]))) == 0
    # a pose every frame (random poses): its first jump is no larger than the others
    rng = np.random.default_rng(3)
    assert calibration_frames(_seq(rng.normal(scale=0.4, size=(60, 72)))) == 0
    # a pose held longer than a quarter of a second, then a jump: a held pose, not a calibration frame
    assert calibration_frames(_seq(np.concatenate([np.zeros((12, 72)), smooth]))) == 0
    # too short to tell, and a single frame
    assert calibration_frames(_seq(np.concatenate([np.zeros((1, 72)), smooth[:8]]))) == 0
    assert calibration_frames(_seq(np.zeros((1, 72)))) == 0


def test_the_root_turning_in_one_frame_counts_as_the_jump():
    poses = _motion(amp=0.05)
    poses[:1] = 0.0
    poses[1:, 1] += np.pi / 2  # the capture faces 90 degrees away from the calibration pose's heading
    assert calibration_frames(_seq(poses)) == 1


def test_record_plays_the_walk_from_the_frame_after_its_calibration_pose(tmp_path):
    from app.record import record
    frames = []
    kw = dict(out=None, mesh_dir=tmp_path / "m", seconds=0.25, fps=8.0, size=(64, 48), resolution=24,
              on_frame=lambda f: frames.append(f.motion_index))
    res = record(**kw)
    assert res["calibration_frames_skipped"] == 1 and frames == [1, 16]
    assert "from frame 1" in __import__("app.record", fromlist=["summary_text"]).summary_text(res)
    frames.clear()
    res = record(**{**kw, "mesh_dir": tmp_path / "k"}, keep_calibration=True)
    assert res["calibration_frames_skipped"] == 0 and frames == [0, 15]
    # looping: after the last frame the walk starts again at frame 1, never at the T-pose
    from app.record import motion_indices
    idx = motion_indices(200, 30.0, 120.0, 524, start=1)
    assert idx.min() == 1 and idx[0] == 1 and (np.diff(idx) < 0).any()
    frames.clear()
    record(**{**kw, "mesh_dir": tmp_path / "h"}, frame=0)  # a held frame is the file's own frame
    assert frames == [0, 0]


def test_the_players_skip_it_and_say_so(capsys):
    from app.verbs.motion import playable
    seq = open_motion("default")
    played = playable(seq, verb="ngif preview")
    assert played.num_frames == seq.num_frames - 1 and np.array_equal(played.poses[0], seq.poses[1])
    assert "skipping frame 0" in capsys.readouterr().err
    assert playable(seq, keep=True) is seq
    smooth = _seq(_motion())
    assert playable(smooth) is smooth and capsys.readouterr().err == ""


def test_send_and_preview_take_keep_calibration():
    from app.cli import build_parser
    parser = build_parser()
    for argv in (["send", "default", "--keep-calibration"], ["preview", "--keep-calibration"],
                 ["record", "--out", "x.mp4", "--keep-calibration"]):
        assert parser.parse_args(argv).keep_calibration
        assert not parser.parse_args(argv[:-1]).keep_calibration


def test_motion_inspect_names_the_calibration_pose(capsys):
    from app.cli import main
    assert main(["motion", "inspect", "default"]) == 0
    assert "calibration pose: frame 0 (the players start at frame 1" in capsys.readouterr().out


@pytest.mark.parametrize("frames", [12, 75, 121])
def test_a_clip_shorter_than_a_second_after_its_calibration_frame_is_still_told(walk_seq, frames):
    """The walk cut to 75 or 121 frames (120 fps: less than a second after frame 0) kept its T-pose
    frame, which then popped at every loop; the second after is what the clip has, 10 frames at least."""
    from dataclasses import replace
    short = replace(walk_seq, poses=walk_seq.poses[:frames], trans=walk_seq.trans[:frames])
    assert calibration_frames(short) == 1
    assert calibration_frames(replace(walk_seq, poses=walk_seq.poses[:11], trans=walk_seq.trans[:11])) == 0
    # the T-pose held for two frames: each frame's own window (the first fix judged only frame 0)
    held = np.concatenate([walk_seq.poses[:1], walk_seq.poses[:frames]])
    assert calibration_frames(replace(walk_seq, poses=held, trans=np.zeros((len(held), 3)))) == 2
