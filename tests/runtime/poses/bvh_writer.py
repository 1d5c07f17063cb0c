"""BVH files written by the tests: skeletons in several naming conventions and rest poses,
with the default body's own proportions, and random motion."""
from __future__ import annotations

import numpy as np

from runtime.body import shape_body
from runtime.body.rotations import axis_angle_to_matrix
from runtime.poses.retarget_maps import CONVENTIONS
from runtime.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS

ROT_ORDERS = ("Zrotation Xrotation Yrotation", "Xrotation Yrotation Zrotation", "Yrotation Zrotation Xrotation")


def names_for(convention: str | dict[str, str], prefix: str = "") -> dict[str, str]:
    """SMPL joint -> BVH name in ``convention`` (first listed name wins); a dict is that map itself."""
    if isinstance(convention, dict):
        return {k: prefix + v for k, v in convention.items()}
    out: dict[str, str] = {}
    for bvh, smpl in CONVENTIONS[convention].items():
        out.setdefault(smpl, prefix + bvh)
    return out


def build_skeleton(body, convention: str | dict[str, str], prefix: str = "", a_pose: bool = False, units: float = 100.0,
                   extra: dict[str, str] | None = None):
    """Joints (name, parent index, offset) mirroring the body's rest joints.

    ``extra`` {SMPL joint: name} inserts an unmapped joint halfway between that joint and its
    parent (to exercise folding). ``a_pose`` turns the arms 45 degrees down in the rest pose.
    """
    _, J = shape_body(body, None)
    J = J[0] * units
    pos = J.copy()
    if a_pose:
        for side, sign in (("left", -1.0), ("right", 1.0)):
            sh = JOINT_INDEX[f"{side}_shoulder"]
            R = axis_angle_to_matrix(np.array([0, 0, sign * np.pi / 4]))
            for n in ("elbow", "wrist", "hand"):
                j = JOINT_INDEX[f"{side}_{n}"]
                pos[j] = J[sh] + R @ (J[j] - J[sh])
    names = names_for(convention, prefix)
    extra = extra or {}
    joints: list[tuple[str, int, np.ndarray]] = []
    index: dict[int, int] = {}
    anchor: dict[int, np.ndarray] = {}  # where the BVH joint standing for SMPL joint j sits
    for j, name in enumerate(JOINT_NAMES):
        p = PARENTS[j]
        if p < 0:
            joints.append((names[name], -1, pos[j] * 0))
            index[j], anchor[j] = 0, pos[j]
            continue
        if name not in names:  # the convention has no such joint: its children hang from the parent
            index[j], anchor[j] = index[p], anchor[p]
            continue
        parent_idx, parent_pos = index[p], anchor[p]
        if name in extra:
            mid = (pos[p] + pos[j]) / 2
            joints.append((extra[name], parent_idx, mid - pos[p]))
            parent_idx, parent_pos = len(joints) - 1, mid
        joints.append((names[name], parent_idx, pos[j] - parent_pos))
        index[j], anchor[j] = len(joints) - 1, pos[j]
    return joints, pos[0]


def random_motion(joints, rng, frames: int = 40, amp_deg: float = 35.0, root_height: float = 95.0):
    """Channel values (N, C) and channel lists: a 6-channel root, varied rotation orders, and one
    more 6-channel joint (zero translation) in the middle of the tree."""
    channels = []
    for k, (name, parent, _) in enumerate(joints):
        order = ROT_ORDERS[k % 3]
        if parent < 0:
            ch = "Xposition Yposition Zposition " + order
        elif k == len(joints) // 2:
            ch = "Xposition Yposition Zposition " + order
        else:
            ch = order
        channels.append(ch.split())
    N = frames
    data = []
    for k, ch in enumerate(channels):
        vals = np.zeros((N, len(ch)))
        for c, name in enumerate(ch):
            if name.endswith("rotation"):
                base = rng.uniform(-amp_deg, amp_deg)
                vals[:, c] = base + 10 * np.sin(np.linspace(0, 3, N) + k)
                if k == 0 and name.startswith("Y"):
                    vals[:, c] = rng.uniform(-180, 180) + np.linspace(0, 90, N)
            elif k == 0:
                vals[:, c] = {"X": np.linspace(0, 50, N), "Y": root_height + 2 * np.sin(np.linspace(0, 6, N)),
                              "Z": np.linspace(0, 120, N)}[name[0]]
        data.append(vals)
    return channels, np.concatenate(data, axis=1)


def write_bvh(path, joints, channels, frames, frame_time: float = 1 / 30, crlf: bool = False,
              tabs: bool = False, end_sites: bool = True, end_offsets: dict[str, tuple] | None = None) -> None:
    """``end_offsets`` {joint name: (x, y, z)}: that leaf's End Site offset (default 0 3 0)."""
    ind = "\t" if tabs else "  "
    children: dict[int, list[int]] = {}
    for k, (_, p, _) in enumerate(joints):
        children.setdefault(p, []).append(k)
    lines: list[str] = ["HIERARCHY"]

    def emit(k: int, depth: int) -> None:
        name, parent, off = joints[k]
        pad = ind * depth
        lines.append(f"{pad}{'ROOT' if parent < 0 else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(f"{pad}{ind}OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        lines.append(f"{pad}{ind}CHANNELS {len(channels[k])} {' '.join(channels[k])}")
        kids = children.get(k, [])
        for c in kids:
            emit(c, depth + 1)
        if not kids and end_sites:
            e = (end_offsets or {}).get(name, (0, 3.0, 0))
            lines.extend([f"{pad}{ind}End Site", pad + ind + "{", f"{pad}{ind}{ind}OFFSET {e[0]} {e[1]} {e[2]}",
                          pad + ind + "}"])
        lines.append(pad + "}")

    order: list[int] = []

    def visit(k: int) -> None:
        order.append(k)
        for c in children.get(k, []):
            visit(c)
    visit(0)
    emit(0, 0)
    # ``frames`` holds the channels in ``joints``' order; the file holds them in the hierarchy's
    start = np.cumsum([0] + [len(c) for c in channels])
    cols = np.concatenate([np.arange(start[k], start[k + 1]) for k in order]).astype(int)
    frames = np.asarray(frames)[:, cols]
    lines += ["MOTION", f"Frames: {len(frames)}", f"Frame Time: {frame_time:.7f}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in frames]
    text = ("\r\n" if crlf else "\n").join(lines) + "\n"
    with open(path, "w", newline="") as f:
        f.write(text)
