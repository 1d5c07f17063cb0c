"""BVH motion files: a forgiving parser with exact error locations, and skeleton kinematics.

Any rotation-channel order per joint, position channels on any joint, tabs or spaces, CRLF,
``End Site`` blocks. Errors name the file and line. Retargeting onto SMPL lives in
``runtime.poses.retarget``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.body.rotations import euler_to_matrix
from runtime.poses.frame import PoseSourceError

_VALID_CHANNELS = {"Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"}


@dataclass(frozen=True)
class BvhJoint:
    name: str
    parent: int
    """Index of the parent joint, -1 for the root."""
    offset: np.ndarray
    """(3,) offset from the parent joint in the rest pose, file units."""
    channels: tuple[str, ...]
    channel_start: int
    """Column of this joint's first channel in a motion line."""
    end_site: np.ndarray | None = None
    """(3,) offset of the End Site, when the joint has one."""

    @property
    def rotation_order(self) -> str:
        return "".join(c[0] for c in self.channels if c.endswith("rotation"))


@dataclass(frozen=True)
class BvhMotion:
    """A parsed BVH file."""

    joints: tuple[BvhJoint, ...]
    frames: np.ndarray
    """(N, C) channel values per frame."""
    frame_time: float
    """Seconds per frame."""
    source: str = "<memory>"

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        return np.array([j.parent for j in self.joints])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions in the rest pose (all channels zero), file units."""
        pos = np.zeros((len(self.joints), 3))
        for i, j in enumerate(self.joints):
            pos[i] = j.offset if j.parent < 0 else pos[j.parent] + j.offset
        return pos

    def global_transforms(self, frames: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (N, J, 3, 3) and positions (N, J, 3) of every joint, file units."""
        data = self.frames if frames is None else frames
        N, J = data.shape[0], len(self.joints)
        rot = np.empty((N, J, 3, 3))
        pos = np.empty((N, J, 3))
        for i, j in enumerate(self.joints):
            ch = data[:, j.channel_start:j.channel_start + len(j.channels)]
            rcols = [k for k, c in enumerate(j.channels) if c.endswith("rotation")]
            local = euler_to_matrix(ch[:, rcols], j.rotation_order) if rcols else np.broadcast_to(np.eye(3), (N, 3, 3))
            t = np.broadcast_to(j.offset, (N, 3)).copy()
            for k, c in enumerate(j.channels):
                if c.endswith("position"):
                    t[:, "XYZ".index(c[0])] += ch[:, k]
            if j.parent < 0:
                rot[:, i] = local
                pos[:, i] = t
            else:
                rot[:, i] = rot[:, j.parent] @ local
                pos[:, i] = pos[:, j.parent] + np.einsum("nij,nj->ni", rot[:, j.parent], t)
        return rot, pos


class _Lines:
    """Tokens with their line numbers, so errors can point at the line."""

    def __init__(self, text: str, source: str) -> None:
        self.source = source
        self.lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
        self.i = 0

    def error(self, msg: str, line: int | None = None) -> PoseSourceError:
        n = (self.i if line is None else line) + 1
        return PoseSourceError(f"{self.source}:{n}: {msg}")

    def next_tokens(self) -> list[str]:
        while self.i < len(self.lines):
            toks = self.lines[self.i].split()
            self.i += 1
            if toks:
                return toks
        raise PoseSourceError(f"{self.source}: unexpected end of file (truncated hierarchy?)")

    def expect(self, word: str) -> list[str]:
        toks = self.next_tokens()
        if toks[0].upper() != word.upper():
            raise self.error(f"expected {word!r}, found {toks[0]!r}", self.i - 1)
        return toks


def _floats(toks: list[str], lines: _Lines, what: str, n: int) -> np.ndarray:
    if len(toks) != n:
        raise lines.error(f"{what}: expected {n} numbers, found {len(toks)}", lines.i - 1)
    try:
        return np.array([float(t) for t in toks])
    except ValueError:
        raise lines.error(f"{what}: not a number in {' '.join(toks)!r}", lines.i - 1) from None


def parse_bvh_text(text: str, source: str = "<memory>") -> BvhMotion:
    """Parse BVH text; see :func:`load_bvh`."""
    L = _Lines(text, source)
    L.expect("HIERARCHY")
    joints: list[BvhJoint] = []
    n_channels = 0

    def parse_joint(toks: list[str], parent: int) -> None:
        nonlocal n_channels
        if len(toks) < 2:
            raise L.error(f"{toks[0]} without a name", L.i - 1)
        name = " ".join(toks[1:])
        if any(j.name == name for j in joints):
            raise L.error(f"joint {name!r} defined twice", L.i - 1)
        L.expect("{")
        t = L.expect("OFFSET")
        offset = _floats(t[1:], L, f"OFFSET of {name}", 3)
        t = L.next_tokens()
        channels: tuple[str, ...] = ()
        if t[0].upper() == "CHANNELS":
            try:
                count = int(t[1])
            except (IndexError, ValueError):
                raise L.error(f"CHANNELS of {name}: missing count", L.i - 1) from None
            channels = tuple(t[2:])
            if len(channels) != count:
                raise L.error(f"CHANNELS of {name}: says {count}, lists {len(channels)}", L.i - 1)
            bad = [c for c in channels if c not in _VALID_CHANNELS]
            if bad:
                raise L.error(f"CHANNELS of {name}: unknown channel {bad[0]!r}", L.i - 1)
            t = L.next_tokens()
        index = len(joints)
        joints.append(BvhJoint(name, parent, offset, channels, n_channels))
        n_channels += len(channels)
        while True:
            key = t[0].upper()
            if key == "}":
                return
            if key == "JOINT":
                parse_joint(t, index)
            elif key == "END":
                L.expect("{")
                e = _floats(L.expect("OFFSET")[1:], L, f"End Site of {name}", 3)
                L.expect("}")
                joints[index] = BvhJoint(name, parent, offset, channels, joints[index].channel_start, e)
            else:
                raise L.error(f"unexpected {t[0]!r} in joint {name!r}", L.i - 1)
            t = L.next_tokens()

    t = L.next_tokens()
    if t[0].upper() != "ROOT":
        raise L.error(f"expected ROOT, found {t[0]!r}", L.i - 1)
    parse_joint(t, -1)
    t = L.next_tokens()
    if t[0].upper() == "ROOT":
        raise L.error("several ROOT skeletons in one file are not supported", L.i - 1)
    if t[0].upper() != "MOTION":
        raise L.error(f"expected MOTION, found {t[0]!r}", L.i - 1)
    t = L.next_tokens()
    try:
        assert t[0].lower().rstrip(":") == "frames"
        n_frames = int(t[-1])
    except (AssertionError, ValueError, IndexError):
        raise L.error(f"expected 'Frames: N', found {' '.join(t)!r}", L.i - 1) from None
    t = L.next_tokens()
    try:
        assert " ".join(t[:2]).lower().rstrip(":") == "frame time"
        frame_time = float(t[-1])
    except (AssertionError, ValueError, IndexError):
        raise L.error(f"expected 'Frame Time: seconds', found {' '.join(t)!r}", L.i - 1) from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise L.error(f"Frame Time must be positive, got {frame_time}", L.i - 1)

    frames = np.empty((n_frames, n_channels))
    f = 0
    while f < n_frames:
        if L.i >= len(L.lines):
            raise PoseSourceError(f"{source}: truncated: 'Frames: {n_frames}' but the file ends after {f} frames")
        line_no = L.i
        toks = L.lines[L.i].split()
        L.i += 1
        if not toks:
            continue
        if len(toks) != n_channels:
            raise L.error(f"frame {f}: {len(toks)} values, the hierarchy has {n_channels} channels", line_no)
        try:
            frames[f] = [float(x) for x in toks]
        except ValueError:
            bad = next(x for x in toks if not _is_float(x))
            raise L.error(f"frame {f}: not a number: {bad!r}", line_no) from None
        if not np.all(np.isfinite(frames[f])):
            raise L.error(f"frame {f}: NaN/inf value", line_no)
        f += 1
    return BvhMotion(tuple(joints), frames, frame_time, source)


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def load_bvh(path: str | Path) -> BvhMotion:
    """Read a BVH file. Errors name the file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise PoseSourceError(f"{path}: cannot read ({e.strerror})") from None
    return parse_bvh_text(text, str(path))
