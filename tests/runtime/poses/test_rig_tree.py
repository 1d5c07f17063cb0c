"""Joint maps read from the skeleton's shape (runtime.poses.retarget_tree): rigs whose names say
nothing, are in another language or contradict the tree."""
from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from runtime.poses.bvh import load_bvh
from runtime.poses.frame import PoseSourceError, PoseSourceWarning
from runtime.poses.retarget import retarget_bvh
from runtime.poses.retarget_maps import detect_convention
from runtime.poses.retarget_tree import detect_joint_map, tree_map
from runtime.skeleton import JOINT_NAMES
from tests.runtime.poses.bvh_writer import build_skeleton, names_for, random_motion, write_bvh

WALK = Path(__file__).resolve().parents[3] / "runtime" / "assets" / "cmu_12_01_walk.bvh"
LIMBS = [f"{s}_{p}" for s in ("left", "right") for p in ("hip", "knee", "ankle", "foot", "collar", "shoulder",
                                                         "elbow", "wrist", "hand")]


def _renamed(tmp_path: Path, rename, name: str = "renamed.bvh") -> tuple[Path, list[str], list[str]]:
    """The bundled walk with joint k's name replaced by ``rename(k, names)``; (file, old names, new)."""
    text = WALK.read_text()
    old = re.findall(r"(?:ROOT|JOINT)\s+(\S+)", text)
    new = [rename(k, old) for k in range(len(old))]
    it = iter(new)
    path = tmp_path / name
    path.write_text(re.sub(r"((?:ROOT|JOINT)\s+)(\S+)", lambda m: m.group(1) + next(it), text))
    return path, old, new


_SWAP = {"Left": "Right", "Right": "Left", "LHip": "RHip", "RHip": "LHip", "LThumb": "RThumb", "RThumb": "LThumb"}


def _mirrored(k: int, names: list[str]) -> str:
    """The walk's joint ``k`` named for the other side (``LeftArm`` -> ``RightArm``, ``LHipJoint`` -> ``RHipJoint``)."""
    return re.sub("|".join(_SWAP), lambda m: _SWAP[m.group(0)], names[k])


def _by_index(joint_map: dict[str, str], names: list[str]) -> dict[str, int]:
    return {smpl: names.index(b) for b, smpl in joint_map.items()}


def test_the_walks_tree_reads_as_its_names_do():
    m = load_bvh(WALK)
    _, by_names = detect_convention(m.names, str(WALK), m.parents)
    t = tree_map(m)
    assert t is not None and t.sides_from == "toes" and t.sides_margin == 1.0
    assert t.joint_map == by_names


def test_a_rig_of_meaningless_names_moves_as_the_named_one(tmp_path, default_body):
    """The walk with every joint renamed ``bone07``: refused before (no joint maps to the pelvis);
    read from its shape, SMPL moves exactly as with the names."""
    path, old, new = _renamed(tmp_path, lambda k, names: f"bone{k:02d}")
    with pytest.warns(PoseSourceWarning, match="match no rig .* read from the skeleton's shape"):
        anon = retarget_bvh(load_bvh(path), default_body)
    named = retarget_bvh(load_bvh(WALK), default_body)
    assert anon.meta["convention"] == "tree"
    assert np.allclose(anon.poses, named.poses, atol=1e-9) and np.allclose(anon.trans, named.trans, atol=1e-9)


def test_names_a_converter_permuted_are_overruled_by_the_tree(tmp_path, default_body):
    """Each leg's and arm's names moved one joint down the chain (hip on the knee, knee on the
    ankle ...): the names say the knee hangs below the ankle, the tree what it is."""
    walk = load_bvh(WALK)
    shift = {}
    for side in ("Left", "Right"):
        for chain in ((f"{side}UpLeg", f"{side}Leg", f"{side}Foot", f"{side}ToeBase"),
                      (f"{side}Arm", f"{side}ForeArm", f"{side}Hand")):
            for a, b in zip(chain, chain[1:] + chain[:1]):
                shift[a] = b
    path, old, new = _renamed(tmp_path, lambda k, names: shift.get(names[k], names[k]))
    motion = load_bvh(path)
    with pytest.warns(PoseSourceWarning, match="contradict the skeleton's tree"):
        convention, jm = detect_joint_map(motion)
    assert convention == "tree"
    _, truth = detect_convention(walk.names, str(WALK), walk.parents)
    assert _by_index(jm, new) == _by_index(truth, old)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got, want = retarget_bvh(motion, default_body), retarget_bvh(walk, default_body)
    assert np.allclose(got.poses, want.poses, atol=1e-9)


@pytest.mark.parametrize("heading", [0.0, 90.0, 180.0, -135.0])
def test_smpl_shaped_rigs_of_unknown_names_map_joint_for_joint(tmp_path, rng, default_body, heading):
    """An SMPL-shaped rig in another language's names (Spanish), in random motion and any heading:
    every limb joint lands on its own SMPL joint, left on left."""
    spanish = {"pelvis": "Cadera", "spine1": "Columna1", "spine2": "Columna2", "spine3": "Pecho",
               "neck": "Cuello", "head": "Cabeza"}
    for side, s in (("left", "Izq"), ("right", "Der")):
        spanish.update({f"{side}_{p}": f"{s}{w}" for p, w in (
            ("hip", "Muslo"), ("knee", "Rodilla"), ("ankle", "Tobillo"), ("foot", "Pie"), ("collar", "Clavicula"),
            ("shoulder", "Hombro"), ("elbow", "Codo"), ("wrist", "Muneca"), ("hand", "Mano"))})
    joints, _ = build_skeleton(default_body, spanish)
    channels, frames = random_motion(joints, rng, frames=60, amp_deg=20.0)
    root_y = channels[0].index("Yrotation")
    frames[:, root_y] = heading
    path = tmp_path / "es.bvh"
    joints = write_bvh(path, joints, channels, frames)
    motion = load_bvh(path)
    with pytest.raises(PoseSourceError):
        detect_convention(motion.names, str(path), motion.parents)  # no table knows these names
    t = tree_map(motion)
    assert t is not None
    got = {smpl: b for b, smpl in t.joint_map.items()}
    assert {s: got.get(s) for s in LIMBS} == {s: spanish[s] for s in LIMBS}
    assert got["pelvis"] == "Cadera" and got["head"] == "Cabeza" and got["neck"] == "Cuello"


def _write_tree(path: Path, joints: list[tuple[str, int, tuple[float, float, float]]], frames: int = 20) -> Path:
    """A BVH of ``joints`` (name, parent, offset), every joint still but the root swaying."""
    lines = ["HIERARCHY"]
    kids: dict[int, list[int]] = {}
    for k, (_, p, _) in enumerate(joints):
        kids.setdefault(p, []).append(k)

    def emit(k: int, depth: int) -> None:
        name, parent, off = joints[k]
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if parent < 0 else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {off[0]} {off[1]} {off[2]}")
        lines.append(f"{pad}  CHANNELS {6 if parent < 0 else 3} "
                     + ("Xposition Yposition Zposition " if parent < 0 else "") + "Zrotation Xrotation Yrotation")
        for c in kids.get(k, []):
            emit(c, depth + 1)
        if not kids.get(k):
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 0 2", pad + "  }"])
        lines.append(pad + "}")
    emit(0, 0)
    channels = 6 + 3 * (len(joints) - 1)
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.0333333"]
    for f in range(frames):
        row = np.zeros(channels)
        row[1] = 50.0
        row[3] = 10 * np.sin(f / 3)
        lines.append(" ".join(f"{v:.4f}" for v in row))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_skeleton_that_is_no_humanoid_gets_no_map_and_says_why(tmp_path):
    """A spider (eight alike legs from one body) and a hand on its own: no map from the tree, and
    the error says the names found no pelvis and why the shape gave none."""
    spider = [("body", -1, (0, 0, 0))]
    for k in range(8):
        a = 2 * np.pi * k / 8
        spider.append((f"coxa{k}", 0, (10 * np.cos(a), 0, 10 * np.sin(a))))
        spider.append((f"femur{k}", len(spider) - 1, (10 * np.cos(a), 5, 10 * np.sin(a))))
        spider.append((f"tibia{k}", len(spider) - 1, (5 * np.cos(a), -20, 5 * np.sin(a))))
    hand = [("wrist", -1, (0, 0, 0))]
    for k in range(5):
        hand.append((f"meta{k}", 0, (k - 2, 0, 3)))
        for p in range(3):
            hand.append((f"phal{k}{p}", len(hand) - 1, (0, 0, 2)))
    for name, joints in (("spider", spider), ("hand", hand)):
        motion = load_bvh(_write_tree(tmp_path / f"{name}.bvh", joints))
        why: list[str] = []
        assert tree_map(motion, why) is None and why
        with pytest.raises(PoseSourceError, match="nor could the joints be read from the skeleton's shape"):
            detect_joint_map(motion)


def test_a_rig_the_names_map_in_full_is_not_read_from_its_tree(tmp_path, monkeypatch):
    """Names that map the whole body and agree with the tree are kept as they are, without the tree."""
    import runtime.poses.retarget_tree as rt
    monkeypatch.setattr(rt, "tree_map", lambda *a, **k: pytest.fail("the tree was read"))
    convention, jm = detect_joint_map(load_bvh(WALK))
    assert convention == "cmu_mb" and len(jm) >= rt.STRONG_NAMES


def test_arms_that_hang_from_a_joint_of_no_length_below_the_chest(tmp_path):
    """The arms hang from a helper joint on the chest's own point, the neck from the chest: the
    helper is the hub's joint the arms hang from, the neck's branch is still found (a KeyError
    before: the arms' joint was taken for the hub)."""
    joints = [("p", -1, (0, 100, 0)), ("s", 0, (0, 15, 0)), ("c", 1, (0, 15, 0)), ("x", 2, (0, 0, 0)),
              ("n", 2, (0, 12, 0)), ("h", 4, (0, 10, 0))]
    for side, sx in (("L", 1), ("R", -1)):
        at = len(joints)
        joints += [(f"{side}a", 3, (5 * sx, 5, 0)), (f"{side}b", at, (12 * sx, 0, 0)), (f"{side}c", at + 1, (28 * sx, 0, 0)),
                   (f"{side}d", at + 2, (25 * sx, 0, 0))]
        at = len(joints)
        joints += [(f"{side}h", 0, (10 * sx, -5, 0)), (f"{side}k", at, (0, -45, 0)), (f"{side}f", at + 1, (0, -45, 0)),
                   (f"{side}t", at + 2, (0, -5, 12))]
    t = tree_map(load_bvh(_write_tree(tmp_path / "x.bvh", joints)))
    assert t is not None
    got = {smpl: b for b, smpl in t.joint_map.items()}
    assert [got[k] for k in ("pelvis", "left_hip", "left_knee", "left_ankle", "right_hip", "left_collar",
                             "left_shoulder", "left_elbow", "left_wrist", "right_wrist", "neck", "head")] == \
        ["p", "Lh", "Lk", "Lf", "Rh", "La", "Lb", "Lc", "Ld", "Rd", "n", "h"]


def _below(joints, name: str, new: str):
    """``joints`` (name, parent, offset) with a joint ``new`` of no length inserted below ``name``
    (its children hang from ``new``)."""
    k = next(i for i, j in enumerate(joints) if j[0] == name)
    out = []
    for i, (n, p, o) in enumerate(joints):
        p = p + (p > k) if p >= 0 else p
        out.append((n, k + 1 if p == k and i != k else p, o))
    out.insert(k + 1, (new, k, np.zeros(3)))
    return out


def _spanish_rig(default_body):
    names = {s: f"hueso{k:02d}" for k, s in enumerate(JOINT_NAMES)}
    joints, _ = build_skeleton(default_body, names)
    return names, joints


def test_a_helper_of_no_length_on_the_knees_and_elbows_is_no_bend(tmp_path, rng, default_body):
    """A helper joint of no length below each knee and elbow (at its point): the limbs are still read
    (refused before: the helper bent as much as the knee it sits on, so no straight shin spanned it)."""
    names, joints = _spanish_rig(default_body)
    for side in ("left", "right"):
        for part in ("knee", "elbow"):
            joints = _below(joints, names[f"{side}_{part}"], f"ayuda_{side}_{part}")
    channels, frames = random_motion(joints, rng, frames=60, amp_deg=20.0)
    write_bvh(tmp_path / "h.bvh", joints, channels, frames)
    why: list[str] = []
    t = tree_map(load_bvh(tmp_path / "h.bvh"), why)
    assert t is not None, why
    got = {smpl: b for b, smpl in t.joint_map.items()}
    for side in ("left", "right"):
        for part in ("hip", "ankle", "shoulder", "wrist"):
            assert got[f"{side}_{part}"] == names[f"{side}_{part}"]
        for part in ("knee", "elbow"):  # the joint or its helper: one point, one turn
            assert got[f"{side}_{part}"] in (names[f"{side}_{part}"], f"ayuda_{side}_{part}")


def test_a_cape_from_the_chest_is_not_taken_for_the_head(tmp_path, rng, default_body):
    """A chain hanging down the back from the chest, longer than the neck and head: the head is the
    branch that rises above the chest (the cape was taken for the neck and head before)."""
    names, joints = _spanish_rig(default_body)
    chest = next(i for i, j in enumerate(joints) if j[0] == names["spine3"])
    for k in range(3):
        joints = joints + [(f"capa{k}", chest if k == 0 else len(joints) - 1, np.array([0.0, -25.0, -8.0]))]
    channels, frames = random_motion(joints, rng, frames=60, amp_deg=15.0)
    write_bvh(tmp_path / "c.bvh", joints, channels, frames)
    t = tree_map(load_bvh(tmp_path / "c.bvh"))
    got = {smpl: b for b, smpl in t.joint_map.items()}
    assert got["neck"] == names["neck"] and got["head"] == names["head"]
    assert not any(b.startswith("capa") for b in t.joint_map)


def test_a_quadruped_and_a_rig_rooted_at_its_chest_get_no_map(tmp_path):
    """Four legs (hind legs at the pelvis, front legs at the chest, all hanging across the spine) are
    no humanoid's; a humanoid rooted at its chest was read upside down, its arms for legs."""
    dog = [("pelvis", -1, (0, 60, 0)), ("spine", 0, (0, 0, 20)), ("chest", 1, (0, 0, 20)), ("neck", 2, (0, 8, 10)),
           ("head", 3, (0, 5, 10)), ("tail", 0, (0, 0, -15))]
    for side, sx in (("L", 1), ("R", -1)):
        for hub, name in ((0, "hind"), (2, "front")):
            at = len(dog)
            dog += [(f"{side}{name}1", hub, (8 * sx, -5, 0)), (f"{side}{name}2", at, (0, -25, 3)),
                    (f"{side}{name}3", at + 1, (0, -25, -3)), (f"{side}{name}4", at + 2, (0, -4, 6))]
    why: list[str] = []
    assert tree_map(load_bvh(_write_tree(tmp_path / "dog.bvh", dog)), why) is None and why
    walk = load_bvh(WALK)
    # the walk's tree re-rooted at Spine1: its spine runs down to the hips, which carry the legs
    names, parents = walk.names, list(walk.parents)
    rest = walk.rest_positions()
    order, seen = [], set()

    def visit(i):
        order.append(i)
        seen.add(i)
        for j in [c for c, p in enumerate(parents) if p == i] + ([parents[i]] if parents[i] >= 0 else []):
            if j not in seen:
                visit(j)
    visit(names.index("Spine1"))
    new_parent = {}
    for i in order:
        for j in [c for c, p in enumerate(parents) if p == i] + ([parents[i]] if parents[i] >= 0 else []):
            new_parent.setdefault(j, i)
    flipped = [(names[i], -1 if i == order[0] else order.index(new_parent[i]),
                tuple(rest[i] - rest[new_parent[i]]) if i != order[0] else (0.0, 100.0, 0.0)) for i in order]
    why = []
    assert tree_map(load_bvh(_write_tree(tmp_path / "up.bvh", [(f"b{k}", p, o) for k, (_, p, o) in enumerate(flipped)])),
                    why) is None and why


def test_names_whose_sides_are_the_mirror_of_the_skeleton_are_read_by_the_skeleton(tmp_path, default_body):
    """The walk with Left and Right swapped in every name (a file written in left-handed coordinates
    reads so): the names' map walked backwards with its knees bent back; their sides are taken from
    the skeleton, with a warning, and SMPL moves as with the true names."""
    path, old, new = _renamed(tmp_path, _mirrored)
    with pytest.warns(PoseSourceWarning, match="named left are on the skeleton's right"):
        got = retarget_bvh(load_bvh(path), default_body)
    assert got.meta["convention"] == "cmu_mb mirrored"
    assert _by_index(got.meta["joint_map"], new) == _by_index(retarget_bvh(load_bvh(WALK), default_body).meta["joint_map"], old)
    assert np.allclose(got.poses, retarget_bvh(load_bvh(WALK), default_body).poses, atol=1e-9)


@pytest.mark.parametrize("end", [(0, -21, -1.5), (0, -8, -5), (0, -8, 0), (0, -8, 14)])
def test_a_toeless_rigs_foot_end_site_down_its_shin_does_not_overrule_the_names(tmp_path, default_body, end):
    """A rig whose feet are leaves (Perception Neuron, Kinect, video2bvh): a foot End Site pointing down
    the shin and a little back (a nub, or a heel) lay across the body's up once the knees bent, and
    read as toes pointing backwards: the names' sides were overruled as mirrored and the whole motion
    played as its mirror, turned 180 degrees. Only a foot that leaves the shin by 45 degrees or more
    is a foot; a forward one still is."""
    from runtime.skeleton import JOINT_INDEX
    names = {k: v for k, v in names_for("mixamo").items() if k not in ("left_foot", "right_foot")}
    joints, _ = build_skeleton(default_body, names)
    channels = [["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"] if k == 0 else
                ["Zrotation", "Xrotation", "Yrotation"] for k in range(len(joints))]
    N = 40
    frames = np.zeros((N, sum(len(c) for c in channels)))
    start = np.cumsum([0] + [len(c) for c in channels])
    frames[:, 1] = 95.0
    frames[:, 2] = np.linspace(0, 100, N)  # walking forward along +Z, the way the rig faces
    at = {b: k for k, (b, _, _) in enumerate(joints)}
    bend = 90 * np.sin(np.linspace(0, np.pi, N)) ** 2  # knees from straight to 90 degrees and back
    for side, phase in (("Left", 0.0), ("Right", 0.5)):
        frames[:, start[at[f"{side}Leg"]] + 1] = np.roll(bend, int(phase * N))  # about X: the shin swings back
        frames[:, start[at[f"{side}UpLeg"]] + 1] = -0.4 * np.roll(bend, int(phase * N))  # the thigh forward
    path = tmp_path / "toeless.bvh"
    write_bvh(path, joints, channels, frames, end_offsets={"LeftFoot": end, "RightFoot": end})
    with warnings.catch_warnings():
        warnings.simplefilter("error", PoseSourceWarning)  # no "mirrored" warning
        convention, jmap = detect_joint_map(load_bvh(path))
    assert convention == "mixamo" and jmap["LeftUpLeg"] == "left_hip" and jmap["LeftArm"] == "left_shoulder"
    seq = retarget_bvh(load_bvh(path), default_body)
    # the knees bend back (the left one first), as the file's knees do
    lk = seq.poses[:, 3 * JOINT_INDEX["left_knee"]]
    assert lk.max() > 1.2 and np.argmax(lk) < N // 2 + 2


def test_names_that_map_a_few_joints_keep_them_and_the_tree_fills_in(tmp_path, rng, default_body):
    """Mixamo names on the torso and arms, unknown ones on the legs, and a ponytail below the head:
    the tree reads the legs, the names keep the head (the tree alone took the ponytail's first
    joint, the whole map replaced the names' before)."""
    from tests.runtime.poses.bvh_writer import names_for
    mixamo = names_for("mixamo")
    names = {s: (mixamo[s] if not s.endswith(("hip", "knee", "ankle", "foot")) else f"pierna{k:02d}")
             for k, s in enumerate(JOINT_NAMES) if s in mixamo}
    joints, _ = build_skeleton(default_body, names)
    head = next(i for i, j in enumerate(joints) if j[0] == names["head"])
    for k in range(4):
        joints = joints + [(f"pelo{k}", head if k == 0 else len(joints) - 1,
                            np.array([0.0, 6.0, -4.0]) if k == 0 else np.array([0.0, -6.0, -1.0]))]
    channels, frames = random_motion(joints, rng, frames=60, amp_deg=15.0)
    write_bvh(tmp_path / "p.bvh", joints, channels, frames)
    motion = load_bvh(tmp_path / "p.bvh")
    with pytest.warns(PoseSourceWarning, match="the rest were read from the skeleton's shape"):
        convention, jm = detect_joint_map(motion)
    got = {smpl: b for b, smpl in jm.items()}
    assert convention.endswith(" + tree") and got["head"] == names["head"] and got["neck"] == names["neck"]
    assert [got[f"{s}_{p}"] for s in ("left", "right") for p in ("hip", "knee", "ankle")] == \
        [names[f"{s}_{p}"] for s in ("left", "right") for p in ("hip", "knee", "ankle")]


def test_a_joint_map_file_is_laid_over_the_map_inspect_shows(tmp_path, default_body):
    """``--joint-map`` patches the map detection chose: over the skeleton's shape (a file naming only
    the root of an unnamed rig failed: the names' map under it was empty) and over mirrored names
    (a file naming only the pelvis brought the mirrored sides back)."""
    import json

    from runtime.poses.retarget import retarget_with_map_file
    anon, old, new = _renamed(tmp_path, lambda k, names: f"bone{k:02d}", name="anon.bvh")
    root = tmp_path / "root.json"
    root.write_text(json.dumps({"bone00": "pelvis"}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = retarget_with_map_file(load_bvh(anon), default_body, root)
        walk = retarget_bvh(load_bvh(WALK), default_body)
    assert seq.meta["convention"] == "tree + joint-map file" and np.allclose(seq.poses, walk.poses, atol=1e-9)
    mirror, _, _ = _renamed(tmp_path, _mirrored, name="mirror.bvh")
    root.write_text(json.dumps({"Hips": "pelvis"}))
    with pytest.warns(PoseSourceWarning, match="named left are on the skeleton's right"):
        seq = retarget_with_map_file(load_bvh(mirror), default_body, root)
    assert seq.meta["joint_map"]["RightUpLeg"] == "left_hip" and np.allclose(seq.poses, walk.poses, atol=1e-9)


def test_motion_inspect_says_where_the_map_came_from(tmp_path, capsys):
    from app.cli import main
    anon, _, _ = _renamed(tmp_path, lambda k, names: f"bone{k:02d}", name="anon.bvh")
    mirror, _, _ = _renamed(tmp_path, _mirrored, name="mirror.bvh")
    said = {}
    for name, path in (("anon", anon), ("mirror", mirror), ("walk", WALK)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert main(["motion", "inspect", str(path)]) == 0
        said[name] = next(line for line in capsys.readouterr().out.splitlines() if "convention:" in line).strip()
    assert said == {"anon": "convention: tree (read from the skeleton's shape)",
                    "mirror": "convention: cmu_mb mirrored (joint names, left and right from the skeleton)",
                    "walk": "convention: cmu_mb (detected from joint names)"}


_ES = {"pelvis": "Cadera", "spine1": "Torso1", "spine2": "Torso2", "spine3": "Pecho", "neck": "Cuello",
       "head": "Cabeza", **{f"{s}_{p}": f"{n}{side}" for s, side in (("left", "Izq"), ("right", "Der"))
                           for p, n in (("collar", "Clav"), ("shoulder", "Brazo"), ("elbow", "Antebrazo"),
                                        ("wrist", "Mano"), ("hand", "Palma"), ("hip", "Muslo"),
                                        ("knee", "Pierna"), ("ankle", "Pie"), ("foot", "Dedo"))}}


def test_spine_joints_the_names_half_guess_are_read_from_the_tree(tmp_path, rng, default_body):
    """A new user's rig named in Spanish: the names read Torso1 and Torso2 as spine1 and spine3, and
    the tree's reading of the rest kept them, so spine2 went missing and Pecho (the chest) was folded
    into its parent. The same rig with names no rule knows was read right from its tree alone; so is
    this one now, and it moves as that one does."""
    joints, _ = build_skeleton(default_body, dict(_ES))
    channels, frames = random_motion(joints, rng, frames=30, amp_deg=20.0)
    write_bvh(tmp_path / "es.bvh", joints, channels, frames)
    anon = {v: f"hueso{k:02d}" for k, v in enumerate(_ES.values())}
    write_bvh(tmp_path / "anon.bvh", [(anon[n], p, o) for n, p, o in joints], channels, frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PoseSourceWarning)
        convention, jmap = detect_joint_map(load_bvh(tmp_path / "es.bvh"))
        es = retarget_bvh(load_bvh(tmp_path / "es.bvh"), default_body)
        plain = retarget_bvh(load_bvh(tmp_path / "anon.bvh"), default_body)
    assert "tree" in convention
    assert {jmap[b]: b for b in ("Torso1", "Torso2", "Pecho")} == {"spine1": "Torso1", "spine2": "Torso2",
                                                                     "spine3": "Pecho"}, jmap
    assert np.allclose(es.poses, plain.poses, atol=1e-9) and np.allclose(es.trans, plain.trans, atol=1e-9)
