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


def without_namespace(names: list[str]) -> list[str]:
    """The names with a namespace every one of them shares cut off: ``Character1_Hips``,
    ``Character1_LeftUpLeg``, ... (Maya's HumanIK) -> ``Hips``, ``LeftUpLeg``, ...; a prefix up
    to its last ``_``, ``-`` or ``.``, on rigs of four joints or more; others as they are."""
    if len(names) < 4:
        return list(names)
    common = os.path.commonprefix([n.strip() for n in names])
    cut = max(common.rfind(c) for c in "_-.") + 1
    if cut <= 1 or any(len(n.strip()) <= cut for n in names):
        return list(names)
    return [n.strip()[cut:] for n in names]


def normalize_name(name: str) -> str:
    """Strip a rig namespace (``mixamorig:``, ``Character1:``) and lower-case."""
    return _PREFIX.sub("", name.strip()).lower()


_SIDES = (re.compile(r"(left|right)", re.IGNORECASE),  # the word, anywhere
          re.compile(r"(?:^|(?<=[_.\s-]))([LlRr])(?=$|[_.\s-])"),  # a lone L/R: "Thigh.L", "L_Hip"
          re.compile(r"^([LlRr])(?=[A-Z])"))  # a leading one: "LThigh", "lShin"
"""Where a joint name says its side, strongest first."""
_SKIP = {"end", "nub", "site", "twist", "roll", "top", "tip", "eye", "jaw", "tongue", "ear", "breast", "hair",
         "prop", "weapon", "ik", "target", "pole", "null", "helper", "ctrl", "fk", "mch"}
"""Words of joints that are no body joint (or not one SMPL has): end sites, twist bones, face, rig helpers."""


def _words(name: str) -> list[str]:
    """The words of a joint name, lower case: "HeadTop_End" -> head, top, end."""
    return [w.lower() for w in re.findall(r"[A-Z]?[a-z]+|[A-Z]+(?![a-z])|\d+", name)]


_PARTS: tuple[tuple[str, str], ...] = (  # (pattern on the side-less, separator-less lower-case name, SMPL part)
    (r"(up(per)?leg|legup(per)?|thigh)", "hip"),
    (r"(low(er)?leg|leglow(er)?|shin|calf|knee|^leg$|^crus$)", "knee"),
    (r"(toe|ball)", "foot"),
    (r"(foot|ankle)", "ankle"),
    (r"(clavicle|collar|scapula)", "collar"),
    (r"(fore?arm|low(er)?arm|armlow(er)?|elbow)", "elbow"),
    (r"(up(per)?arm|armup(per)?|shldr|^arm$)", "shoulder"),
    (r"^shoulder$", "shoulder?"),  # the collar where an arm joint hangs below it, else the shoulder
    (r"(middle|mid)(finger)?(1|01|a)?$", "hand"),
    (r"^(hand|wrist)$", "wrist"),
)
_TRUNK: tuple[tuple[str, str], ...] = (
    (r"^(hips?|pelvis)$", "pelvis"),
    (r"(spine|abdomen|chest|torso|back|waist|belly)", "spine"),
    (r"neck", "neck"),
    (r"^head$", "head"),
)


def _side_and_part(base: str) -> tuple[str | None, str]:
    """A joint name without its rig prefix -> ("left"/"right"/None, the rest of it lower-cased
    without separators)."""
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

    def ancestors(i: int):
        while parents[i] >= 0:
            i = parents[i]
            yield i

    part: dict[int, str] = {}
    for i, n in enumerate(without_namespace(names)):
        base = _PREFIX.sub("", n.strip())
        side, rest = _side_and_part(base)
        if not rest or _SKIP.intersection(_words(base)):
            continue
        table = _PARTS if side else _TRUNK
        for pat, what in table:
            if re.search(pat, rest):
                part[i] = f"{side}_{what}" if side else what
                break
    for i, what in list(part.items()):  # "Shoulder": the collar if an upper arm hangs below it
        if what.endswith("shoulder?"):
            side = what.split("_")[0]
            below = any(part.get(j) == f"{side}_shoulder" and i in ancestors(j) for j in part)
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
    if "pelvis" not in part.values() and names:  # the root stands for the pelvis
        roots = [i for i, p in enumerate(parents) if p < 0]
        part.setdefault(roots[0], "pelvis")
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
    norm = {normalize_name(b): n for b, n in zip(without_namespace(names), names)}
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
        if len(guess) >= len(best_map) + 3 and "pelvis" in guess.values():
            best, best_map = "names", guess
    if "pelvis" not in best_map.values():
        raise PoseSourceError(f"{source}: no joint of this skeleton maps to SMPL's pelvis (joints: {names[:8]}...); "
                              "write a joint map file (--joint-map) naming the root")
    return best, best_map


def _folded_trunk(matched: dict[str, str], names: list[str], parents: list[int] | np.ndarray | None) -> int:
    """How many of the joints between the root and the joint ``matched`` takes for the neck it
    leaves unmapped (0 without ``parents`` or a neck). A spine joint folded into another bends the
    whole upper body, worse than a hand joint missed, so it costs a table two matches: a rig named
    like Mixamo's (Spine, Spine1, Spine2) whose hands have only an Index1 is not read as CMU's."""
    neck = next((b for b, smpl in matched.items() if smpl == "neck"), None)
    if parents is None or neck is None:
        return 0
    index = {n: i for i, n in enumerate(names)}
    folded, i = 0, int(parents[index[neck]])
    while i >= 0:
        folded += names[i] not in matched
        i = int(parents[i])
    return folded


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
