"""Joint names of rigs the tables name: 3ds Max Biped's Bip001, CMU's own ASF names, VRoid/VRM
and Kinect. Each rig is written with the default body's proportions, read back, and its joint
map checked name by name against where the joints sit."""
import numpy as np
import pytest

from runtime.poses.bvh import load_bvh
from runtime.poses.retarget import direction_errors, retarget_bvh
from runtime.poses.retarget_maps import detect_convention
from runtime.skeleton import JOINT_NAMES
from tests.runtime.poses.bvh_writer import build_skeleton, random_motion, write_bvh

_SIDES = (("left", "L", "l", "Left"), ("right", "R", "r", "Right"))


def _sided(parts: dict[str, str]) -> dict[str, str]:
    """{"hip": "{C} Thigh"} -> {"left_hip": "L Thigh", "right_hip": "R Thigh"}."""
    return {f"{s}_{part}": fmt.format(C=C, c=c, S=S) for s, C, c, S in _SIDES for part, fmt in parts.items()}


def _biped(pre: str, sep: str) -> dict[str, str]:
    trunk = {"pelvis": "Pelvis", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2", "neck": "Neck", "head": "Head"}
    limbs = _sided({"hip": "{C} Thigh", "knee": "{C} Calf", "ankle": "{C} Foot", "foot": "{C} Toe0",
                    "collar": "{C} Clavicle", "shoulder": "{C} UpperArm", "elbow": "{C} Forearm", "wrist": "{C} Hand",
                    "hand": "{C} Finger2"})
    return {k: f"{pre} {v}".replace(" ", sep) for k, v in {**trunk, **limbs}.items()}


# CMU's ASF bones as amc2bvh-style converters name the BVH joints: a joint sits where its bone
# starts, so lfemur stands on the hip and ltibia on the knee (lhipjoint, the bone from the root
# to the hip, folds into the pelvis; upperneck into the neck; lhand and lthumb into the wrist).
CMU_ASF = {"pelvis": "root", "spine1": "lowerback", "spine2": "upperback", "spine3": "thorax", "neck": "lowerneck",
           "head": "head", **_sided({"hip": "{c}femur", "knee": "{c}tibia", "ankle": "{c}foot", "foot": "{c}toes",
                                     "collar": "{c}clavicle", "shoulder": "{c}humerus", "elbow": "{c}radius",
                                     "wrist": "{c}wrist", "hand": "{c}fingers"})}
CMU_ASF_EXTRA = {"left_hip": "lhipjoint", "right_hip": "rhipjoint", "head": "upperneck",
                 "left_hand": "lhand", "right_hand": "rhand"}

VRM_JBIP = {"pelvis": "J_Bip_C_Hips", "spine1": "J_Bip_C_Spine", "spine2": "J_Bip_C_Chest",
            "spine3": "J_Bip_C_UpperChest", "neck": "J_Bip_C_Neck", "head": "J_Bip_C_Head",
            **_sided({"hip": "J_Bip_{C}_UpperLeg", "knee": "J_Bip_{C}_LowerLeg", "ankle": "J_Bip_{C}_Foot",
                      "foot": "J_Bip_{C}_ToeBase", "collar": "J_Bip_{C}_Shoulder", "shoulder": "J_Bip_{C}_UpperArm",
                      "elbow": "J_Bip_{C}_LowerArm", "wrist": "J_Bip_{C}_Hand", "hand": "J_Bip_{C}_Middle1"})}

# VRM / Unity Humanoid bone names, as VRM exporters write them (lower camel case).
VRM_HUMANOID = {"pelvis": "hips", "spine1": "spine", "spine2": "chest", "spine3": "upperChest", "neck": "neck",
                "head": "head", **{f"{s}_{part}": f"{s}{name}" for s, *_ in _SIDES for part, name in (
                    ("hip", "UpperLeg"), ("knee", "LowerLeg"), ("ankle", "Foot"), ("foot", "Toes"),
                    ("collar", "Shoulder"), ("shoulder", "UpperArm"), ("elbow", "LowerArm"), ("wrist", "Hand"),
                    ("hand", "MiddleProximal"))}}

# Kinect v2: no collar (ShoulderLeft is the shoulder joint itself), one joint mid-back.
KINECT = {"pelvis": "SpineBase", "spine2": "SpineMid", "spine3": "SpineShoulder", "neck": "Neck", "head": "Head",
          **_sided({"hip": "Hip{S}", "knee": "Knee{S}", "ankle": "Ankle{S}", "foot": "Foot{S}",
                    "shoulder": "Shoulder{S}", "elbow": "Elbow{S}", "wrist": "Wrist{S}", "hand": "Hand{S}"})}
# Kinect v1: HipCenter, Spine, ShoulderCenter, no neck joint.
KINECT_V1 = {"pelvis": "HipCenter", "spine2": "Spine", "spine3": "ShoulderCenter", "head": "Head",
             **{k: v for k, v in KINECT.items() if k.startswith(("left", "right"))}}

# Azure Kinect body tracking, as the SDK names its joints and in camel case: a clavicle, the spine
# at the navel and the chest.
AZURE = {"pelvis": "PELVIS", "spine2": "SPINE_NAVEL", "spine3": "SPINE_CHEST", "neck": "NECK", "head": "HEAD",
         **{f"{s}_{part}": f"{part.upper().replace('COLLAR', 'CLAVICLE')}_{S.upper()}" for s, _, _, S in _SIDES
            for part in ("collar", "shoulder", "elbow", "wrist", "hand", "hip", "knee", "ankle", "foot")}}
AZURE_CAMEL = {k: "".join(w.capitalize() for w in v.split("_")) for k, v in AZURE.items()}


def _leaf(joints, parent_name: str, name: str, offset=(0.0, 0.0, 3.0)):
    """A joint no SMPL joint stands for, hung below ``parent_name`` (a thumb, a hand tip, a nub)."""
    parent = [n for n, _, _ in joints].index(parent_name)
    return joints + [(name, parent, np.asarray(offset, float))]


def _depth_first(joints):
    """The joints in the order a BVH file lists them (write_bvh writes the hierarchy depth first
    but the channel columns in list order: the two must agree)."""
    kids: dict[int, list[int]] = {}
    for k, (_, p, _) in enumerate(joints):
        kids.setdefault(p, []).append(k)
    order: list[int] = []
    stack = list(reversed(kids[-1]))
    while stack:
        k = stack.pop()
        order.append(k)
        stack.extend(reversed(kids.get(k, [])))
    new = {old: i for i, old in enumerate(order)}
    return [(joints[k][0], -1 if joints[k][1] < 0 else new[joints[k][1]], joints[k][2]) for k in order]


def _write(tmp_path, rng, body, names, extra=None, leaves=(), units=100.0, root=None, still=(), name="rig.bvh"):
    """A BVH of the body's rest joints named ``names`` (SMPL joint -> BVH joint), with random
    motion; ``leaves`` (parent, name) add unmapped end joints, ``root`` a node above the pelvis,
    and the joints named in ``still`` keep their rest pose (as ASF bones with no DOF do)."""
    joints, _ = build_skeleton(body, names, extra=extra, units=units)
    if root is not None:
        joints = [(root, -1, np.zeros(3))] + [(n, p + 1, o) for n, p, o in joints]
    for parent, leaf in leaves:
        joints = _leaf(joints, parent, leaf)
    joints = _depth_first(joints)
    channels, frames = random_motion(joints, rng, frames=12)
    for k, (n, _, _) in enumerate(joints):
        if n in still:
            start = sum(map(len, channels[:k]))
            frames[:, start:start + len(channels[k])] = 0
    path = tmp_path / name
    write_bvh(path, joints, channels, frames)
    return load_bvh(path)


def _check(motion, body, names, convention):
    """The detected map is exactly ``names`` (SMPL joint -> BVH joint), and the SMPL body follows."""
    conv, jm = detect_convention(motion.names, str(motion.source), motion.parents)
    assert conv == convention
    got = {smpl: bvh for bvh, smpl in jm.items()}
    assert got == names, {k: (got.get(k), names.get(k)) for k in JOINT_NAMES if got.get(k) != names.get(k)}
    seq = retarget_bvh(motion, body)
    assert seq.meta["convention"] == convention
    assert sorted(seq.meta["missing_smpl_joints"]) == sorted(set(JOINT_NAMES) - set(names))
    err = direction_errors(seq, motion, body, origin="pelvis")
    assert err.mean() < 0.5 and err.max() < 2.0, (err.mean(), err.max())


@pytest.mark.parametrize("pre,sep", [("Bip001", " "), ("Bip001", "_"), ("Bip002", " "), ("Bip01", " "), ("Bip01", "_")])
def test_biped_bip001_and_bip01(tmp_path, rng, default_body, pre, sep):
    names = _biped(pre, sep)
    leaves = [(f"{pre}{sep}Head", f"{pre}{sep}HeadNub")] + [(f"{pre}{sep}{C}{sep}Hand", f"{pre}{sep}{C}{sep}Finger0")
                                                           for C in "LR"]
    # Biped's own root node ("Bip001") stands above "Bip001 Pelvis" and maps to nothing
    motion = _write(tmp_path, rng, default_body, names, leaves=leaves, root=pre)
    _check(motion, default_body, names, "biped")


def test_cmu_asf_names(tmp_path, rng, default_body):
    motion = _write(tmp_path, rng, default_body, CMU_ASF, extra=CMU_ASF_EXTRA,
                    leaves=[("lwrist", "lthumb"), ("rwrist", "rthumb")], units=100 / 2.54 / 0.45,
                    still=("lhipjoint", "rhipjoint"))
    _check(motion, default_body, CMU_ASF, "cmu_asf")
    # where the joints sit: the hip joint is lfemur's (the thigh starts there), the knee ltibia's
    rest = motion.rest_positions()
    at = {n: rest[i] for i, n in enumerate(motion.names)}
    assert np.linalg.norm(at["lfemur"] - at["root"]) > np.linalg.norm(at["lhipjoint"] - at["root"])
    assert at["ltibia"][1] < at["lfemur"][1] - 20  # the knee well below the hip (file units ~ 0.0114 m)


@pytest.mark.parametrize("names", [VRM_JBIP, VRM_HUMANOID], ids=["J_Bip", "humanoid"])
def test_vrm_names(tmp_path, rng, default_body, names):
    leaves = [(names["head"], "J_Adj_C_FaceEye" if names is VRM_JBIP else "leftEye")]
    _check(_write(tmp_path, rng, default_body, names, leaves=leaves), default_body, names, "vrm")


def test_vrm_with_a_root_and_secondary_bones(tmp_path, rng, default_body):
    """VRoid exports hang J_Bip_C_Hips from a "Root" and add J_Sec_ (hair, skirt) bones: no shared prefix."""
    motion = _write(tmp_path, rng, default_body, VRM_JBIP, leaves=[("J_Bip_C_Head", "J_Sec_Hair1_01")], root="Root")
    _check(motion, default_body, VRM_JBIP, "vrm")


def test_kinect_names(tmp_path, rng, default_body):
    leaves = [(f"Hand{S}", f"HandTip{S}") for S in ("Left", "Right")] + [(f"Wrist{S}", f"Thumb{S}") for S in ("Left", "Right")]
    _check(_write(tmp_path, rng, default_body, KINECT, leaves=leaves), default_body, KINECT, "kinect")


@pytest.mark.parametrize("names", [AZURE, AZURE_CAMEL], ids=["SDK", "camel"])
def test_azure_kinect_names(tmp_path, rng, default_body, names):
    spell = (lambda n: n) if names is AZURE else (lambda n: "".join(w.capitalize() for w in n.split("_")))
    leaves = ([(names[f"{s}_hand"], spell(f"HANDTIP_{s.upper()}")) for s in ("left", "right")]
              + [(names[f"{s}_wrist"], spell(f"THUMB_{s.upper()}")) for s in ("left", "right")]
              + [(names["head"], spell(n)) for n in ("NOSE", "EYE_LEFT", "EAR_RIGHT")])
    _check(_write(tmp_path, rng, default_body, names, leaves=leaves), default_body, names, "azure_kinect")


@pytest.mark.parametrize("names", [CMU_ASF, VRM_JBIP, VRM_HUMANOID, KINECT, KINECT_V1, _biped("Bip001", " "),
                                   AZURE, AZURE_CAMEL],
                         ids=["cmu_asf", "vrm", "vrm_humanoid", "kinect", "kinect_v1", "bip001", "azure", "azure_camel"])
def test_detected_without_the_tree(names):
    """Names alone (no parents, so no guessing from the tree) pick the same map."""
    conv, jm = detect_convention(list(names.values()), "f.bvh")
    assert {smpl: bvh for bvh, smpl in jm.items()} == names


# OptiTrack Motive: LShoulder is the collar, LUArm / LFArm the upper arm and forearm.
MOTIVE = {"pelvis": "Hip", "spine1": "Ab", "spine2": "Chest", "neck": "Neck", "head": "Head",
          **_sided({"collar": "{C}Shoulder", "shoulder": "{C}UArm", "elbow": "{C}FArm", "wrist": "{C}Hand",
                    "hip": "{C}Thigh", "knee": "{C}Shin", "ankle": "{C}Foot", "foot": "{C}Toe"})}
# Xsens MVN: four chest joints (the collars hang from Chest4, which folds into spine3).
XSENS = {"pelvis": "Hips", "spine1": "Chest", "spine2": "Chest2", "spine3": "Chest3", "neck": "Neck", "head": "Head",
         **_sided({"collar": "{S}Collar", "shoulder": "{S}Shoulder", "elbow": "{S}Elbow", "wrist": "{S}Wrist",
                   "hip": "{S}Hip", "knee": "{S}Knee", "ankle": "{S}Ankle", "foot": "{S}Toe"})}


def test_motive_names(tmp_path, rng, default_body):
    _check(_write(tmp_path, rng, default_body, MOTIVE), default_body, MOTIVE, "motive")


def test_xsens_names_keep_the_neck(tmp_path, rng, default_body):
    """Xsens' Neck and LeftShoulder are SMPL's neck and shoulder (a table without a neck took the
    rig before, its neck folded into the spine and the head 23 degrees off)."""
    _check(_write(tmp_path, rng, default_body, XSENS, extra={"neck": "Chest4"}), default_body, XSENS, "xsens")


def test_an_unknown_root_name_above_the_hips_and_spine_is_the_pelvis(tmp_path, rng, default_body):
    """A Mixamo-named rig whose root is "Root" (no table names it): the joint both hips and the
    spine hang from is SMPL's pelvis."""
    names = {k: v for k, v in _sided({"hip": "{S}UpLeg", "knee": "{S}Leg", "ankle": "{S}Foot", "foot": "{S}ToeBase",
                                      "collar": "{S}Shoulder", "shoulder": "{S}Arm", "elbow": "{S}ForeArm",
                                      "wrist": "{S}Hand"}).items()}
    names.update({"pelvis": "Root", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2", "neck": "Neck",
                  "head": "Head"})
    _check(_write(tmp_path, rng, default_body, names), default_body, names, "mixamo")


# DeepMotion Animate 3D: every joint but the floor-level root ends in _JNT (cut as a shared suffix),
# and the pelvis is hips_JNT, which both hips and the spine hang from, not the root.
DEEPMOTION = {"pelvis": "hips_JNT", "spine1": "spine_JNT", "spine2": "spine1_JNT", "spine3": "spine2_JNT",
              "neck": "neck_JNT", "head": "head_JNT",
              **_sided({"hip": "{c}_upleg_JNT", "knee": "{c}_leg_JNT", "ankle": "{c}_foot_JNT", "foot": "{c}_toebase_JNT",
                        "collar": "{c}_shoulder_JNT", "shoulder": "{c}_arm_JNT", "elbow": "{c}_forearm_JNT",
                        "wrist": "{c}_hand_JNT"})}
# Blender's Rigify metarig (its deform bones have DEF- before these names): one spine chain
# numbered from the hips, spine.005 the upper neck.
RIGIFY = {"pelvis": "spine", "spine1": "spine.001", "spine2": "spine.002", "spine3": "spine.003", "neck": "spine.004",
          "head": "spine.006",
          **_sided({"hip": "thigh.{C}", "knee": "shin.{C}", "ankle": "foot.{C}", "foot": "toe.{C}",
                    "collar": "shoulder.{C}", "shoulder": "upper_arm.{C}", "elbow": "forearm.{C}", "wrist": "hand.{C}"})}
# Xsens MVN's segment names; L3 folds into L5 (SMPL has three spine joints for its four).
MVN_SEGMENTS = {"pelvis": "Pelvis", "spine1": "L5", "spine2": "T12", "spine3": "T8", "neck": "Neck", "head": "Head",
                **_sided({"hip": "{S}UpperLeg", "knee": "{S}LowerLeg", "ankle": "{S}Foot", "foot": "{S}Toe",
                          "collar": "{S}Shoulder", "shoulder": "{S}UpperArm", "elbow": "{S}ForeArm", "wrist": "{S}Hand"})}


def test_deepmotion_names_with_their_suffix_and_floor_root(tmp_path, rng, default_body):
    """Refused before ("no leg": the _JNT suffix hid every knee and arm), and the floor-level root
    taken for the pelvis sank the body a metre."""
    _check(_write(tmp_path, rng, default_body, DEEPMOTION, root="root"), default_body, DEEPMOTION, "names")


@pytest.mark.parametrize("prefix", ["", "DEF-"])
def test_rigify_names(tmp_path, rng, default_body, prefix):
    """Refused before: every spine.NNN counted as spine, leaving no pelvis, neck or head."""
    names = {k: prefix + v for k, v in RIGIFY.items()}
    _check(_write(tmp_path, rng, default_body, names, extra={"head": prefix + "spine.005"}), default_body, names, "rigify")


def test_xsens_segment_names(tmp_path, rng, default_body):
    """Before, L5/L3/T12/T8 were no spine joint to the name fallback: SMPL's spine stayed straight."""
    _check(_write(tmp_path, rng, default_body, MVN_SEGMENTS, extra={"spine2": "L3"}), default_body, MVN_SEGMENTS,
           "xsens_segments")


def test_a_long_spine_spreads_smpls_three_spine_joints_over_it():
    """HumanIK's Spine..Spine9 under Mixamo's names: the table took Spine, Spine1, Spine2 and folded
    the seven above (a 40-degree bend came out 10.7 degrees on SMPL's spine, the rest at the neck);
    they are spread first, middle, last. A rig with one joint folded (Xsens' Chest4) keeps its map."""
    spine = ["Hips"] + ["Spine"] + [f"Spine{k}" for k in range(1, 10)] + ["Neck", "Head"]
    names, parents = list(spine), [-1] + list(range(len(spine) - 1))
    top = names.index("Spine9")
    for side in ("Left", "Right"):
        base = len(names)
        names += [f"{side}Shoulder", f"{side}Arm", f"{side}ForeArm", f"{side}Hand"]
        parents += [top, base, base + 1, base + 2]
        base = len(names)
        names += [f"{side}UpLeg", f"{side}Leg", f"{side}Foot", f"{side}ToeBase"]
        parents += [0, base, base + 1, base + 2]
    conv, jm = detect_convention(names, "humanik.bvh", parents)
    got = {smpl: bvh for bvh, smpl in jm.items()}
    assert conv == "mixamo" and (got["spine1"], got["spine2"], got["spine3"]) == ("Spine", "Spine5", "Spine9")
    assert got["neck"] == "Neck" and got["left_collar"] == "LeftShoulder"


def test_rokokos_middle_finger_is_smpls_hand():
    from runtime.poses.retarget_maps import fuzzy_map
    names = ["Hips", "LeftHand", "LeftFinger1Proximal", "LeftFinger3Metacarpal", "LeftFinger3Proximal"]
    assert fuzzy_map(names, [-1, 0, 1, 1, 3])["LeftFinger3Proximal"] == "left_hand"


# MakeHuman's classic rig: UpLeg/LoLeg, UpArm/LoArm, and a helper joint "__NAME" above several
# joints (refused to the knees and elbows before: LoLeg and LoArm matched no part, and the helper
# __UpLeg_L took the hip)
MAKEHUMAN = {"pelvis": "Hips", "spine1": "Spine1", "spine2": "Spine2", "spine3": "Spine3", "neck": "Neck",
             "head": "Head", **{f"{s}_{part}": f"{name}_{S}" for s, S, _, _ in _SIDES
                                for part, name in (("collar", "Clavicle"), ("shoulder", "UpArm"), ("elbow", "LoArm"),
                                                   ("wrist", "Hand"), ("hip", "UpLeg"), ("knee", "LoLeg"),
                                                   ("ankle", "Foot"), ("foot", "Toe"))}}


def test_makehuman_classic_names_with_their_helper_joints(tmp_path, rng, default_body):
    helpers = {f"{s}_{part}": f"__{name}_{S}" for s, S, _, _ in _SIDES
               for part, name in (("collar", "Clavicle"), ("hip", "UpLeg"))}
    motion = _write(tmp_path, rng, default_body, MAKEHUMAN, extra=helpers, still=set(helpers.values()))
    _check(motion, default_body, MAKEHUMAN, "names")


def _sides_map(parts: dict[str, str], fmt: str) -> dict[str, str]:
    """{SMPL part: name} -> both sides' {SMPL joint: BVH name}, ``fmt`` with {n} the name, {C} L/R, {c} l/r, {S}
    Left/Right, {lower} left/right."""
    return {f"{s}_{part}": fmt.format(n=name, C=C, c=c, S=S, lower=s) for s, C, c, S in _SIDES
            for part, name in parts.items()}


# A side letter after the word with no separator ("ThighL": all 20 limb joints were dropped
# without a word), AdvancedSkeleton's Hip_L and centre marker Head_M with its Part twist joints
# (refused: no hip, no head), Second Life's mHipLeft/mShoulderLeft (refused), and "Dummy" helpers
# at each branch (they took the hips, spine and collars from the real joints).
_LIMBS = {"hip": "Thigh", "knee": "Shin", "ankle": "Foot", "collar": "Shoulder", "shoulder": "UpperArm",
          "elbow": "Forearm", "wrist": "Hand"}
RIG_SUFFIXED = {"pelvis": "Hips", "spine1": "Torso", "spine3": "Chest", "neck": "Neck", "head": "Head",
                **_sides_map(_LIMBS, "{n}{C}")}
ADVANCED_SKELETON = {"pelvis": "Root_M", "spine1": "Spine1_M", "spine2": "Spine2_M", "spine3": "Chest_M",
                     "neck": "Neck_M", "head": "Head_M",
                     **_sides_map({"hip": "Hip", "knee": "Knee", "ankle": "Ankle", "foot": "Toes", "collar": "Scapula",
                                   "shoulder": "Shoulder", "elbow": "Elbow", "wrist": "Wrist"}, "{n}_{C}")}
IPI = {"pelvis": "Hip", "spine1": "LowerSpine", "spine2": "MiddleSpine", "spine3": "Chest", "neck": "Neck",
       "head": "Head", **_sides_map({"hip": "Thigh", "knee": "Shin", "ankle": "Foot", "foot": "Toe",
                                     "collar": "Clavicle", "shoulder": "Shoulder", "elbow": "Forearm",
                                     "wrist": "Hand"}, "{C}{n}")}


@pytest.mark.parametrize("names,extra,convention", [
    (RIG_SUFFIXED, {}, "names"),
    (ADVANCED_SKELETON, {"left_knee": "HipPart1_L", "right_knee": "HipPart1_R", "left_elbow": "ShoulderPart1_L"}, "names"),
    (IPI, {"left_hip": "LThighDummy", "right_hip": "RThighDummy", "spine1": "LowerSpineDummy",
           "left_collar": "LClavicleDummy"}, "names"),
])
def test_more_rigs_through_the_name_fallback(tmp_path, rng, default_body, names, extra, convention):
    motion = _write(tmp_path, rng, default_body, names, extra=extra, still=set(extra.values()))
    _check(motion, default_body, names, convention)


def test_second_life_names(tmp_path, rng, default_body):
    from runtime.poses.retarget_maps import CONVENTIONS
    names = {smpl: bvh for bvh, smpl in CONVENTIONS["second_life"].items()}
    _check(_write(tmp_path, rng, default_body, names), default_body, names, "second_life")


# From a second look through other tools' rigs (2026-12-25): MikuMikuDance's standard bones in
# English and Japanese ("leg" is the thigh: the fallback made it the knee), VRChat's "Left leg" /
# "Left knee" (the same), Auto-Rig Pro's stretch bones and .x centre marker (refused), Valve's
# Neck1/Head1 (folded into the chest), Character Creator's NeckTwist01 (skipped as a twist bone),
# Unity's "Left Middle Proximal" as the hand.
_MMD_LIMBS = {"collar": "shoulder", "shoulder": "arm", "elbow": "elbow", "wrist": "wrist", "hip": "leg",
              "knee": "knee", "ankle": "ankle", "foot": "toe"}
MMD_EN = {"pelvis": "center", "spine1": "upper body", "spine3": "upper body2", "neck": "neck", "head": "head",
          **_sides_map(_MMD_LIMBS, "{n}_{C}")}
MMD_JP = {"pelvis": "センター", "spine1": "上半身", "spine3": "上半身2", "neck": "首", "head": "頭",
          **{f"{s}_{part}": f"{jp}{name}" for s, jp in (("left", "左"), ("right", "右"))
             for part, name in (("collar", "肩"), ("shoulder", "腕"), ("elbow", "ひじ"), ("wrist", "手首"),
                                ("hip", "足"), ("knee", "ひざ"), ("ankle", "足首"), ("foot", "つま先"))}}
VRCHAT = {"pelvis": "Hips", "spine1": "Spine", "spine3": "Chest", "neck": "Neck", "head": "Head",
          **_sides_map({"hip": "leg", "knee": "knee", "ankle": "ankle", "foot": "toe", "collar": "shoulder",
                        "shoulder": "arm", "elbow": "elbow", "wrist": "wrist"}, "{S} {n}")}
AUTO_RIG_PRO = {"pelvis": "root.x", "spine1": "spine_01.x", "spine2": "spine_02.x", "spine3": "spine_03.x",
                "neck": "neck.x", "head": "head.x",
                **_sides_map({"hip": "thigh_stretch", "knee": "leg_stretch", "ankle": "foot", "foot": "toes_01",
                              "collar": "shoulder", "shoulder": "arm_stretch", "elbow": "forearm_stretch",
                              "wrist": "hand"}, "{n}.{c}")}
VALVE = {"pelvis": "ValveBiped.Bip01_Pelvis", "spine1": "ValveBiped.Bip01_Spine", "spine2": "ValveBiped.Bip01_Spine1",
         "spine3": "ValveBiped.Bip01_Spine2", "neck": "ValveBiped.Bip01_Neck1", "head": "ValveBiped.Bip01_Head1",
         **_sides_map({"hip": "Thigh", "knee": "Calf", "ankle": "Foot", "foot": "Toe0", "collar": "Clavicle",
                       "shoulder": "UpperArm", "elbow": "Forearm", "wrist": "Hand"}, "ValveBiped.Bip01_{C}_{n}")}
CHARACTER_CREATOR = {"pelvis": "CC_Base_Hip", "spine1": "CC_Base_Waist", "spine2": "CC_Base_Spine01",
                     "spine3": "CC_Base_Spine02", "neck": "CC_Base_NeckTwist01", "head": "CC_Base_Head",
                     **_sides_map({"hip": "Thigh", "knee": "Calf", "ankle": "Foot", "foot": "ToeBase",
                                   "collar": "Clavicle", "shoulder": "Upperarm", "elbow": "Forearm", "wrist": "Hand"},
                                  "CC_Base_{C}_{n}")}
UNITY_DISPLAY = {"pelvis": "Hips", "spine1": "Spine", "spine2": "Chest", "spine3": "Upper Chest", "neck": "Neck",
                 "head": "Head", **_sides_map({"hip": "Upper Leg", "knee": "Lower Leg", "ankle": "Foot", "foot": "Toes",
                                               "collar": "Shoulder", "shoulder": "Upper Arm", "elbow": "Lower Arm",
                                               "wrist": "Hand", "hand": "Middle Proximal"}, "{S} {n}")}


@pytest.mark.parametrize("names,convention", [
    (MMD_EN, "mmd"), (MMD_JP, "mmd"), (VRCHAT, "names"), (AUTO_RIG_PRO, "names"), (VALVE, "biped"),
    (CHARACTER_CREATOR, "character_creator"), (UNITY_DISPLAY, "names")])
def test_other_tools_rigs(tmp_path, rng, default_body, names, convention):
    _check(_write(tmp_path, rng, default_body, names), default_body, names, convention)


# A third look through other tools' rigs (2026-12-25): OpenSim's bodies as OpenSim-to-BVH
# converters name the joints, H-Anim's joints (1.1 and 2.0), KinectBVH's root "Hip", Roblox's R15
# parts, Blender's copy suffix on every bone, and the name fallback's HMR-to-BVH (LShould,
# LInShould), ARKit (left_shoulder_1_joint), Meta's FullBody_LeftHandWrist, Human3.6M's Thorax,
# FreeMoCap's "face" head: refused ("no joint maps to SMPL's pelvis") or with those joints lost.
OPENSIM = {"pelvis": "pelvis", "spine1": "torso",
           **_sides_map({"hip": "femur", "knee": "tibia", "ankle": "talus", "foot": "toes", "shoulder": "humerus",
                         "elbow": "ulna", "wrist": "hand"}, "{n}_{c}")}
OPENSIM_EXTRA = {f"{s}_{part}": f"{name}_{c}" for s, _, c, _ in _SIDES
                 for part, name in (("foot", "calcn"), ("wrist", "radius"))}
HANIM = {"pelvis": "HumanoidRoot", "spine1": "vl5", "spine2": "vt10", "neck": "vc4", "head": "skullbase",
         **_sides_map({"hip": "hip", "knee": "knee", "ankle": "ankle", "shoulder": "shoulder", "elbow": "elbow",
                       "wrist": "wrist", "collar": "sternoclavicular"}, "{c}_{n}")}
HANIM2 = {**{k: v.replace("ankle", "talocrural").replace("wrist", "radiocarpal") for k, v in HANIM.items()},
          "pelvis": "humanoid_root"}
KINECTBVH = {"pelvis": "Hip", "spine3": "ShoulderCenter", "neck": "Neck", "head": "Head",
             **_sides_map({"hip": "Hip", "knee": "Knee", "ankle": "Ankle", "shoulder": "Shoulder", "elbow": "Elbow",
                           "wrist": "Wrist"}, "{n}{S}")}
ROBLOX = {"pelvis": "LowerTorso", "spine1": "UpperTorso", "neck": "Head",
          **_sides_map({"hip": "UpperLeg", "knee": "LowerLeg", "ankle": "Foot", "shoulder": "UpperArm",
                        "elbow": "LowerArm", "wrist": "Hand"}, "{S}{n}")}
MIXAMO_COPY = {k: f"mixamorig:{v}.001" for k, v in {
    "pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2", "neck": "Neck", "head": "Head",
    **_sides_map({"hip": "UpLeg", "knee": "Leg", "ankle": "Foot", "foot": "ToeBase", "collar": "Shoulder",
                  "shoulder": "Arm", "elbow": "ForeArm", "wrist": "Hand"}, "{S}{n}")}.items()}
HMR = {"pelvis": "Root", "spine1": "Waist", "spine2": "Spine", "spine3": "Chest", "neck": "Neck",
       **_sides_map({"hip": "Hip", "knee": "Knee", "ankle": "Foot", "collar": "InShould", "shoulder": "Should",
                     "elbow": "Elbow"}, "{C}{n}")}
ARKIT = {"pelvis": "hips_joint", "spine1": "spine_1_joint", "spine2": "spine_2_joint", "spine3": "spine_3_joint",
         "neck": "neck_1_joint", "head": "head_joint",
         **_sides_map({"hip": "upLeg", "knee": "leg", "ankle": "foot", "foot": "toes", "collar": "shoulder_1",
                       "shoulder": "arm", "elbow": "forearm", "wrist": "hand"}, "{lower}_{n}_joint")}
META = {"pelvis": "FullBody_Hips", "spine1": "FullBody_SpineLower", "spine2": "FullBody_SpineMiddle",
        "spine3": "FullBody_Chest", "neck": "FullBody_Neck", "head": "FullBody_Head",
        **_sides_map({"hip": "UpperLeg", "knee": "LowerLeg", "ankle": "FootAnkle", "foot": "FootBall",
                      "collar": "Shoulder", "shoulder": "ArmUpper", "elbow": "ArmLower", "wrist": "HandWrist"},
                     "FullBody_{S}{n}")}
H36M = {"pelvis": "Hip", "spine1": "Spine", "spine3": "Thorax", "neck": "Neck",
        **_sides_map({"hip": "Hip", "knee": "Knee", "ankle": "Ankle", "shoulder": "Shoulder", "elbow": "Elbow",
                      "wrist": "Wrist"}, "{S}{n}")}
CMU_VIDEO2BVH = {"pelvis": "Hips", "spine1": "LowerBack", "spine2": "Spine", "spine3": "Spine1", "neck": "Neck",
                 "head": "Neck1", **_sides_map({"hip": "UpLeg", "knee": "Leg", "ankle": "Foot", "collar": "Shoulder",
                                                "shoulder": "Arm", "elbow": "ForeArm", "wrist": "Hand"}, "{S}{n}")}
FREEMOCAP = {"pelvis": "pelvis", "spine1": "spine", "spine3": "spine.001", "neck": "neck", "head": "face",
             **_sides_map({"hip": "thigh", "knee": "shin", "ankle": "foot", "collar": "shoulder",
                           "shoulder": "upper_arm", "elbow": "forearm", "wrist": "hand"}, "{n}.{C}")}


@pytest.mark.parametrize("names,extra,convention", [
    (OPENSIM, OPENSIM_EXTRA, "opensim"), (HANIM, {"left_hip": "sacroiliac"}, "hanim"), (HANIM2, {}, "hanim"),
    (KINECTBVH, {}, "kinect"), (ROBLOX, {}, "roblox_r15"), (MIXAMO_COPY, {}, "mixamo"), (HMR, {}, "names"),
    (ARKIT, {}, "names"), (META, {}, "names"), (H36M, {}, "names"), (CMU_VIDEO2BVH, {}, "cmu_mb"),
    (FREEMOCAP, {}, "names")],
    ids=["opensim", "hanim", "hanim2", "kinectbvh", "roblox", "mixamo_copy", "hmr", "arkit", "meta", "h36m",
         "cmu_video2bvh", "freemocap"])
def test_a_third_look_at_other_tools_rigs(tmp_path, rng, default_body, names, extra, convention):
    motion = _write(tmp_path, rng, default_body, names, extra=extra, still=set(extra.values()))
    _check(motion, default_body, names, convention)


def test_hanims_seventeen_vertebrae_spread_over_smpls_spine():
    """H-Anim's whole spine (vl5 ... vl1, vt12 ... vt1, vc7 ... vc1): the table's fold penalty for
    the vertebrae it leaves unmapped made another table win and the fallback lose the head, collars
    and feet; a spine longer than SMPL's is spread over spine1-3, not folded, so it costs nothing."""
    spine = ["HumanoidRoot"] + [f"vl{k}" for k in range(5, 0, -1)] + [f"vt{k}" for k in range(12, 0, -1)] \
        + [f"vc{k}" for k in range(7, 0, -1)] + ["skullbase"]
    names, parents = list(spine), [-1] + list(range(len(spine) - 1))
    top = names.index("vt1")
    for c in "lr":
        base = len(names)
        names += [f"{c}_sternoclavicular", f"{c}_acromioclavicular", f"{c}_shoulder", f"{c}_elbow", f"{c}_wrist"]
        parents += [top, base, base + 1, base + 2, base + 3]
    names.append("sacroiliac")
    parents.append(0)
    for c in "lr":
        base = len(names)
        names += [f"{c}_hip", f"{c}_knee", f"{c}_ankle", f"{c}_subtalar", f"{c}_midtarsal", f"{c}_metatarsal"]
        parents += [names.index("sacroiliac"), base, base + 1, base + 2, base + 3, base + 4]
    conv, jm = detect_convention(names, "hanim.bvh", parents)
    got = {smpl: bvh for bvh, smpl in jm.items()}
    assert conv == "hanim"
    assert (got["spine1"], got["spine3"], got["neck"], got["head"]) == ("vl5", "vt1", "vc7", "skullbase")
    assert got["spine2"] in names[2:top]
    assert (got["left_collar"], got["left_foot"], got["right_wrist"]) == \
        ("l_sternoclavicular", "l_metatarsal", "r_wrist")


def test_a_face_root_beside_the_head_is_no_head():
    """FreeMoCap calls its head bone "face"; a facial rig's Face beside Head (listed first) took the
    head from it when "face" was a head word of its own."""
    from runtime.poses.retarget_maps import fuzzy_map
    names = ["Hips", "Spine", "Neck", "Face", "Head", "LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg"]
    got = fuzzy_map(names, [-1, 0, 1, 2, 2, 0, 5, 0, 7])
    assert got.get("Head") == "head" and "Face" not in got


def test_a_humanik_prefix_most_joints_share_is_cut_beside_helpers_of_their_own():
    """MASS's HumanIK rig (cart.bvh): 21 of its 37 joints are Character1_..., the rest mesh helpers
    (L_Radius_RIGMESH, Pelvis_RIGMESH): the prefix was cut only where every joint shared it, so
    the name fallback mapped 13 joints (no knees, shoulders, wrists or head)."""
    from runtime.poses.retarget_maps import without_namespace
    names, parents = ["Character1_Hips", "Character1_Spine", "Character1_Spine1", "Character1_Neck", "Character1_Head"], \
        [-1, 0, 1, 2, 3]
    for side, s in (("Left", "L"), ("Right", "R")):
        base = len(names)
        names += [f"Character1_{side}Shoulder", f"Character1_{side}Arm", f"Character1_{side}ForeArm",
                  f"Character1_{side}Hand", f"{s}_Radius_RIGMESH", f"{s}_Humerus_RIGMESH", f"{s}_Shoulder_RIGMESH"]
        parents += [2, base, base + 1, base + 2, base + 3, base + 4, base + 5]
        base = len(names)
        names += [f"Character1_{side}UpLeg", f"Character1_{side}Leg", f"Character1_{side}Foot",
                  f"Character1_{side}ToeBase", f"{s}_Talus_RIGMESH", f"{s}_Tibia_RIGMESH", f"{s}_Femur_RIGMESH"]
        parents += [0, base, base + 1, base + 2, base + 3, base + 4, base + 5]
    names += ["Neck_RIGMESH", "Torso_RIGMESH", "Spine_RIGMESH", "Pelvis_RIGMESH"]
    parents += [4, 4, 4, 4]
    conv, jm = detect_convention(names, "cart.bvh", parents)
    got = {smpl: bvh for bvh, smpl in jm.items()}
    assert len(jm) >= 21 and not any("RIGMESH" in b for b in jm)
    assert (got["left_knee"], got["right_wrist"], got["head"]) == ("Character1_LeftLeg", "Character1_RightHand",
                                                                   "Character1_Head")
    # a side most joints share is no namespace, nor a prefix fewer than half share
    assert without_namespace(["Left_Arm", "Left_Leg", "Left_Hand", "Right_Arm", "Hips", "Left_Foot"])[0] == "Left_Arm"
    assert without_namespace(["Rig_Hips", "Rig_Spine", "Leg_L", "Leg_R", "Arm_L"]) == \
        ["Rig_Hips", "Rig_Spine", "Leg_L", "Leg_R", "Arm_L"]


def test_a_namespace_two_prefixes_share_alike_is_not_cut_whatever_the_hash():
    """Half the joints Character1_..., half Helper_...: no namespace (the cut depended on the string
    hash's order of the two before)."""
    import subprocess
    import sys
    code = ("from runtime.poses.retarget_maps import without_namespace; "
            "n = [f'Character1_J{k}' for k in range(6)] + [f'Helper_H{k}' for k in range(6)]; "
            "print(without_namespace(n)[0], without_namespace(n)[-1])")
    got = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          env={**__import__("os").environ, "PYTHONHASHSEED": str(seed)}).stdout for seed in (0, 1, 3, 7)}
    assert got == {"Character1_J0 Helper_H5\n"}
