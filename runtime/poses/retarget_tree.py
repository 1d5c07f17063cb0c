"""Joint maps from the skeleton's shape, for rigs whose joint names say nothing (``bone07``), are in
a language no table knows (``Cadera``, ``IzqUpLeg``), contradict the tree, or name the sides the
other way round from the skeleton.

A humanoid's tree has two hubs: the pelvis, where two legs hang, and the chest, where two arms hang
and the neck goes on. Joints at one place (bones of no length, CMU's LHipJoint at the hips) count
as one hub. Each hub has a pair of child branches about as long as each other and long against the
whole skeleton; the pelvis is the hub above the other, and its limbs point away from the chest (a
quadruped's hang across its spine). Along a limb the joints are told apart by bone lengths, which
no rest pose changes, and by the motion: the thigh and the shin (the upper arm and the forearm)
are the two straight runs that span the most of the limb at about the ratio people have; the knee
and the elbow move against the hub where the hip and the shoulder stay put; the foot turns off the
shin; the fingers branch off the wrist. The neck is the chest's other branch that rises highest.
Left is told from right by the motion too: the toes point forward (else the bent knees do), and
the left leg lies on the side of up x forward. What does not fit a humanoid (a hand on its own, a
quadruped, a set of trackers, limbs of different lengths left and right) gives no map (None), and
the names decide.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from runtime.poses.bvh import BvhMotion
from runtime.poses.frame import PoseSourceError, PoseSourceWarning
from runtime.poses.retarget_maps import _ancestors, _best_map, detect_convention, tree_contradictions
from runtime.skeleton import mirror_name

SAMPLE_FRAMES = 200
"""Frames of the motion looked at (spread over it)."""
STRONG_NAMES = 20
"""A map from the names with at least this many SMPL joints, none of them against the tree, is
kept without reading the tree."""
MAX_LIMB = 24
"""Joints a limb's chain may have: a longer one is no humanoid's limb (a tail, a chain of hair; the longest arm
seen, collar to fingertip with twist joints and metacarpals, has 14)."""
_BRANCHES = 6
"""A hub's longest branches that may be its limbs..."""
_PAIRS = 48
"""...and the longest pairs of them over the whole tree."""

_THIGH_SHIN = 0.95
"""Thigh length over shin length a leg is matched to (SMPL's 0.93, CMU's 0.74-0.96, Mixamo's 1.0)."""
_UPPER_FORE = 1.3
"""Upper arm over forearm an arm is matched to (SMPL's 1.05, CMU's 1.4-1.9, people about 1.27)."""
_STRAIGHT = np.radians(25.0)
"""A joint inside a thigh, shin, upper arm or forearm (a twist joint) bends less than this in the motion..."""
_ALIGNED = np.radians(10.0)
"""...and less than this in the rest pose."""
_INSIDE_COST = {False: 0.3, True: 0.2, None: 0.2}
"""What a joint inside a long bone costs a limb's reading: one that bends in the motion (a real
joint taken for a twist joint), one that stays straight in it (a twist joint, rarer than a collar
or a hand bone beside the arm), one in a motion too short to tell."""


@dataclass(frozen=True)
class TreeMap:
    """What :func:`tree_map` found."""

    joint_map: dict[str, str]
    """{BVH joint: SMPL joint}."""
    sides_from: str
    """What told left from right over the motion's frames: "toes" or "knees"."""
    sides_margin: float
    """How clearly, 0-1: the mean of the poses' votes (+1 or -1 each; the weaker of the legs' and the
    arms'), so (1 + margin) / 2 of the poses agree."""


class _Tree:
    """The joints, their bone lengths, End Sites and reaches."""

    def __init__(self, motion: BvhMotion) -> None:
        self.n = n = len(motion.joints)
        self.parents = [j.parent for j in motion.joints]
        self.length = np.array([0.0 if j.parent < 0 else float(np.linalg.norm(j.offset)) for j in motion.joints])
        self.end = np.array([0.0 if j.end_site is None else float(np.linalg.norm(j.end_site)) for j in motion.joints])
        self.children: list[list[int]] = [[] for _ in range(n)]
        for i, p in enumerate(self.parents):
            if p >= 0:
                self.children[p].append(i)
        self.tiny = 1e-4 * max(float(self.length.sum() + self.end.sum()), 1e-12)
        # bones of no length join their parent's hub (CMU's LHipJoint, LeftShoulder at the hips, the chest)
        self.hub = list(range(n))
        for i, p in enumerate(self.parents):  # parents come first in a BVH
            if p >= 0 and self.length[i] <= self.tiny:
                self.hub[i] = self.hub[p]
        self.members: dict[int, list[int]] = {}
        for i, h in enumerate(self.hub):
            self.members.setdefault(h, []).append(i)
        # down[i]: the farthest tip (End Site or leaf) below i, from i
        self.down = self.end.copy()
        for i in range(n - 1, -1, -1):
            for c in self.children[i]:
                self.down[i] = max(self.down[i], self.length[c] + self.down[c])

    def branches(self, h: int) -> list[tuple[int, float]]:
        """The child branches of hub ``h`` (its joints' children off the hub): (child, reach from the hub)."""
        return [(c, self.length[c] + self.down[c]) for m in self.members[h]
                for c in self.children[m] if self.hub[c] != h]

    def tip(self, i: int) -> int:
        """The joint at the end of the farthest path down from ``i``."""
        while self.children[i]:
            i = max(self.children[i], key=lambda c: self.length[c] + self.down[c])
        return i

    def ancestry(self, i: int) -> list[int]:
        """``i`` and the joints above it, up to the root."""
        return [i, *_ancestors(self.parents, i)]

    def lca(self, *joints: int) -> int:
        """The deepest joint all of ``joints`` hang below (or are)."""
        chains = [self.ancestry(j) for j in joints]
        return next(i for i in chains[0] if all(i in c for c in chains[1:]))

    def chain(self, top: int, bottom: int) -> list[int]:
        """The joints below ``top`` down to ``bottom`` (a descendant), top first."""
        up = self.ancestry(bottom)
        return up[:up.index(top)][::-1]


@dataclass
class _Sample:
    """Joint positions over the rest pose (index 0) and the sampled frames, and what they show."""

    pos: np.ndarray
    """(F, J, 3): the rest pose, then the frames."""
    rot: np.ndarray
    """(F, J, 3, 3) world rotations (identity in the rest pose)."""
    tips: dict[int, np.ndarray]
    """Leaves' End Sites, (F, 3)."""

    def bend(self, prev: np.ndarray, at: int, nxt: np.ndarray) -> np.ndarray:
        """(F,) angle at joint ``at`` between the way in from ``prev`` and the way out to ``nxt`` (F, 3)."""
        a, b = self.pos[:, at] - prev, nxt - self.pos[:, at]
        cos = (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
        return np.arccos(np.clip(cos, -1.0, 1.0))

    def mobility(self, hub: int, j: int) -> float:
        """How far joint ``j`` moves about in the hub's frame over the motion (the rest pose left out)."""
        if self.pos.shape[0] < 3:
            return 0.0
        local = np.einsum("nji,nj->ni", self.rot[1:, hub], self.pos[1:, j] - self.pos[1:, hub])
        return float(np.sqrt(local.var(0).sum()))


def _points(s: _Sample, top: int, chain: list[int]) -> list[np.ndarray]:
    """(F, 3) positions of the hub ``top``, the chain's joints and the last one's End Site tip."""
    pts = [s.pos[:, top]] + [s.pos[:, j] for j in chain]
    if chain[-1] in s.tips:
        pts.append(s.tips[chain[-1]])
    return pts


def _bends(s: _Sample, top: int, chain: list[int]) -> list[np.ndarray | None]:
    """Per chain joint, (F,) its bend between the nearest distinct points before and after it
    (None at the chain's end or where there is none)."""
    pts = _points(s, top, chain)
    size = max(float(np.linalg.norm(pts[-1][0] - pts[0][0])), 1e-12)
    gap = [float(np.linalg.norm(pts[k + 1][0] - pts[k][0])) > 1e-4 * size for k in range(len(pts) - 1)]
    out: list[np.ndarray | None] = []
    for k in range(1, len(chain) + 1):
        before = next((q for q in range(k - 1, -1, -1) if gap[q]), None)
        after = next((q for q in range(k, len(pts) - 1) if gap[q]), None)
        out.append(None if before is None or after is None else s.bend(pts[before], chain[k - 1], pts[after + 1]))
    return out


def _limb(tree: _Tree, s: _Sample, top: int, chain: list[int], ratio: float, names: tuple[str, str, str],
          before: str, after: str) -> dict[str, int] | None:
    """The three joints of a limb on ``chain`` (from below hub ``top`` to a tip): (hip, knee, ankle)
    or (shoulder, elbow, wrist), and the joints before and after them (collar; foot, hand)."""
    if len(chain) > MAX_LIMB:
        return None
    bends = _bends(s, top, chain)
    cum = np.concatenate([[0.0], np.cumsum(tree.length[chain])])  # cum[k + 1]: from the top to chain[k]
    run = lambda a, b: float(cum[b + 1] - cum[a + 1])  # noqa: E731
    total = float(cum[-1]) + tree.end[chain[-1]]
    moving = s.pos.shape[0] > 10
    mob = [s.mobility(top, j) for j in chain]
    # a joint inside a long bone (a twist joint) lies on it in the rest pose and bends little after
    # (a joint of no length, a helper on the knee's point, is no bend of its own)
    straight = [b is None or tree.length[j] <= tree.tiny or (b[0] < _ALIGNED and float(np.percentile(b, 90)) < _STRAIGHT)
                for j, b in zip(chain, bends)]
    twisty = [None if b is None or not moving else bool(np.percentile(b, 90) < np.radians(3)) for b in bends]
    best, pick = -np.inf, None
    n = len(chain)
    # of joints on one point, the one below when it turns all the other does (Mixamo's LeftArm on a
    # LeftShoulder of no length), not CMU's LeftFingerBase under the LeftHand that the thumb hangs from
    deeper = [k + 1 < n and tree.length[chain[k + 1]] <= tree.tiny and len(tree.children[chain[k]]) == 1
              for k in range(n)]
    # a joint on the point of the run's end (the knee above a helper of no length) is not inside it
    until = list(range(n))
    for k in range(n - 2, -1, -1):
        if tree.length[chain[k + 1]] <= tree.tiny:
            until[k] = until[k + 1]
    inside = lambda lo, hi: [k for k in range(lo + 1, hi) if until[k] < hi]  # noqa: E731
    for a in range(n):
        if deeper[a]:
            continue
        for b in range(a + 1, n):
            one = run(a, b)
            if deeper[b] or one <= 0.1 * total or not all(straight[k] for k in inside(a, b)):
                continue
            for c in range(b + 1, n):
                two = run(b, c)
                if deeper[c] or two <= 0.1 * total or not all(straight[k] for k in inside(b, c)):
                    continue
                r = one / two
                if not 0.5 < r < 2.5:
                    continue
                rest = total - run(-1, c)  # beyond the third joint: the foot, the hand
                if rest > 1.2 * two or run(-1, a) > 1.5 * one:
                    continue
                score = (one + two) / total - 0.5 * abs(np.log(r / ratio))
                # a joint inside a long bone is a twist joint, rarer than a collar or a hand bone
                # beside it; one that bends in the motion is no twist joint
                score -= sum(_INSIDE_COST[twisty[k]] for k in (*inside(a, b), *inside(b, c))
                             if tree.length[chain[k]] > tree.tiny)
                if moving and mob[b] > 0.02 * total:
                    # the knee (elbow) moves about the hub; the hip (shoulder) stays where it is
                    score += 0.3 if mob[b] > 2.0 * mob[a] else 0.0
                if bends[b] is not None and float(np.percentile(bends[b], 90)) > np.radians(10):
                    score += 0.1  # the middle joint bends in the motion
                if after == "foot" and rest > tree.tiny and bends[c] is not None:
                    score += 0.2 if float(np.median(bends[c])) > np.radians(35) else -0.2  # the foot turns off the shin
                if after == "hand" and sum(1 for k in tree.children[chain[c]]
                                           if tree.length[k] + tree.down[k] > 0.15 * one) >= 2:
                    score += 0.3  # the fingers branch off the wrist
                if score > best:
                    best, pick = score, (a, b, c)
    if pick is None or best < 0.3:
        return None
    a, b, c = pick
    out = dict(zip(names, (chain[a], chain[b], chain[c])))
    if before and a > 0:
        out[before] = chain[a - 1]
    if c + 1 < n:
        beyond = chain[c + 1:]
        if after == "hand":
            beyond = _middle_finger(tree, s, chain[c]) or beyond
        # the ball of the foot (the knuckles of the hand): the joint beyond the ankle (wrist) nearest
        # the place SMPL's is along the way to the toes' (fingers') tip; Meta's subtalar joint lies
        # between the ankle and the ball, CMU's finger base at the wrist
        out[after] = _along(s, chain[c], beyond, 0.72 if after == "foot" else 0.45)
    return out


def _middle_finger(tree: _Tree, s: _Sample, wrist: int) -> list[int] | None:
    """The joints from below ``wrist`` to the tip of the middle finger: the finger whose knuckle
    lies nearest the knuckles' mean (None without two fingers)."""
    kids = [k for k in tree.children[wrist] if tree.length[k] + tree.down[k] > tree.tiny]
    if len(kids) < 2:
        return None
    chains = [tree.chain(wrist, tree.tip(k)) for k in kids]
    if len(kids) == 2:  # a thumb and the fingers (CMU's): the longer
        return max(chains, key=lambda ch: tree.length[ch[0]] + tree.down[ch[0]])
    knuckles = [s.pos[:, _along(s, wrist, ch, 0.45)] for ch in chains]
    mean = np.mean(knuckles, axis=0)
    return min(zip(chains, knuckles), key=lambda t: float(np.median(np.linalg.norm(t[1] - mean, axis=-1))))[0]


def _along(s: _Sample, start: int, chain: list[int], share: float) -> int:
    """The joint of ``chain`` nearest ``share`` of the way from joint ``start`` to the chain's tip
    (straight-line distances, median over the motion)."""
    d = lambda x: float(np.median(np.linalg.norm(x - s.pos[:, start], axis=-1)))  # noqa: E731
    tip = d(_tip(s, chain))
    return min(chain, key=lambda j: abs(d(s.pos[:, j]) - share * tip))


def _tip(s: _Sample, chain: list[int]) -> np.ndarray:
    """(F, 3) where ``chain`` ends: its last joint's End Site, else the joint."""
    return s.tips.get(chain[-1], s.pos[:, chain[-1]])


def _head(tree: _Tree, s: _Sample, chain: list[int], chest: int, up: np.ndarray) -> dict[str, int]:
    """neck and head on ``chain``, the joints from above the chest hub to a tip of the head: the
    neck first; the head where the chain fans out (eyes, jaw, face), else its highest joint above
    the chest over the motion (a ponytail or a jaw below it is no head), or the one below that where
    it is a joint at the top of the head (Mixamo's HeadTop_End, Rokoko's HeadTip: a leaf whose bone
    is half as long again as the one before)."""
    if len(chain) == 1:
        return {"head": chain[0]}
    head = next((j for j in chain[1:] if len(tree.children[j]) >= 2), None)
    if head is None:
        rise = [float(np.median(((s.pos[:, j] - s.pos[:, chest]) * up).sum(-1))) for j in chain]
        k = 1 + int(np.argmax(rise[1:]))
        j = chain[k]
        top = not tree.children[j] and tree.length[j] >= 1.5 * tree.length[chain[k - 1]]
        head = chain[k - 1] if top and k > 1 else j
    return {"neck": chain[0], "head": head}


def _pairs(tree: _Tree) -> list[tuple[int, tuple[int, int], float, float]]:
    """(hub, (two of its child branches), the shorter one's reach, shorter over longer) for two
    child branches of a hub that reach within a fifth of each other and at least a fifth of the
    longest path down from the root: the :data:`_PAIRS` longest."""
    scale = tree.down[0]
    out = []
    for h in sorted(set(tree.hub)):
        br = sorted(((c, r) for c, r in tree.branches(h) if r >= 0.2 * scale), key=lambda t: -t[1])[:_BRANCHES]
        for i in range(len(br)):
            for j in range(i + 1, len(br)):
                (c1, r1), (c2, r2) = br[i], br[j]
                if min(r1, r2) >= 0.8 * max(r1, r2):
                    out.append((h, (c1, c2), min(r1, r2), min(r1, r2) / max(r1, r2)))
    return sorted(out, key=lambda t: -t[2])[:_PAIRS]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _away(s: _Sample, hub: int, tips: list[int], other: int) -> float:
    """How the limbs from ``hub`` to ``tips`` point against the way to the ``other`` hub: the mean
    cosine (-1: straight away from it), the rest pose's or the motion's median, whichever is lower
    (a rest pose may be nonsense, as LAFAN1's; a clip may crawl or sit the whole time)."""
    toward = _unit(s.pos[:, other] - s.pos[:, hub])
    cos = np.mean([(_unit(_tip(s, [t]) - s.pos[:, hub]) * toward).sum(-1) for t in tips], axis=0)
    return float(min(cos[0], np.median(cos[1:]) if len(cos) > 1 else cos[0]))


def _sample(motion: BvhMotion, joints: list[int]) -> _Sample:
    N = motion.num_frames
    idx = np.unique(np.linspace(0, N - 1, min(SAMPLE_FRAMES, N)).astype(int))
    rot, pos = motion.global_transforms(motion.frames[idx], joints=joints)
    J = len(motion.joints)
    P = np.zeros((len(idx) + 1, J, 3))
    R = np.broadcast_to(np.eye(3), (len(idx) + 1, J, 3, 3)).copy()
    P[0] = motion.rest_positions()
    P[1:, joints] = pos
    R[1:, joints] = rot
    tips = {j: P[:, j] + np.einsum("nij,j->ni", R[:, j], motion.joints[j].end_site)
            for j in joints if motion.joints[j].end_site is not None}
    return _Sample(P, R, tips)


def tree_map(motion: BvhMotion, why: list[str] | None = None) -> TreeMap | None:
    """The SMPL joint map of a humanoid ``motion`` read from its tree, bone lengths and motion
    (the module's docstring); None where the skeleton is not a humanoid's or left and right
    cannot be told, and then ``why`` (a list) gets the reason."""
    why = [] if why is None else why
    if len(motion.joints) < 9 or motion.num_frames < 1:  # (the parser allows 1,024 joints at most)
        why.append(f"{len(motion.joints)} joints")
        return None
    tree = _Tree(motion)
    s = _sample(motion, list(range(tree.n)))
    pairs = _pairs(tree)
    # two hubs, the chest in neither leg and the legs not below the chest, the legs pointing away
    # from the chest (a quadruped's hang across its spine; a rig rooted at its chest would otherwise
    # be read upside down, its arms for legs): the longest such pairs
    best = None
    for hp, bp, rp, sp in pairs:
        for hc, bc, rc, sc in pairs:
            above = tree.ancestry(hc)
            if hc == hp or any(b in above for b in bp) or hc in tree.ancestry(hp):
                continue  # the chest in a leg, or the legs below the chest
            score = min(rp, rc) + 0.05 * tree.down[0] * (sp + sc)  # the longest, then the most alike
            if (best is None or score > best[0]) and _away(s, hp, [tree.tip(c) for c in bp], hc) < -0.5:
                best = (score, hp, bp, hc, bc)
    if best is None:
        why.append("no two hubs with a pair of limbs each, the legs below the arms and pointing away from them")
        return None
    _, pelvis, legs_at, chest, arms_at = best
    # the joints of each hub that all its limbs hang below (Hips under a Root of no length)
    chest = tree.lca(*arms_at)
    pelvis = tree.lca(*legs_at, chest)
    feet = [tree.tip(c) for c in legs_at]
    hands = [tree.tip(c) for c in arms_at]
    spine = tree.chain(pelvis, chest)
    # the neck: of the chest hub's other branches (which may hang from another of its joints), the
    # one that reaches highest above the chest (a cape or a strap hangs down, a third arm aside)
    up = _unit(s.pos[:, chest] - s.pos[:, pelvis])
    rise = {c: float(np.median(((_tip(s, [tree.tip(c)]) - s.pos[:, chest]) * up).sum(-1)))
            for c, _ in tree.branches(tree.hub[chest]) if c not in arms_at}
    neck = max((c for c in rise if rise[c] > 0), key=lambda c: rise[c], default=None)
    top = chest if neck is None or chest in tree.ancestry(neck) else tree.parents[neck]
    head_chain = [] if neck is None else tree.chain(top, tree.tip(neck))
    leg_chains = [tree.chain(pelvis, f) for f in feet]
    arm_chains = [tree.chain(chest, h) for h in hands]
    legs = [_limb(tree, s, pelvis, ch, _THIGH_SHIN, ("hip", "knee", "ankle"), "", "foot") for ch in leg_chains]
    arms = [_limb(tree, s, chest, ch, _UPPER_FORE, ("shoulder", "elbow", "wrist"), "collar", "hand")
            for ch in arm_chains]
    if None in legs or None in arms:
        why.append(f"no {'leg' if None in legs else 'arm'} of two long bones")
        return None
    if not _alike(tree, legs, ("hip", "knee", "ankle")) or not _alike(tree, arms, ("shoulder", "elbow", "wrist")):
        why.append("the limbs differ left and right")
        return None
    out: dict[int, str] = {pelvis: "pelvis"}
    head = _head(tree, s, head_chain, chest, up) if head_chain else {}
    if head and "neck" not in head and spine and \
            tree.length[head["head"]] < 0.5 * float(tree.length[spine].sum()):
        # only a head, close above the hub: the hub is the neck (3ds Max Biped's clavicles hang from it)
        head["neck"] = spine.pop()
    out.update({j: smpl for smpl, j in _spread(spine).items()})
    out.update({j: smpl for smpl, j in head.items()})
    toes = [_tip(s, ch) if ch[-1] != leg["ankle"] or leg["ankle"] in s.tips else None
            for leg, ch in zip(legs, leg_chains)]
    sides = _sides(s, legs, arms, pelvis, chest, toes, why)
    if sides is None:
        return None
    (left_leg, left_arm), told, margin = sides
    for k in range(2):
        out.update({j: f"{'left' if (k == 0) == left_leg else 'right'}_{part}" for part, j in legs[k].items()})
        out.update({j: f"{'left' if (k == 0) == left_arm else 'right'}_{part}" for part, j in arms[k].items()})
    names = motion.names
    order = sorted(out, key=lambda j: len(tree.ancestry(j)))
    return TreeMap({names[j]: out[j] for j in order}, told, margin)


def _spread(spine: list[int]) -> dict[str, int]:
    """SMPL's three spine joints over the rig's (the chest hub last): first, middle and last."""
    if not spine:
        return {}
    if len(spine) == 1:
        return {"spine3": spine[0]}
    out = {"spine1": spine[0], "spine3": spine[-1]}
    if len(spine) >= 3:
        out["spine2"] = spine[len(spine) // 2]
    return out


def _alike(tree: _Tree, limbs: list[dict[str, int]], parts: tuple[str, str, str]) -> bool:
    """Both limbs' two long bones within a quarter of each other's length."""
    for p, q in ((parts[0], parts[1]), (parts[1], parts[2])):
        one, two = (float(tree.length[tree.chain(limb[p], limb[q])].sum()) for limb in limbs)
        if min(one, two) <= 0 or max(one, two) / min(one, two) > 1.25:
            return False
    return True


def _sides(s: _Sample, legs: list[dict[str, int]], arms: list[dict[str, int]], pelvis: int, chest: int,
           toes: list[np.ndarray | None], why: list[str]) -> tuple[tuple[bool, bool], str, float] | None:
    """((the first leg is the left one, the first arm is), what told, how clearly): forward is where
    the toes point (``toes``: each leg's (F, 3) toe tip, None without one), else where the bent knees
    point; up x forward is the left. The rest pose and the motion's frames vote (the rest pose only
    where its legs hang below the pelvis: LAFAN1's lays every bone along its parent's X axis). None
    (``why`` says why) where nothing points forward or the votes disagree."""
    P = s.pos
    up = _unit(P[:, chest] - P[:, pelvis])

    def across_up(v: np.ndarray) -> np.ndarray:
        return v - (v * up).sum(-1, keepdims=True) * up

    scale = np.linalg.norm(P[:, legs[0]["hip"]] - P[:, legs[0]["ankle"]], axis=-1)
    told, fwd = "toes", None
    if all(t is not None for t in toes):
        feet = [t - P[:, leg["ankle"]] for leg, t in zip(legs, toes)]
        shins = [P[:, leg["ankle"]] - P[:, leg["knee"]] for leg in legs]
        flat = [across_up(f) for f in feet]
        # each pose's feet, not nubs or End Sites that point down the shin: a tenth of the leg at
        # least, less than 60 degrees off across the body's up, and more than 45 degrees off the shin
        # (a toeless rig's foot End Site along its shin lay across the body's up once the knee bent,
        # pointing back, and the names' sides were overruled as mirrored)
        fwd = sum(a * ((np.linalg.norm(f, axis=-1) > 0.1 * scale)
                       & (np.linalg.norm(a, axis=-1) > 0.5 * np.linalg.norm(f, axis=-1))
                       & (np.abs((_unit(f) * _unit(sh)).sum(-1)) < 0.7))[:, None]
                  for f, a, sh in zip(feet, flat, shins))
    if fwd is None or np.median(np.linalg.norm(fwd, axis=-1) / np.maximum(scale, 1e-12)) < 0.05:
        told = "knees"
        fwd = sum(across_up(P[:, leg["knee"]] - (P[:, leg["hip"]] + P[:, leg["ankle"]]) / 2) for leg in legs)
    strong = np.linalg.norm(fwd, axis=-1) > 0.05 * scale  # a foot seen end-on, straight knees: no vote
    # a rest pose whose legs do not hang from the pelvis away from the chest (LAFAN1's, every bone
    # along its parent's X axis) has no vote
    hang = np.mean([(_unit(P[0, leg["ankle"]] - P[0, pelvis]) * up[0]).sum() for leg in legs])
    strong[0] &= bool(hang < -0.5)
    if strong.sum() < max(1, 0.1 * len(up)):
        why.append("left and right not told (no toes or bent knees pointing forward)")
        return None
    left = _unit(np.cross(up, fwd))
    votes = []
    for limbs, part in ((legs, "hip"), (arms, "shoulder")):
        across = _unit(P[:, limbs[0][part]] - P[:, limbs[1][part]])
        votes.append(float(np.mean(np.sign((across * left).sum(-1))[strong])))
    if min(abs(v) for v in votes) < 0.5:
        why.append(f"left and right not told (the poses disagree on which side the {told} point)")
        return None
    return (votes[0] > 0, votes[1] > 0), told, min(abs(v) for v in votes)


def detect_joint_map(motion: BvhMotion) -> tuple[str, dict[str, str]]:
    """(convention, {BVH joint: SMPL joint}) for ``motion``: from the joint names
    (:func:`runtime.poses.retarget_maps.detect_convention`), their sides swapped where they are
    clearly the skeleton's mirror (:func:`names_mirrored`, convention "... mirrored"); from the
    skeleton's shape (:func:`tree_map`, convention "tree") where the names match no known rig or
    contradict the tree (a converter's permuted names); the names' joints and the tree's for the
    rest ("... + tree") where the names map a few joints fewer than the tree does, or all but the
    pelvis, and agree with it (or are its mirror). A warning says what was read from the skeleton.
    Where neither gives a pelvis, the error says why."""
    names, source = motion.names, motion.source
    failed, convention, by_names, partial = None, "", {}, {}
    try:
        convention, by_names = detect_convention(names, source, motion.parents)
    except PoseSourceError as e:
        failed = e
        convention, partial = _best_map(names, motion.parents)  # what the names found but the pelvis
    if by_names and names_mirrored(motion, by_names):
        by_names = {b: mirror_name(smpl) for b, smpl in by_names.items()}
        convention += " mirrored"
        warnings.warn(_MIRRORED.format(source=source, told="toes"), PoseSourceWarning, stacklevel=3)
    wrong = tree_contradictions(names, motion.parents, by_names) if by_names else []
    if failed is None and not wrong and len(by_names) >= STRONG_NAMES:
        return convention, by_names
    why: list[str] = []
    tree = tree_map(motion, why)
    if tree is None:
        if failed is not None:
            raise PoseSourceError(f"{failed}; nor could the joints be read from the skeleton's shape "
                                  f"({why[0] if why else 'not a humanoid'})") from None
        return convention, by_names
    mirrored, merged = False, tree.joint_map
    if failed is not None and partial and not tree_contradictions(names, motion.parents, partial):
        by_names = partial  # the names' joints stand beside the tree's pelvis (below), as where they map a few
    if by_names and not wrong:
        if failed is None and len(tree.joint_map) < len(by_names) + 3:
            return convention, by_names
        # the names' few joints and the tree's must agree (or be its mirror, clearly: the names' sides
        # the other way round), else the names (which a file can correct) win
        inverse = {v: k for k, v in tree.joint_map.items()}
        limbs = [(b, smpl) for b, smpl in by_names.items() if smpl in _LIMB_JOINTS]
        if any(inverse.get(smpl, b) != b for b, smpl in limbs):
            mirrored = bool(limbs) and tree.sides_margin >= _MIRROR_MARGIN and \
                all(inverse.get(mirror_name(smpl)) == b for b, smpl in limbs)
            if mirrored:
                by_names = {b: mirror_name(smpl) for b, smpl in by_names.items()}
                convention += " mirrored"
            elif failed is None:
                return convention, by_names
            else:
                by_names = {}  # a partial map of names with no pelvis against the tree: the tree alone
        spine = {b: smpl for b, smpl in by_names.items() if smpl in _SPINE_JOINTS}
        if spine and len(spine) < len(_SPINE_JOINTS) and _SPINE_JOINTS <= set(tree.joint_map.values()) and \
                any(inverse.get(smpl) != b for b, smpl in spine.items()):
            # a few spine joints the names guess (Torso1, Torso2 read as spine1 and spine3) against the
            # whole spine the tree reads: the tree's, or the joint the names skipped went missing and
            # the next was folded into its parent
            by_names = {b: smpl for b, smpl in by_names.items() if b not in spine}
        if by_names:  # where the names map a joint they stand (a ponytail is no head); the tree fills in the rest
            merged = {b: smpl for b, smpl in tree.joint_map.items()
                      if b not in by_names and smpl not in by_names.values()}
            merged.update(by_names)
    if mirrored:
        warnings.warn(_MIRRORED.format(source=source, told=tree.sides_from), PoseSourceWarning, stacklevel=3)
    reason = ("the joint names give no pelvis" if failed is not None and merged is not tree.joint_map else
              "the joint names match no rig this program knows" if failed is not None else
              "the joint names contradict the skeleton's tree" if wrong else
              f"the joint names map only {len(by_names)} of SMPL's joints")
    shown = ", ".join(f"{b} = {s}" for b, s in merged.items() if s in _SHOWN)
    rest = "the joints" if merged is tree.joint_map else "the rest"
    warnings.warn(f"{source}: {reason}; {rest} were read from the skeleton's shape (left and right from the "
                  f"{tree.sides_from}, {(1 + tree.sides_margin) / 2:.0%} of the poses agreeing): {shown}. If a limb moves "
                  "wrongly, write a joint map file (--joint-map)", PoseSourceWarning, stacklevel=3)
    if merged is tree.joint_map:
        return "tree", merged
    return f"{convention} + tree", merged


_MIRRORED = ("{source}: the joints named left are on the skeleton's right (its {told} point the other way from what "
             "the names say: a file written in left-handed coordinates, or its sides named the other way round); "
             "read by the skeleton, so the motion plays as the skeleton moves, which may be the mirror of the "
             "performance. A joint map file (--joint-map) says otherwise")
_MIRROR_MARGIN = 0.8
"""How clearly the poses must agree that the names' sides are the skeleton's mirror to overrule them."""


def names_mirrored(motion: BvhMotion, joint_map: dict[str, str]) -> bool:
    """Whether ``joint_map``'s left and right are clearly the mirror of the skeleton's: by the toes
    (:func:`_sides`, the rest pose and up to :data:`SAMPLE_FRAMES` frames), both the hips and the
    shoulders nine poses in ten on the other side. False where the map lacks the joints to tell."""
    at = {smpl: motion.names.index(b) for b, smpl in joint_map.items()}
    chest = next((at[k] for k in ("spine3", "spine2", "neck", "spine1") if k in at), None)
    need = [f"{sd}_{p}" for sd in ("left", "right") for p in ("hip", "knee", "ankle", "shoulder")]
    if chest is None or "pelvis" not in at or not all(k in at for k in need):
        return False
    feet = [at.get(f"{sd}_foot") for sd in ("left", "right")]
    joints = sorted({at["pelvis"], chest, *(at[k] for k in need), *(f for f in feet if f is not None)})
    s = _sample(motion, joints)
    legs = [{p: at[f"{sd}_{p}"] for p in ("hip", "knee", "ankle")} for sd in ("left", "right")]
    arms = [{"shoulder": at[f"{sd}_shoulder"]} for sd in ("left", "right")]
    toes = [s.pos[:, f] if f is not None else s.tips.get(leg["ankle"]) for f, leg in zip(feet, legs)]
    sides = _sides(s, legs, arms, at["pelvis"], chest, toes, [])
    return sides is not None and sides[1] == "toes" and sides[2] >= _MIRROR_MARGIN and not any(sides[0])


_LIMB_JOINTS = {f"{s}_{p}" for s in ("left", "right") for p in ("hip", "knee", "ankle", "shoulder", "elbow", "wrist")}
_SPINE_JOINTS = {"spine1", "spine2", "spine3"}
_SHOWN = ("pelvis", "left_hip", "right_hip", "left_shoulder", "right_shoulder", "head")
