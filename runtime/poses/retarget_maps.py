"""Joint maps from common BVH skeleton conventions onto SMPL's 24 joints, written once as data.

Keys are BVH joint names (matched case-insensitively, after stripping a rig prefix such as
``mixamorig:``); values are SMPL joint names from ``runtime.skeleton``. BVH joints not listed
fold into their nearest mapped ancestor; SMPL joints no BVH joint maps to keep identity.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

from runtime.poses.frame import PoseSourceError
from runtime.skeleton import JOINT_INDEX


def _sided(pairs: dict[str, str]) -> dict[str, str]:
    """Expand ``{"{S}Arm": "{s}_shoulder"}`` to both sides (S = Left/Right, s = left/right, L/R as {C})."""
    out: dict[str, str] = {}
    for k, v in pairs.items():
        for S, s, C in (("Left", "left", "L"), ("Right", "right", "R")):
            out[k.format(S=S, C=C, s=s)] = v.format(s=s)
    return out


CONVENTIONS: dict[str, dict[str, str]] = {
    # CMU in B. Hahne's MotionBuilder-friendly conversion (the bundled walk).
    "cmu_mb": {
        "Hips": "pelvis", "LowerBack": "spine1", "Spine": "spine2", "Spine1": "spine3",
        "Neck": "neck", "Head": "head",
        **_sided({"{S}UpLeg": "{s}_hip", "{S}Leg": "{s}_knee", "{S}Foot": "{s}_ankle",
                  "{S}ToeBase": "{s}_foot", "{S}Shoulder": "{s}_collar", "{S}Arm": "{s}_shoulder",
                  "{S}ForeArm": "{s}_elbow", "{S}Hand": "{s}_wrist", "{S}HandIndex1": "{s}_hand"}),
    },
    # CMU in the 3dsMax-friendly conversion.
    "cmu_3dsmax": {
        "Hips": "pelvis", "lowerback": "spine1", "Chest": "spine2", "Chest2": "spine3",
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
    # 3ds Max Biped ("Bip01 L Thigh"; the "Bip01 " prefix is stripped).
    "biped": {
        "Pelvis": "pelvis", "Spine": "spine1", "Spine1": "spine2", "Spine2": "spine3", "Neck": "neck", "Head": "head",
        **_sided({"{C} Thigh": "{s}_hip", "{C} Calf": "{s}_knee", "{C} Foot": "{s}_ankle", "{C} Toe0": "{s}_foot",
                  "{C} Clavicle": "{s}_collar", "{C} UpperArm": "{s}_shoulder", "{C} Forearm": "{s}_elbow",
                  "{C} Hand": "{s}_wrist", "{C} Finger2": "{s}_hand"}),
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
}
"""Convention name -> {BVH joint name: SMPL joint name}."""

_PREFIX = re.compile(r"^(mixamorig\d*[:_]|[A-Za-z0-9_ ]+:|[mf]_avg_|bip0?1[ _])", re.IGNORECASE)


def normalize_name(name: str) -> str:
    """Strip a rig namespace (``mixamorig:``, ``Character1:``) and lower-case."""
    return _PREFIX.sub("", name.strip()).lower()


def detect_convention(names: list[str], source: str = "<memory>") -> tuple[str, dict[str, str]]:
    """Pick the convention matching most joint names; returns (name, {bvh name: smpl name}).
    Errors name ``source``."""
    norm = {normalize_name(n): n for n in names}
    has_mixamo = any(n.lower().startswith("mixamorig") for n in names)
    best, best_score, best_map = "generic", -1, {}
    for conv, table in CONVENTIONS.items():
        matched = {norm[k.lower()]: v for k, v in table.items() if k.lower() in norm}
        if len(set(matched.values())) != len(matched):  # two BVH joints on one SMPL joint: keep the first
            seen: set[str] = set()
            matched = {k: v for k, v in matched.items() if not (v in seen or seen.add(v))}
        score = len(matched) + (100 if conv == "mixamo" and has_mixamo else 0)
        if score > best_score:
            best, best_score, best_map = conv, score, matched
    if "pelvis" not in best_map.values():
        raise PoseSourceError(f"{source}: no joint of this skeleton maps to SMPL's pelvis (joints: {names[:8]}...); "
                              "write a joint map file (--joint-map) naming the root")
    return best, best_map


def load_joint_map(path: str | Path, names: list[str]) -> dict[str, str]:
    """A user's JSON joint map {BVH joint: SMPL joint}; every entry is checked against both skeletons."""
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
        if not isinstance(v, str) or v not in JOINT_INDEX:
            raise PoseSourceError(f"{path}: {k!r}: {str(v)[:40]!r} is not an SMPL joint name")
        if v in out.values():
            raise PoseSourceError(f"{path}: {k!r}: SMPL joint {v!r} is already mapped")
        out[k] = v
    if "pelvis" not in out.values():
        raise PoseSourceError(f"{path}: no entry maps to 'pelvis'")
    return out
