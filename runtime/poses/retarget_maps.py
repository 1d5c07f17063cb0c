"""Joint maps from common BVH skeleton conventions onto SMPL's 24 joints, written once as data.

Keys are BVH joint names (matched case-insensitively, after stripping a rig prefix such as
``mixamorig:``); values are SMPL joint names from ``runtime.skeleton``. BVH joints not listed
fold into their nearest mapped ancestor; SMPL joints no BVH joint maps to keep identity.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from runtime.poses.frame import PoseSourceError
from runtime.skeleton import JOINT_INDEX, JOINT_NAMES


def _sided(pairs: dict[str, str]) -> dict[str, str]:
    """Expand ``{"{S}Arm": "{s}_shoulder"}`` to both sides (S = Left/Right, s = left/right, L/R as
    {C}, l/r as {c})."""
    out: dict[str, str] = {}
    for k, v in pairs.items():
        for S, s, C in (("Left", "left", "L"), ("Right", "right", "R")):
            out[k.format(S=S, C=C, s=s, c=C.lower())] = v.format(s=s)
    return out


_BIPED_LIMBS = {"{C} Thigh": "{s}_hip", "{C} Calf": "{s}_knee", "{C} Foot": "{s}_ankle", "{C} Toe0": "{s}_foot",
                "{C} Clavicle": "{s}_collar", "{C} UpperArm": "{s}_shoulder", "{C} Forearm": "{s}_elbow",
                "{C} Hand": "{s}_wrist", "{C} Finger2": "{s}_hand"}


CONVENTIONS: dict[str, dict[str, str]] = {
    # CMU in B. Hahne's MotionBuilder-friendly conversion (the bundled walk).
    "cmu_mb": {
        "Hips": "pelvis", "LowerBack": "spine1", "Spine": "spine2", "Spine1": "spine3",
        "Neck": "neck", "Head": "head",
        "Neck1": "head",  # where there is no Head (video2bvh's CMU skeleton ends at Neck1)
        **_sided({"{S}UpLeg": "{s}_hip", "{S}Leg": "{s}_knee", "{S}Foot": "{s}_ankle",
                  "{S}ToeBase": "{s}_foot", "{S}Shoulder": "{s}_collar", "{S}Arm": "{s}_shoulder",
                  "{S}ForeArm": "{s}_elbow", "{S}Hand": "{s}_wrist", "{S}HandIndex1": "{s}_hand"}),
    },
    # CMU in the 3dsMax-friendly conversion.
    "cmu_3dsmax": {
        "Hips": "pelvis", "lowerback": "spine1", "Chest": "spine2", "Chest2": "spine3",
        "Chest1": "spine3",  # a video2bvh fork's Biped-style CMU skeleton (Chest, Chest1; a Neck below lowerneck)
        "lowerneck": "neck", "Head": "head",
        **_sided({"{S}Hip": "{s}_hip", "{S}Knee": "{s}_knee", "{S}Ankle": "{s}_ankle",
                  "{S}Toe": "{s}_foot", "{S}Collar": "{s}_collar", "{S}Shoulder": "{s}_shoulder",
                  "{S}Elbow": "{s}_elbow", "{S}Wrist": "{s}_wrist", "{S}Finger": "{s}_hand"}),
    },
    # Mixamo rigs (after the "mixamorig:" prefix).
    "mixamo": {
        "Hips": "pelvis", "Spine": "spine1", "Spine1": "spine2", "Spine2": "spine3",
        "Neck": "neck", "Head": "head",
        **_sided({"{S}UpLeg": "{s}_hip", "{S}Leg": "{s}_knee", "{S}Foot": "{s}_ankle",
                  "{S}ToeBase": "{s}_foot", "{S}Shoulder": "{s}_collar", "{S}Arm": "{s}_shoulder",
                  "{S}ForeArm": "{s}_elbow", "{S}Hand": "{s}_wrist", "{S}HandMiddle1": "{s}_hand",
                  "{S}Toe": "{s}_foot"}),  # LAFAN1 (Ubisoft) uses these names with LeftToe
    },
    # SMPL's own joints as BVH exporters of SMPL/AMASS motion write them (Pelvis, L_Hip, ...).
    "smpl": {
        "Pelvis": "pelvis", "Spine1": "spine1", "Spine2": "spine2", "Spine3": "spine3",
        "Neck": "neck", "Head": "head",
        **_sided({"{C}_Hip": "{s}_hip", "{C}_Knee": "{s}_knee", "{C}_Ankle": "{s}_ankle", "{C}_Foot": "{s}_foot",
                  "{C}_Collar": "{s}_collar", "{C}_Shoulder": "{s}_shoulder", "{C}_Elbow": "{s}_elbow",
                  "{C}_Wrist": "{s}_wrist", "{C}_Hand": "{s}_hand",
                  **{f"{{s}}_{n}": f"{{s}}_{n}" for n in ("hip", "knee", "ankle", "foot", "collar", "shoulder",
                                                           "elbow", "wrist", "hand")}}),
    },
    # Unreal Engine's mannequin and the many game rigs named after it (thigh_l, calf_l, ...).
    "unreal": {
        "pelvis": "pelvis", "spine_01": "spine1", "spine_02": "spine2", "spine_03": "spine3",
        "neck_01": "neck", "head": "head",
        **_sided({"thigh_{C}": "{s}_hip", "calf_{C}": "{s}_knee", "foot_{C}": "{s}_ankle", "ball_{C}": "{s}_foot",
                  "clavicle_{C}": "{s}_collar", "upperarm_{C}": "{s}_shoulder", "lowerarm_{C}": "{s}_elbow",
                  "hand_{C}": "{s}_wrist", "middle_01_{C}": "{s}_hand"}),
    },
    # DAZ / Poser figures, and CMU in the DAZ-friendly conversion (hip, abdomen, chest, lThigh, ...).
    "daz": {
        "hip": "pelvis", "abdomen": "spine1", "abdomenLower": "spine1", "abdomen2": "spine2",
        "abdomenUpper": "spine2", "chest": "spine3", "chestUpper": "spine3", "neck": "neck",
        "neckLower": "neck", "head": "head",
        **_sided({"{C}Thigh": "{s}_hip", "{C}ThighBend": "{s}_hip", "{C}Shin": "{s}_knee", "{C}Foot": "{s}_ankle",
                  "{C}Toe": "{s}_foot", "{C}Collar": "{s}_collar", "{C}Shldr": "{s}_shoulder",
                  "{C}ShldrBend": "{s}_shoulder", "{C}ForeArm": "{s}_elbow", "{C}ForearmBend": "{s}_elbow",
                  "{C}Hand": "{s}_wrist", "{C}Mid1": "{s}_hand"}),
    },
    # 3ds Max Biped ("Bip01 L Thigh", "Bip001 L Thigh", "Bip001_L_Thigh"; the "Bip001 " prefix is
    # stripped). The Biped's own root node ("Bip001") stands above the Pelvis and maps to nothing.
    "biped": {
        "Pelvis": "pelvis", "Spine": "spine1", "Spine1": "spine2", "Spine2": "spine3", "Neck": "neck", "Head": "head",
        "Neck1": "neck", "Head1": "head",  # Valve's ValveBiped.Bip01_Neck1 / _Head1 (a Biped's Neck comes first)
        **_sided(_BIPED_LIMBS),
        **_sided({k.replace(" ", "_"): v for k, v in _BIPED_LIMBS.items()}),  # Bip01_L_Thigh, ValveBiped.Bip01_L_Thigh
    },
    # Bandai Namco's research motion sets and VRM/Unity-humanoid-like rigs (UpperLeg_L, ...).
    "bandai": {
        "Hips": "pelvis", "Spine": "spine1", "Chest": "spine2", "UpperChest": "spine3", "Neck": "neck", "Head": "head",
        **_sided({"UpperLeg_{C}": "{s}_hip", "LowerLeg_{C}": "{s}_knee", "Foot_{C}": "{s}_ankle",
                  "Toes_{C}": "{s}_foot", "Shoulder_{C}": "{s}_collar", "UpperArm_{C}": "{s}_shoulder",
                  "LowerArm_{C}": "{s}_elbow", "Hand_{C}": "{s}_wrist",
                  "{S}UpperLeg": "{s}_hip", "{S}LowerLeg": "{s}_knee", "{S}Toes": "{s}_foot",
                  "{S}UpperArm": "{s}_shoulder", "{S}LowerArm": "{s}_elbow"}),
    },
    # Generic Hips/Chest/LeftShoulder/LeftElbow skeletons (many exporters and hand-made rigs).
    "generic": {
        "Hips": "pelvis", "Abdomen": "spine1", "Spine": "spine1", "Chest": "spine2",
        "Chest2": "spine3", "UpperChest": "spine3", "Neck": "neck", "Head": "head",
        **_sided({"{S}Hip": "{s}_hip", "{S}Thigh": "{s}_hip", "{S}Knee": "{s}_knee",
                  "{S}Shin": "{s}_knee", "{S}Ankle": "{s}_ankle", "{S}Toe": "{s}_foot",
                  "{S}Collar": "{s}_collar", "{S}Clavicle": "{s}_collar",
                  "{S}Shoulder": "{s}_shoulder", "{S}UpArm": "{s}_shoulder",
                  "{S}Elbow": "{s}_elbow", "{S}LowArm": "{s}_elbow", "{S}Wrist": "{s}_wrist"}),
    },
    # MikuMikuDance's standard bones, in English and in Japanese (VMD/PMX exports): both legs and the
    # upper body hang from the center, the legs through "lower body"; "leg" is the thigh.
    "mmd": {
        "center": "pelvis", "upper body": "spine1", "upper body2": "spine3", "neck": "neck", "head": "head",
        "センター": "pelvis", "上半身": "spine1", "上半身2": "spine3", "首": "neck", "頭": "head",
        **_sided({"shoulder_{C}": "{s}_collar", "arm_{C}": "{s}_shoulder", "elbow_{C}": "{s}_elbow",
                  "wrist_{C}": "{s}_wrist", "leg_{C}": "{s}_hip", "knee_{C}": "{s}_knee", "ankle_{C}": "{s}_ankle",
                  "toe_{C}": "{s}_foot"}),
        **{f"{jp}{k}": f"{side}_{v}" for jp, side in (("左", "left"), ("右", "right"))
           for k, v in (("肩", "collar"), ("腕", "shoulder"), ("ひじ", "elbow"), ("手首", "wrist"), ("足", "hip"),
                        ("ひざ", "knee"), ("足首", "ankle"), ("つま先", "foot"))},
    },
    # Reallusion Character Creator / iClone (CC_Base_ cut as the shared prefix): the neck is NeckTwist01.
    "character_creator": {
        "Hip": "pelvis", "Waist": "spine1", "Spine01": "spine2", "Spine02": "spine3", "NeckTwist01": "neck",
        "Head": "head",
        **_sided({"{C}_Clavicle": "{s}_collar", "{C}_Upperarm": "{s}_shoulder", "{C}_Forearm": "{s}_elbow",
                  "{C}_Hand": "{s}_wrist", "{C}_Thigh": "{s}_hip", "{C}_Calf": "{s}_knee", "{C}_Foot": "{s}_ankle",
                  "{C}_ToeBase": "{s}_foot", "{C}_Mid1": "{s}_hand"}),
    },
    # Second Life's avatar skeleton (its viewers' and posers' BVH): mPelvis, mTorso, mChest, mHipLeft,
    # mShoulderLeft (the upper arm), mCollarLeft; Bento's mSpine1-4 are helpers folded back on the
    # torso and chest, mFootLeft the ball of the foot, mToeLeft its end.
    "second_life": {
        "mPelvis": "pelvis", "mTorso": "spine1", "mChest": "spine3", "mNeck": "neck", "mHead": "head",
        **_sided({"mHip{S}": "{s}_hip", "mKnee{S}": "{s}_knee", "mAnkle{S}": "{s}_ankle", "mFoot{S}": "{s}_foot",
                  "mCollar{S}": "{s}_collar", "mShoulder{S}": "{s}_shoulder", "mElbow{S}": "{s}_elbow",
                  "mWrist{S}": "{s}_wrist", "mHandMiddle1{S}": "{s}_hand"}),
    },
    # OptiTrack Motive's skeletons (Hip, Ab, Chest, LShoulder, LUArm, LFArm, LThigh, LShin, ...):
    # LShoulder is the collar, LUArm the upper arm (SMPL's shoulder joint), LFArm the forearm.
    "motive": {
        "Hip": "pelvis", "Ab": "spine1", "Chest": "spine2", "Chest2": "spine3", "Neck": "neck", "Head": "head",
        **_sided({"{C}Shoulder": "{s}_collar", "{C}UArm": "{s}_shoulder", "{C}FArm": "{s}_elbow", "{C}Hand": "{s}_wrist",
                  "{C}Thigh": "{s}_hip", "{C}Shin": "{s}_knee", "{C}Foot": "{s}_ankle", "{C}Toe": "{s}_foot"}),
    },
    # Xsens MVN (Hips, Chest, Chest2, Chest3, Chest4, Neck, LeftCollar, LeftShoulder, LeftHip, ...):
    # three spine joints of SMPL for its four (Chest4, where the collars hang, folds into spine3).
    "xsens": {
        "Hips": "pelvis", "Chest": "spine1", "Chest2": "spine2", "Chest3": "spine3", "Chest4": "spine3",
        "Neck": "neck", "Head": "head",
        **_sided({"{S}Hip": "{s}_hip", "{S}Knee": "{s}_knee", "{S}Ankle": "{s}_ankle", "{S}Toe": "{s}_foot",
                  "{S}Collar": "{s}_collar", "{S}Shoulder": "{s}_shoulder", "{S}Elbow": "{s}_elbow",
                  "{S}Wrist": "{s}_wrist"}),
    },
    # Xsens MVN's segment names (its FBX/MVNX names, which some BVH exports keep): Pelvis, L5, L3,
    # T12, T8, Neck, Head, LeftShoulder (the collar), LeftUpperArm, LeftForeArm, LeftHand,
    # LeftUpperLeg, LeftLowerLeg, LeftFoot, LeftToe; four lumbar/thoracic segments for SMPL's three
    # spine joints (L3 folds into L5's).
    "xsens_segments": {
        "Pelvis": "pelvis", "L5": "spine1", "T12": "spine2", "T8": "spine3", "Neck": "neck", "Head": "head",
        **_sided({"{S}Shoulder": "{s}_collar", "{S}UpperArm": "{s}_shoulder", "{S}ForeArm": "{s}_elbow",
                  "{S}Hand": "{s}_wrist", "{S}UpperLeg": "{s}_hip", "{S}LowerLeg": "{s}_knee", "{S}Foot": "{s}_ankle",
                  "{S}Toe": "{s}_foot"}),
    },
    # Blender's Rigify (the metarig, or its deform bones with the DEF- prefix cut): the spine is one
    # chain numbered from the hips (spine) through the chest (spine.003) and the neck (.004, .005)
    # to the head (.006); sides are .L / .R.
    "rigify": {
        "spine": "pelvis", "spine.001": "spine1", "spine.002": "spine2", "spine.003": "spine3",
        "spine.004": "neck", "spine.006": "head",
        **_sided({"thigh.{C}": "{s}_hip", "shin.{C}": "{s}_knee", "foot.{C}": "{s}_ankle", "toe.{C}": "{s}_foot",
                  "shoulder.{C}": "{s}_collar", "upper_arm.{C}": "{s}_shoulder", "forearm.{C}": "{s}_elbow",
                  "hand.{C}": "{s}_wrist"}),
    },
    # CMU's own ASF bone names, as amc2bvh-style converters name the BVH joints (root, lfemur, ...).
    # A BVH joint sits where its ASF bone starts: lfemur on the hip, ltibia on the knee, lfoot on
    # the ankle, lhumerus on the shoulder. As in cmu_mb (the same skeleton renamed): lhipjoint, the
    # bone from the root to the hip, folds into the pelvis; upperneck into the neck; lhand (Hahne's
    # LeftFingerBase) and lthumb into the wrist; lfingers (LeftHandIndex1) is the hand.
    "cmu_asf": {
        "root": "pelvis", "lowerback": "spine1", "upperback": "spine2", "thorax": "spine3",
        "lowerneck": "neck", "head": "head",
        **_sided({"{c}femur": "{s}_hip", "{c}tibia": "{s}_knee", "{c}foot": "{s}_ankle", "{c}toes": "{s}_foot",
                  "{c}clavicle": "{s}_collar", "{c}humerus": "{s}_shoulder", "{c}radius": "{s}_elbow",
                  "{c}wrist": "{s}_wrist", "{c}fingers": "{s}_hand"}),
    },
    # VRoid / VRM models (J_Bip_C_Hips, J_Bip_L_UpperLeg, ...; the "J_Bip_" prefix is stripped), and
    # the VRM / Unity Humanoid bone names themselves (hips, upperChest, leftUpperLeg, leftToes, ...).
    "vrm": {
        "C_Hips": "pelvis", "C_Spine": "spine1", "C_Chest": "spine2", "C_UpperChest": "spine3",
        "C_Neck": "neck", "C_Head": "head",
        **_sided({"{C}_UpperLeg": "{s}_hip", "{C}_LowerLeg": "{s}_knee", "{C}_Foot": "{s}_ankle",
                  "{C}_ToeBase": "{s}_foot", "{C}_Shoulder": "{s}_collar", "{C}_UpperArm": "{s}_shoulder",
                  "{C}_LowerArm": "{s}_elbow", "{C}_Hand": "{s}_wrist", "{C}_Middle1": "{s}_hand"}),
        "Hips": "pelvis", "Spine": "spine1", "Chest": "spine2", "UpperChest": "spine3", "Neck": "neck", "Head": "head",
        **_sided({"{S}UpperLeg": "{s}_hip", "{S}LowerLeg": "{s}_knee", "{S}Foot": "{s}_ankle", "{S}Toes": "{s}_foot",
                  "{S}Shoulder": "{s}_collar", "{S}UpperArm": "{s}_shoulder", "{S}LowerArm": "{s}_elbow",
                  "{S}Hand": "{s}_wrist", "{S}MiddleProximal": "{s}_hand"}),
    },
    # Microsoft Kinect v2 skeletons (SpineBase, HipLeft, ShoulderLeft, ...) and v1's HipCenter,
    # Spine, ShoulderCenter. No collar: ShoulderLeft is the shoulder joint the upper arm turns
    # about, hung from SpineShoulder (the top of the spine, where SMPL's collars start).
    "kinect": {
        "SpineBase": "pelvis", "SpineMid": "spine2", "SpineShoulder": "spine3", "Neck": "neck", "Head": "head",
        "HipCenter": "pelvis", "Spine": "spine2", "ShoulderCenter": "spine3",
        "Hip": "pelvis",  # KinectBVH's writers (OpenNI and Kinect v2) name the root so
        **_sided({"Hip{S}": "{s}_hip", "Knee{S}": "{s}_knee", "Ankle{S}": "{s}_ankle", "Foot{S}": "{s}_foot",
                  "Shoulder{S}": "{s}_shoulder", "Elbow{S}": "{s}_elbow", "Wrist{S}": "{s}_wrist",
                  "Hand{S}": "{s}_hand"}),
    },
    # Azure Kinect body tracking (k4abt: PELVIS, SPINE_NAVEL, SPINE_CHEST, CLAVICLE_LEFT, HIP_LEFT,
    # ...; exporters write them as the SDK does or in camel case, SpineNavel, ClavicleLeft). HAND is
    # the palm, HANDTIP, THUMB and the face's NOSE / EYE / EAR joints are no SMPL joint.
    "azure_kinect": {
        "PELVIS": "pelvis", "SPINE_NAVEL": "spine2", "SPINE_CHEST": "spine3", "NECK": "neck", "HEAD": "head",
        "SpineNavel": "spine2", "SpineChest": "spine3",
        **_sided({f"{part}{sep}{{S}}": f"{{s}}_{smpl}" for sep in ("_", "") for part, smpl in (
            ("CLAVICLE", "collar"), ("SHOULDER", "shoulder"), ("ELBOW", "elbow"), ("WRIST", "wrist"),
            ("HAND", "hand"), ("HIP", "hip"), ("KNEE", "knee"), ("ANKLE", "ankle"), ("FOOT", "foot"))}),
    },
    # OpenSim models' bodies as OpenSim-to-BVH converters name the joints (Rajagopal 2015,
    # gait2392, full-body models): a body's joint sits where it hangs from its parent, so femur_r
    # is the hip and tibia_r the knee; talus_r the ankle, calcn_r (the subtalar joint) folds into
    # it, toes_r the ball of the foot; the torso, one body from the lumbar joint up, is the spine
    # (head and neck with it); humerus_r the shoulder, ulna_r the elbow (radius_r folds into it),
    # hand_r the wrist.
    "opensim": {
        "pelvis": "pelvis", "torso": "spine1", "neck": "neck", "head": "head",
        **_sided({"femur_{c}": "{s}_hip", "tibia_{c}": "{s}_knee", "talus_{c}": "{s}_ankle", "toes_{c}": "{s}_foot",
                  "scapula_{c}": "{s}_collar", "humerus_{c}": "{s}_shoulder", "ulna_{c}": "{s}_elbow",
                  "hand_{c}": "{s}_wrist"}),
    },
    # H-Anim (ISO/IEC 19774; X3D humanoids and their BVH exports): HumanoidRoot (2.0's
    # humanoid_root), from which sacroiliac (the hips) and vl5 (the spine) hang, is the pelvis; the
    # vertebrae vl5 / vt10 / vt1, the neck vc7 (LOA1's only neck joint vc4), skullbase the head;
    # 2.0's talocrural and radiocarpal are 1.1's ankle and wrist.
    "hanim": {
        "HumanoidRoot": "pelvis", "humanoid_root": "pelvis", "vl5": "spine1", "vt10": "spine2", "vt1": "spine3",
        "vc7": "neck", "vc4": "neck", "skullbase": "head",
        **_sided({"{c}_hip": "{s}_hip", "{c}_knee": "{s}_knee", "{c}_ankle": "{s}_ankle",
                  "{c}_talocrural": "{s}_ankle", "{c}_metatarsal": "{s}_foot", "{c}_sternoclavicular": "{s}_collar",
                  "{c}_shoulder": "{s}_shoulder", "{c}_elbow": "{s}_elbow", "{c}_wrist": "{s}_wrist",
                  "{c}_radiocarpal": "{s}_wrist", "{c}_middle1": "{s}_hand"}),
    },
    # Roblox's R15 avatar parts (LowerTorso under HumanoidRootPart, UpperTorso, LeftUpperLeg, ...):
    # a part's joint is its Motor6D, where it hangs from its parent, so UpperTorso turns at the
    # waist and Head at the neck.
    "roblox_r15": {
        "LowerTorso": "pelvis", "UpperTorso": "spine1", "Head": "neck",
        **_sided({"{S}UpperLeg": "{s}_hip", "{S}LowerLeg": "{s}_knee", "{S}Foot": "{s}_ankle",
                  "{S}UpperArm": "{s}_shoulder", "{S}LowerArm": "{s}_elbow", "{S}Hand": "{s}_wrist"}),
    },
}
"""Convention name -> {BVH joint name: SMPL joint name}. Where two tables match a rig equally
well the one listed first wins."""

_PREFIX = re.compile(r"^(mixamorig\d*[:_]|[A-Za-z0-9_ ]+:|[mf]_avg_|bip\d+[ _]|(j_)?bip_(?=[clr]_)|(def|org)-|hanim_)",
                     re.IGNORECASE)
"""Rig prefixes cut before matching: Mixamo's, a namespace, SMPL exporters' m_avg_, 3ds Max
Biped's Bip01 / Bip001 / Bip002 (space or underscore), VRoid's J_Bip_ (before C_ / L_ / R_),
Rigify's DEF- / ORG-, X3D's hanim_ (hanim_l_hip)."""


_PATH = re.compile(r"^.*[:|](?=.)")
"""Maya's nesting: namespaces within namespaces (``mixamorig:mixamorig:Hips``) and DAG paths
(``Character1|mixamorig:Hips``) keep the last name only."""


def _cut_prefix(name: str) -> str:
    """``name`` without its namespaces and DAG path (:data:`_PATH`) and a rig prefix (:data:`_PREFIX`)."""
    return _PREFIX.sub("", _PATH.sub("", name.strip()))


_COPY = re.compile(r"\.\d{3}$")


def without_copy_suffix(names: list[str]) -> list[str]:
    """The names with Blender's copy suffix cut where three quarters of four or more joints share it
    (``mixamorig:Hips.001``, ``mixamorig:LeftUpLeg.001``: a rig renamed so as it was imported
    beside another); Rigify's numbered spine (spine.001 ... spine.006 among 50 bones) stays."""
    tails = [m.group(0) if (m := _COPY.search(n.strip())) else "" for n in names]
    top = max(set(tails), key=tails.count) if tails else ""
    if len(names) < 4 or not top or tails.count(top) * 4 < len(names) * 3:
        return list(names)
    return [n.strip()[:-len(top)] if t == top else n for n, t in zip(names, tails)]


def without_namespace(names: list[str]) -> list[str]:
    """The names with a namespace they share cut off: ``Character1_Hips``, ``Character1_LeftUpLeg``,
    ... (Maya's HumanIK) -> ``Hips``, ``LeftUpLeg``, ...; a prefix up to its last ``_``, ``-`` or
    ``.``, on rigs of four joints or more, shared by every joint, or by half of them where no other
    prefix is as common (MASS's HumanIK rig beside its ``L_Radius_RIGMESH`` mesh joints); others as
    they are."""
    if len(names) < 4:
        return list(names)
    clean = [n.strip() for n in names]
    firsts = [m.group(0) for n in clean if (m := re.match(r"[^_.-]{3,}[_.-]", n))]
    counts = sorted(((firsts.count(t), t) for t in set(firsts)), reverse=True)
    top = counts[0][1] if counts else ""
    tie = len(counts) > 1 and counts[1][0] == counts[0][0]
    share = [n for n in clean if top and n.startswith(top)]
    if len(share) < len(clean) and (tie or len(share) * 2 < len(clean) or _side_and_part(top)[0] is not None):
        share = clean  # a prefix most joints do not share, or a side ("Left_"): only one they all share
    common = os.path.commonprefix(share)
    cut = max(common.rfind(c) for c in "_-.") + 1
    if cut <= 1 or any(len(n) <= cut for n in share):
        return list(names)
    return [n[cut:] if n.startswith(common[:cut]) else n for n in clean]


_NO_SUFFIX = {"l", "r", "left", "right", "end", "nub", "site", "twist", "roll"}


def _without_suffix(names: list[str]) -> list[str]:
    """The names with a suffix most of them share cut off: DeepMotion's ``l_upleg_JNT``,
    ``hips_JNT``, ... (its ``root`` has none) -> ``l_upleg``, ``hips``; a word of two letters or more
    after the last ``_``, ``-`` or ``.``, on at least half of four or more joints, never a side (``.L``)
    or a number (``.001``)."""
    if len(names) < 4:
        return list(names)
    tails = [re.split(r"[_.-]", n.strip())[-1] if re.search(r"[_.-]", n.strip()) else "" for n in names]
    words = [t for t in tails if len(t) >= 2 and t.isalpha() and t.lower() not in _NO_SUFFIX]
    if not words:
        return list(names)
    top = max(set(words), key=words.count)
    if words.count(top) * 2 < len(names):
        return list(names)
    return [n.strip()[:-len(top) - 1] if t == top and len(n.strip()) > len(top) + 1 else n for n, t in zip(names, tails)]


def normalize_name(name: str) -> str:
    """Strip a rig prefix (``mixamorig:``, ``Character1:``, ``Bip001 ``, ``J_Bip_``) and lower-case."""
    return _cut_prefix(name).lower()


_SIDES = (re.compile(r"(left|right)", re.IGNORECASE),  # the word, anywhere
          re.compile(r"(?:^|(?<=[_.\s-]))([LlRr])(?=$|[_.\s-])"),  # a lone L/R: "Thigh.L", "L_Hip"
          re.compile(r"^([LlRr])(?=[A-Z])"),  # a leading one: "LThigh", "lShin"
          re.compile(r"(?<=[a-z])([LR])$"))  # a trailing capital after a word: "ThighL", "UpperArmR"
"""Where a joint name says its side, strongest first."""
_SKIP = {"end", "nub", "site", "twist", "roll", "top", "tip", "eye", "jaw", "tongue", "ear", "breast", "hair",
         "prop", "weapon", "ik", "target", "pole", "null", "helper", "ctrl", "fk", "mch", "dummy"}
"""Words of joints that are no body joint (or not one SMPL has): end sites, twist bones, face, rig helpers."""


def _words(name: str) -> list[str]:
    """The words of a joint name, lower case: "HeadTop_End" -> head, top, end."""
    return [w.lower() for w in re.findall(r"[A-Z]?[a-z]+|[A-Z]+(?![a-z])|\d+", name)]


_PARTS: tuple[tuple[str, str], ...] = (  # (pattern on the side-less, separator-less lower-case name, SMPL part)
    (r"(up(per)?leg|legup(per)?|thigh|^hip$)", "hip"),  # a sided "Hip" too (AdvancedSkeleton's Hip_L)
    (r"(lo(w(er)?)?leg|leglo(w(er)?)?|shin|calf|knee|^leg$|^crus$|^legstretch$)", "knee"),  # MakeHuman's LoLeg, ARP's leg_stretch
    (r"(toe|ball)", "foot"),
    (r"(foot|ankle)", "ankle"),
    (r"(clavicle|collar|scapula|inshould)", "collar"),  # HMR-to-BVH's LInShould
    (r"(fore?arm|lo(w(er)?)?arm|armlo(w(er)?)?|elbow)", "elbow"),
    (r"(up(per)?arm|armup(per)?|shldr|^arm$|^armstretch$)", "shoulder"),  # Auto-Rig Pro's arm_stretch.l
    (r"^should(er)?\d*$", "shoulder?"),  # the collar where an arm joint hangs below it, else the shoulder
    # (ARKit's left_shoulder_1_joint, HMR-to-BVH's LShould)
    (r"(middle|mid)(finger)?(1|01|a|proximal)?$", "hand"),  # Unity's "Left Middle Proximal" too
    (r"^finger3proximal$", "hand"),  # Rokoko's newer rig: Finger1 the thumb ... Finger3 the middle finger
    (r"^(hand|wrist|handwrist)$", "wrist"),  # Meta's FullBody_LeftHandWrist
)
_TRUNK: tuple[tuple[str, str], ...] = (
    (r"^(hips?|pelvis)$", "pelvis"),
    # MMD's "Upper body", Human3.6M's Thorax too
    (r"(spine|abdomen|chest|torso|back|waist|belly|upperbody|thorax)", "spine"),
    (r"neck", "neck"),
    (r"^head$", "head"),
    (r"^face$", "head?"),  # FreeMoCap's Blender armature names its head bone "face": the head where none is
)


_CENTRE = re.compile(r"[_.](M|C|Mid|x)$")
"""A centre marker some rigs put where others put a side (AdvancedSkeleton's Head_M, Spine1_M;
Auto-Rig Pro's head.x)."""


def _side_and_part(base: str) -> tuple[str | None, str]:
    """A joint name without its rig prefix -> ("left"/"right"/None, the rest of it lower-cased
    without separators)."""
    base = _CENTRE.sub("", base)
    side = None
    for pattern in _SIDES:
        m = pattern.search(base)
        if m:
            side = "left" if m.group(1)[0] in "lL" else "right"
            base = base[:m.start()] + base[m.end():]
            break
    return side, re.sub(r"[_.\s:-]+", "", base).lower()


def fuzzy_map(names: list[str], parents: list[int] | np.ndarray) -> dict[str, str]:
    """{BVH joint: SMPL joint} guessed from the words in the joint names and the tree, for rigs no
    table covers ("Thigh.L", "LeftUpperLeg", "leg_upper_l", ...). Candidates for one SMPL joint:
    the one nearest the root wins; spine joints between the pelvis and the neck are spread over
    spine1..3 in order."""
    parents = list(int(p) for p in parents)
    depth = [0] * len(names)
    for i, p in enumerate(parents):
        depth[i] = depth[p] + 1 if p >= 0 else 0

    part: dict[int, str] = {}
    plain = set(names)
    for i, n in enumerate(_without_suffix(without_namespace(without_copy_suffix(names)))):
        if names[i].startswith("__") and names[i].lstrip("_") in plain:
            continue  # MakeHuman's helper above each joint (__UpLeg_L over UpLeg_L): the joint is the one
        base = _cut_prefix(n)
        side, rest = _side_and_part(base)
        if not rest or _SKIP.intersection(_words(base)):
            continue
        table = _PARTS if side else _TRUNK
        for pat, what in table:
            if re.search(pat, rest):
                part[i] = f"{side}_{what}" if side else what
                break
    for i, what in list(part.items()):  # a "leg" with a "knee" below it is the thigh (VRChat's "Left leg"),
        hip = what.replace("_knee", "_hip")  # where nothing else is (a knee-cap helper below a shin is no knee)
        if what.endswith("_knee") and hip not in part.values() \
                and any(part.get(j) == what and i in _ancestors(parents, j) for j in part if j != i):
            part[i] = hip
    if "head" in part.values():  # a face root beside (or below) a head is no head
        part = {i: w for i, w in part.items() if w != "head?"}
    part = {i: "head" if w == "head?" else w for i, w in part.items()}
    for i, what in list(part.items()):  # "Shoulder": the collar if an upper arm hangs below it
        if what.endswith("shoulder?"):
            side = what.split("_")[0]
            below = any(part.get(j) == f"{side}_shoulder" and i in _ancestors(parents, j) for j in part)
            part[i] = f"{side}_collar" if below else f"{side}_shoulder"
    spines = sorted((i for i, w in part.items() if w == "spine"), key=lambda i: depth[i])
    for i in spines:
        del part[i]
    if spines:
        k = len(spines)
        picks = {"spine1": spines[0]} if k == 1 else {"spine1": spines[0], "spine3": spines[-1]}
        if k >= 3:
            picks["spine2"] = spines[k // 2]
        for smpl, i in picks.items():
            part[i] = smpl
    if "pelvis" not in part.values() and names:
        # the joint both hips and the spine hang from (DeepMotion's hips_JNT under a floor-level
        # root), else the root
        named = {names[i]: w for i, w in part.items()}
        anc = _hips_ancestor(named, names, parents)
        roots = [i for i, p in enumerate(parents) if p < 0]
        part.setdefault(names.index(anc) if anc is not None else roots[0], "pelvis")
    out: dict[str, str] = {}
    for i in sorted(part, key=lambda i: depth[i]):
        if part[i] in JOINT_INDEX and part[i] not in out.values():
            out[names[i]] = part[i]
    return out


def detect_convention(names: list[str], source: str = "<memory>", parents: list[int] | np.ndarray | None = None
                      ) -> tuple[str, dict[str, str]]:
    """Pick the convention matching most joint names; returns (name, {bvh name: smpl name}).
    With ``parents``, a rig no table covers well is mapped by :func:`fuzzy_map` ("names"),
    when that finds clearly more. Errors name ``source``."""
    best, best_map = _best_map(names, parents)
    if "pelvis" not in best_map.values():
        raise PoseSourceError(f"{source}: no joint of this skeleton maps to SMPL's pelvis (joints: {names[:8]}...); "
                              "write a joint map file (--joint-map) naming the root")
    return best, best_map


def _best_map(names: list[str], parents: list[int] | np.ndarray | None) -> tuple[str, dict[str, str]]:
    """:func:`detect_convention`'s choice, which may lack the pelvis (a joint map file then names it)."""
    norm = {normalize_name(b): n for b, n in zip(without_namespace(without_copy_suffix(names)), names)}
    has_mixamo = any(n.lower().startswith("mixamorig") for n in names)
    best, best_score, best_map = "generic", -1, {}
    for conv, table in CONVENTIONS.items():
        matched = {norm[k.lower()]: v for k, v in table.items() if k.lower() in norm}
        if len(set(matched.values())) != len(matched):  # two BVH joints on one SMPL joint: keep the first
            seen: set[str] = set()
            matched = {k: v for k, v in matched.items() if not (v in seen or seen.add(v))}
        score = len(matched) + (100 if conv == "mixamo" and has_mixamo else 0) - 2 * _folded_trunk(matched, names, parents)
        if score > best_score:
            best, best_score, best_map = conv, score, matched
    if parents is not None and len(best_map) < 20 and not has_mixamo:
        guess = fuzzy_map(names, parents)
        if len(guess) >= len(best_map) + 3 and ("pelvis" in guess.values() or "pelvis" not in best_map.values()):
            best, best_map = "names", guess
    if parents is not None and "pelvis" not in best_map.values():
        root = _hips_ancestor(best_map, names, parents)
        if root is not None:
            best_map = {**best_map, root: "pelvis"}
    if parents is not None:
        best_map = _spread_long_spine(best_map, names, parents)
    return best, best_map


def _spread_long_spine(matched: dict[str, str], names: list[str], parents) -> dict[str, str]:
    """A table's three spine joints moved over a rig's longer spine (HumanIK's Spine..Spine9): where
    three or more joints between spine1 and the neck are left unmapped, spine1, spine2 and spine3
    take the chain's first, middle and last joints, as the name fallback spreads them. Folded, the
    seven upper joints' bend was lost to the spine (a 40-degree bend came out 10.7 degrees on it)
    and piled up at the neck."""
    chain = _long_spine(matched, names, parents)
    if chain is None:
        return matched
    out = {b: v for b, v in matched.items() if v not in ("spine1", "spine2", "spine3")}
    out.update({names[chain[0]]: "spine1", names[chain[len(chain) // 2]]: "spine2", names[chain[-1]]: "spine3"})
    return out


def _long_spine(matched: dict[str, str], names: list[str], parents) -> list[int] | None:
    """The joints from the one ``matched`` takes for spine1 up to the one below its neck (indices),
    where three or more of them are unmapped (a spine longer than SMPL's); else None."""
    by_smpl = {v: b for b, v in matched.items()}
    if not all(k in by_smpl for k in ("spine1", "neck")):
        return None
    up = _ancestors(parents, names.index(by_smpl["neck"]))
    below = next((k for k, j in enumerate(up) if names[j] == by_smpl["spine1"]), None)
    if below is None:  # spine1 is no ancestor of the neck
        return None
    chain = up[:below + 1][::-1]  # spine1 up to the joint below the neck
    return chain if sum(names[j] not in matched for j in chain) >= 3 else None


def _ancestors(parents: list[int] | np.ndarray, i: int) -> list[int]:
    """The joints above joint ``i`` (indices), from its parent up to the root."""
    out, i = [], int(parents[i])
    while i >= 0:
        out.append(i)
        i = int(parents[i])
    return out


def _hips_ancestor(matched: dict[str, str], names: list[str], parents: list[int] | np.ndarray) -> str | None:
    """The unmapped joint both hips and the first spine joint hang from (the nearest such), for a
    rig whose pelvis has a name no table knows ("Root", "DEF-spine"): None unless the map has both
    hips and spine1 and the joint is not mapped already."""
    by_smpl = {v: b for b, v in matched.items()}
    if not all(k in by_smpl for k in ("left_hip", "right_hip", "spine1")):
        return None
    chains = [_ancestors(parents, names.index(by_smpl[k])) for k in ("left_hip", "right_hip", "spine1")]
    common = [i for i in chains[0] if all(i in c for c in chains[1:])]
    if not common or names[common[0]] in matched:
        return None
    return names[common[0]]


def _folded_trunk(matched: dict[str, str], names: list[str], parents: list[int] | np.ndarray | None) -> int:
    """How many of the joints between the root and the joint ``matched`` takes for the neck (for
    the head, when it maps no neck) it leaves unmapped (0 without ``parents`` or either). A spine
    joint folded into another bends the whole upper body, worse than a hand joint missed, so it
    costs a table two matches: a rig named like Mixamo's (Spine, Spine1, Spine2) whose hands have
    only an Index1 is not read as CMU's, and a table that knows no neck pays for the rig's neck it
    folds (Xsens' Neck under cmu_3dsmax's names)."""
    neck = next((b for b, smpl in matched.items() if smpl == "neck"), None) or \
        next((b for b, smpl in matched.items() if smpl == "head"), None)
    if parents is None or neck is None:
        return 0
    # a spine longer than SMPL's (HumanIK's Spine..Spine9, H-Anim's 17 vertebrae) is spread over
    # SMPL's three (:func:`_spread_long_spine`), not folded: only the joints off it count
    long = set(_long_spine(matched, names, parents) or ())
    return sum(names[i] not in matched and i not in long for i in _ancestors(parents, names.index(neck)))


_LIMB_PARTS = ("hip", "knee", "ankle", "foot", "collar", "shoulder", "elbow", "wrist", "hand")


def tree_contradictions(names: list[str], parents: list[int] | np.ndarray, joint_map: dict[str, str]
                        ) -> list[tuple[str, str]]:
    """(BVH joint, the mapped joint it hangs below) wherever the map contradicts the tree: SMPL's
    pelvis below any mapped joint (a joint map naming the head the pelvis), or a joint whose nearest
    mapped ancestor is a limb joint SMPL does not have above it (a right ankle below the left hip,
    the spine below a knee: names permuted by a converter). Trunk joints above a limb are not judged
    (rigs hang thighs from the spine, collars from the neck: 3ds Max Biped)."""
    from runtime.skeleton import PARENTS
    parents = [int(p) for p in parents]
    smpl_of = {names.index(b): JOINT_INDEX[s] for b, s in joint_map.items() if b in names and s in JOINT_INDEX}
    out = []
    for b, j in smpl_of.items():
        p = parents[b]
        while p >= 0 and p not in smpl_of:
            p = parents[p]
        if p >= 0 and PARENTS[j] < 0:  # the root below another joint
            out.append((names[b], names[p]))
            continue
        if p < 0 or not any(JOINT_NAMES[smpl_of[p]].endswith("_" + part) for part in _LIMB_PARTS):
            continue
        if smpl_of[p] not in _ancestors(PARENTS, j):
            out.append((names[b], names[p]))
    return out


def patched_joint_map(path: str | Path, names: list[str], source: str = "<memory>",
                      parents: np.ndarray | None = None, detect=None) -> tuple[str, dict[str, str]]:
    """(convention, map): the detected map with a user's JSON file laid over it
    (:func:`load_joint_map`): the file's entries win, a detected entry whose BVH joint the file
    names, or whose SMPL joint the file maps from another BVH joint, goes, and a BVH joint the file
    maps to null is dropped. So a file needs only what detection got wrong or missed; one that maps
    every joint replaces detection. The detected map is ``detect()`` (called once the file is read;
    the BVH reader's :func:`runtime.poses.retarget_tree.detect_joint_map`, what ``ngif motion
    inspect`` shows), or where it gives None the names' (:func:`detect_convention`'s, even without
    a pelvis: a file naming only the root keeps the rest of it)."""
    user = load_joint_map(path, names, require_pelvis=False)
    found = detect() if detect is not None else None
    convention, detected = found if found is not None else _best_map(names, parents)
    taken = {v for v in user.values() if v is not None}
    merged = {b: v for b, v in detected.items() if b not in user and v not in taken}
    kept = bool(merged)
    merged.update({b: v for b, v in user.items() if v is not None})
    if "pelvis" not in merged.values():
        raise PoseSourceError(f"{path}: no entry maps to 'pelvis', and detection found none ({source})")
    return (f"{convention} + joint-map file" if kept and convention else "joint-map file"), merged


def load_joint_map(path: str | Path, names: list[str], require_pelvis: bool = True) -> dict[str, str | None]:
    """A user's JSON joint map {BVH joint: SMPL joint, or null to leave that joint unmapped}; every
    entry is checked against both skeletons. ``require_pelvis``: the map must be complete enough to
    stand alone (map the pelvis, no nulls)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_bytes())
    except OSError as e:
        raise PoseSourceError(f"{path}: cannot read ({e.strerror})") from None
    except (ValueError, RecursionError) as e:  # bad JSON, bad UTF-8, nesting
        raise PoseSourceError(f"{path}: not a readable JSON joint map ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(raw, dict):
        raise PoseSourceError(f"{path}: expected a JSON object {{BVH joint: SMPL joint}}")
    out: dict[str, str] = {}
    for k, v in raw.items():
        if k not in names:
            raise PoseSourceError(f"{path}: {k[:40]!r}: no such joint in the BVH (has {', '.join(names[:6])}, ...)")
        if v is None and not require_pelvis:
            out[k] = None
            continue
        if not isinstance(v, str) or v not in JOINT_INDEX:
            raise PoseSourceError(f"{path}: {k!r}: {str(v)[:40]!r} is not an SMPL joint name")
        if v in out.values():
            raise PoseSourceError(f"{path}: {k!r}: SMPL joint {v!r} is already mapped")
        out[k] = v
    if require_pelvis and "pelvis" not in out.values():
        raise PoseSourceError(f"{path}: no entry maps to 'pelvis'")
    return out
