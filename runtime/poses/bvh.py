"""BVH motion files: a forgiving parser with exact error locations, and skeleton kinematics.

Any rotation-channel order per joint, position channels on any joint, tabs or spaces, CRLF,
``End Site`` blocks. Errors name the file and line. Nothing is allocated from a count the file
states: frames are read as they come, so ``Frames: 99999999`` over five lines costs five lines,
and a file whose frames fall short of its ``Frames:`` line is refused as truncated (whole frame
rows past it are read, with a :class:`BvhCountWarning`). Retargeting
onto SMPL lives in ``runtime.poses.retarget``.
"""
from __future__ import annotations

import re
import warnings
from array import array
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from runtime.body.rotations import euler_to_matrix
from runtime.poses.frame import PoseSourceError, PoseSourceWarning

_VALID_CHANNELS = {"Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"}
_CHANNEL_NAMES = {c.lower(): c for c in _VALID_CHANNELS}
"""Channel names in any case (``zrotation``, ``ZROTATION``) -> the canonical spelling."""
MAX_JOINTS = 1024
"""Joints a hierarchy may have (motion-capture rigs with fingers and faces have a few hundred)."""
MAX_DEPTH = 256
"""Nesting depth of a hierarchy."""
MAX_VALUE = 1e6
"""Largest magnitude of an offset or channel value (file units or degrees); beyond is not mocap."""
MIN_FRAME_TIME = 1e-6
"""Shortest Frame Time, seconds (a million frames per second)."""
_TRANSFORM_BUDGET = 1 << 20
"""Joint-frames whose transforms are held at once by :meth:`BvhMotion.global_transforms`."""
_FLOOR_TESTS = 4
"""Joints with position channels whose reading (positions or displacements) the floor decides."""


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

    @cached_property
    def position_absolute(self) -> dict[int, tuple[bool, bool, bool]]:
        """Per joint with position channels, per axis, whether the channel holds the joint's
        position itself (its OFFSET being the rest value of it: Blender, Axis Neuron and three.js
        read a file so, Blender also on the joints below an extra root) rather than a displacement
        added to the OFFSET (the Biovision reading). The two readings differ only where the OFFSET
        is not zero; there the file decides, on the axis of the largest OFFSET (the rest height of
        the hips):

        - where the joint has legs below it in the rest pose (its lowest descendant at least half
          that OFFSET back down), the reading that puts the lowest of its descendants nearer the
          floor (0) over the motion, when one does clearly (a dancer lying on the floor for most of
          a clip, whose hips' median height is nearer zero than their OFFSET);
        - else, and where that is not clear, a channel whose median lies nearer the OFFSET than
          zero holds positions.

        Where a joint's channels hold positions, all its position axes do."""
        out: dict[int, tuple[bool, bool, bool]] = {}
        if not self.num_frames:
            return out
        rest = self.rest_positions()
        below: dict[int, list[int]] = {}
        for i, j in enumerate(self.joints):  # every joint's descendants, itself included
            below[i] = [i]
            k = j.parent
            while k >= 0:
                below[k].append(i)
                k = self.joints[k].parent
        sample = self.frames[np.unique(np.linspace(0, self.num_frames - 1, min(200, self.num_frames)).astype(int))]
        legs: list[tuple] = []
        unsure: list[tuple] = []
        for i, j in enumerate(self.joints):  # the medians' readings first: what the floor test assumes of the rest
            cols = {"XYZ".index(c[0]): j.channel_start + k for k, c in enumerate(j.channels) if c.endswith("position")}
            off = np.asarray(j.offset, float)
            if not cols or not np.abs(off[list(cols)]).max() > 0:
                continue
            a = max(cols, key=lambda x: abs(off[x]))
            med = float(np.median(self.frames[:, cols[a]]))
            out[i] = tuple(abs(med - float(off[a])) < abs(med) and x in cols for x in range(3))  # type: ignore[assignment]
            if self._holds_still_at(j, cols, off):
                continue  # the channels say which reading: no floor test may overrule them
            # legs below it in the rest pose, along the OFFSET's largest part (the hips' rest height)
            drop = -np.sign(off[a]) * (rest[below[i], a] - rest[i, a]).min() if len(below[i]) > 1 else 0.0
            if drop >= 0.5 * abs(off[a]):
                legs.append((i, cols, off, None))
            elif len(below[i]) > 1:
                unsure.append((i, cols, off))
        # A rest pose with no legs below the joint may not stand at all: rigs whose zero rotations lay
        # every bone along its parent's X axis (LAFAN1, the Bandai Namco dataset; a Maya joint
        # orient baked into the rotations), with the hips' OFFSET their place in the capture
        # volume, its largest part horizontal. There the motion says which way the legs hang.
        if unsure and len(legs) < _FLOOR_TESTS:
            legs += self._legs_in_motion(sample, unsure[:_FLOOR_TESTS], below, out)
        # legs: where is the floor under each reading? (the first few such joints: the hips and the
        # roots above them, not every joint of a hostile file)
        for i, cols, off, axis in legs[:_FLOOR_TESTS]:
            # the rest height's direction; else the motion's vertical axis, up either way along it
            # (the wrong way round, the "lowest" joint is the head, which no reading puts on the floor)
            for down in [None] if axis is None else [(axis, 1.0), (axis, -1.0)]:
                floor = self._floor_reading(sample, i, cols, off, below[i], out, down)
                if floor is not None:
                    out[i] = tuple(floor and x in cols for x in range(3))  # type: ignore[assignment]
                    break
        return out

    def _holds_still_at(self, j: BvhJoint, cols: dict[int, int], off: np.ndarray) -> bool:
        """Whether joint ``j``'s position channels stay, in every frame, at its OFFSET (to 1 % of it),
        or, below the root, at zero: Blender's export with a position on every joint writes each
        joint's OFFSET there, and a displacement reading would double every bone; a Biovision
        export, zeros. The floor test, meant for the hips, could take either reading for a hip
        joint whose OFFSET is about the ankles' height above the floor (the two legs of one file
        then read apart). A root held at zero beside an OFFSET (a sensor's coordinates) is left to
        the tests below."""
        v = self.frames[:, list(cols.values())]
        tol = 0.01 * float(np.abs(off).max())
        return bool(np.all(np.abs(v - off[list(cols)]) <= tol) or (j.parent >= 0 and np.all(np.abs(v) <= tol)))

    def _legs_in_motion(self, sample: np.ndarray, joints: list[tuple[int, dict[int, int], np.ndarray]],
                        below: dict[int, list[int]], decided: dict[int, tuple[bool, bool, bool]]) -> list[tuple]:
        """Of ``joints`` (joint, position columns, OFFSET), those whose descendants reach clearly
        farther one way than the other along one axis of the world, in the motion (``sample``'s
        frames, the median frame): the vertical, however the rest pose lies (from the hips the feet
        reach farther down than the head up, while the hands reach as far left as right). Returns
        (joint, columns, OFFSET, axis) for the floor test, which tries either end of it as up."""
        order = sorted({k for i, _, _ in joints for k in range(max(below[i]) + 1)})
        slot = {k: n for n, k in enumerate(order)}
        _, pos = self._chain(sample, order, slot, decided)
        out = []
        for i, cols, off in joints:
            rel = pos[:, [slot[k] for k in below[i][1:]]] - pos[:, [slot[i]]]  # (n, K, 3), i's own reading aside
            high, low = np.median(rel.max(1), 0), np.median(rel.min(1), 0)
            lopsided = np.abs(high + low)
            up = int(np.argmax(lopsided))
            if lopsided[up] >= 2 * np.delete(lopsided, up).max() and lopsided[up] >= 0.1 * (high[up] - low[up]):
                out.append((i, cols, off, up))
        return out

    def _floor_reading(self, sample: np.ndarray, i: int, cols: dict[int, int], off: np.ndarray, kids: list[int],
                       decided: dict[int, tuple[bool, bool, bool]], down: tuple[int, float] | None = None
                       ) -> bool | None:
        """Whether reading joint ``i``'s position channels as positions (True) or as displacements
        (False) puts its lowest descendant clearly nearer the floor at 0 over ``sample``'s frames;
        None when neither does. ``decided``: the readings of the other joints; ``down``: the up
        axis and its sign, when the motion gave them (else the OFFSET's direction: the rest height)."""
        order = sorted({k for k in range(len(self.joints)) if k <= max(kids)})
        slot = {k: n for n, k in enumerate(order)}
        rot, pos = self._chain(sample, order, slot, {**decided, i: (False, False, False)})
        shift = np.zeros(3)
        for x in cols:
            shift[x] = off[x]  # what the positions reading takes away, in the parent's frame
        p = self.joints[i].parent
        s = shift[None] if p < 0 else np.einsum("nij,j->ni", rot[:, slot[p]], shift)
        if down is None:
            up = int(np.argmax(np.abs(s.mean(0))))
            sign = np.sign(s.mean(0)[up])
            size = abs(float(off[max(cols, key=lambda x: abs(off[x]))]))
        else:
            up, sign = down
            size = abs(float(np.median(s[:, up])))
        low = sign * pos[:, [slot[k] for k in kids], up]
        disp = float(np.median(low.min(1)))
        absl = float(np.median((low - sign * s[:, up][:, None]).min(1)))
        near, far = sorted((abs(absl), abs(disp)))
        if near < 0.25 * size and far > 0.5 * size:
            return abs(absl) < abs(disp)
        return None

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions in the rest pose (all channels zero), file units."""
        pos = np.zeros((len(self.joints), 3))
        for i, j in enumerate(self.joints):
            pos[i] = j.offset if j.parent < 0 else pos[j.parent] + j.offset
        return pos

    def global_transforms(self, frames: np.ndarray | None = None, joints: list[int] | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (N, K, 3, 3) and positions (N, K, 3) of ``joints`` (K of them; all when
        None), file units. Only those joints and their ancestors are computed, a few thousand
        frames at a time, so the memory is that of the result."""
        data = self.frames if frames is None else frames
        wanted = list(range(len(self.joints))) if joints is None else list(joints)
        needed: set[int] = set()
        for j in wanted:
            while j >= 0 and j not in needed:
                needed.add(j)
                j = self.joints[j].parent
        order = sorted(needed)  # parents come before their children in a BVH
        slot = {j: k for k, j in enumerate(order)}
        N = data.shape[0]
        out_rot = np.empty((N, len(wanted), 3, 3))
        out_pos = np.empty((N, len(wanted), 3))
        step = max(1, _TRANSFORM_BUDGET // max(len(order), 1))
        for s in range(0, N, step):
            rot, pos = self._chain(data[s:s + step], order, slot)
            out_rot[s:s + step] = rot[:, [slot[j] for j in wanted]]
            out_pos[s:s + step] = pos[:, [slot[j] for j in wanted]]
        return out_rot, out_pos

    def _chain(self, data: np.ndarray, order: list[int], slot: dict[int, int],
               absolutes: dict[int, tuple[bool, bool, bool]] | None = None) -> tuple[np.ndarray, np.ndarray]:
        n = data.shape[0]
        absolutes = self.position_absolute if absolutes is None else absolutes
        rot = np.empty((n, len(order), 3, 3))
        pos = np.empty((n, len(order), 3))
        for i in order:
            j = self.joints[i]
            ch = data[:, j.channel_start:j.channel_start + len(j.channels)]
            rcols = [k for k, c in enumerate(j.channels) if c.endswith("rotation")]
            local = euler_to_matrix(ch[:, rcols], j.rotation_order) if rcols else np.broadcast_to(np.eye(3), (n, 3, 3))
            t = np.broadcast_to(j.offset, (n, 3)).copy()
            absolute = absolutes.get(i, (False, False, False))
            for k, c in enumerate(j.channels):
                if c.endswith("position"):
                    a = "XYZ".index(c[0])
                    t[:, a] = ch[:, k] if absolute[a] else t[:, a] + ch[:, k]
            if j.parent < 0:
                rot[:, slot[i]] = local
                pos[:, slot[i]] = t
            else:
                p = slot[j.parent]
                rot[:, slot[i]] = rot[:, p] @ local
                pos[:, slot[i]] = pos[:, p] + np.einsum("nij,nj->ni", rot[:, p], t)
        return rot, pos


class _Lines:
    """The text line by line (kept as one string, not a list of lines), with line numbers for errors."""

    def __init__(self, text: str, source: str) -> None:
        self.source = source
        self.text = text.replace("\r\n", "\n").replace("\r", "\n") if "\r" in text else text
        self.pos = 0
        self.i = 0
        """Lines consumed so far (the number of the last one read)."""

    def error(self, msg: str, line: int | None = None) -> PoseSourceError:
        n = self.i if line is None else line
        return PoseSourceError(f"{self.source}:{n}: {msg}")

    def next_line(self) -> str | None:
        if self.pos > len(self.text) or (self.pos == len(self.text) and self.i > 0 and self.text.endswith("\n")):
            return None
        end = self.text.find("\n", self.pos)
        end = len(self.text) if end < 0 else end
        line, self.pos = self.text[self.pos:end], end + 1
        self.i += 1
        return line

    def next_tokens(self, at_end: str = "unexpected end of file (truncated hierarchy?)") -> list[str]:
        while (line := self.next_line()) is not None:
            toks = line.split()
            if toks:
                return toks
        if not self.text.strip():
            raise PoseSourceError(f"{self.source}: empty file (expected a BVH hierarchy)")
        raise PoseSourceError(f"{self.source}:{self.i}: {at_end}")

    def expect(self, word: str) -> list[str]:
        toks = self.next_tokens()
        if toks[0].upper() != word.upper():
            raise self.error(f"expected {word!r}, found {toks[0]!r}")
        return toks


def _floats(toks: list[str], lines: _Lines, what: str, n: int) -> np.ndarray:
    if len(toks) != n:
        raise lines.error(f"{what}: expected {n} numbers, found {len(toks)}")
    try:
        a = np.array([float(t) for t in toks])
    except ValueError:
        raise lines.error(f"{what}: not a number in {' '.join(toks)[:80]!r}") from None
    if not np.all(np.abs(a) <= MAX_VALUE):  # also NaN
        raise lines.error(f"{what}: NaN/inf or beyond +-{MAX_VALUE:g}")
    return a


def parse_bvh_text(text: str, source: str = "<memory>") -> BvhMotion:
    """Parse BVH text; see :func:`load_bvh`."""
    L = _Lines(text[1:] if text.startswith("\ufeff") else text, source)  # a byte-order mark, decoded
    L.expect("HIERARCHY")
    joints: list[BvhJoint] = []
    seen: set[str] = set()
    n_channels = 0

    def parse_joint(toks: list[str], parent: int, depth: int) -> None:
        nonlocal n_channels
        brace = len(toks) > 2 and toks[-1] == "{"  # "ROOT Hips {": the brace on the name's line
        if brace:
            toks = toks[:-1]
        if len(toks) < 2:
            raise L.error(f"{toks[0]} without a name")
        name = " ".join(toks[1:])
        if name in seen:
            raise L.error(f"joint {name!r} defined twice")
        if len(joints) >= MAX_JOINTS or depth > MAX_DEPTH:
            raise L.error(f"joint {name[:40]!r}: over {MAX_JOINTS} joints or {MAX_DEPTH} levels deep")
        seen.add(name)
        if not brace:
            L.expect("{")
        t = L.expect("OFFSET")
        offset = _floats(t[1:], L, f"OFFSET of {name}", 3)
        t = L.next_tokens()
        channels: tuple[str, ...] = ()
        if t[0].upper() == "CHANNELS":
            try:
                count = int(t[1])
            except (IndexError, ValueError):
                raise L.error(f"CHANNELS of {name}: missing count") from None
            channels = tuple(t[2:])
            if len(channels) != count:
                raise L.error(f"CHANNELS of {name}: says {count}, lists {len(channels)}")
            bad = [c for c in channels if c.lower() not in _CHANNEL_NAMES]
            if bad:
                raise L.error(f"CHANNELS of {name}: unknown channel {bad[0]!r} (expected X/Y/Z position or rotation)")
            channels = tuple(_CHANNEL_NAMES[c.lower()] for c in channels)
            twice = sorted({c for c in channels if channels.count(c) > 1})
            if twice:  # "Xposition Xposition Xposition": the other two axes' values were lost in silence
                raise L.error(f"CHANNELS of {name}: {twice[0]} listed {channels.count(twice[0])} times (each channel "
                              "once)")
            t = L.next_tokens()
        index = len(joints)
        joints.append(BvhJoint(name, parent, offset, channels, n_channels))
        n_channels += len(channels)
        while True:
            key = t[0].upper()
            if key == "}":
                return
            if key == "JOINT":
                parse_joint(t, index, depth + 1)
            elif key == "END":
                if t[-1] != "{":  # "End Site {" on one line
                    L.expect("{")
                e = _floats(L.expect("OFFSET")[1:], L, f"End Site of {name}", 3)
                L.expect("}")
                joints[index] = BvhJoint(name, parent, offset, channels, joints[index].channel_start, e)
            else:
                raise L.error(f"unexpected {t[0][:40]!r} in joint {name!r}")
            t = L.next_tokens()

    t = L.next_tokens()
    if t[0].upper() != "ROOT":
        raise L.error(f"expected ROOT, found {t[0][:40]!r}")
    parse_joint(t, -1, 0)
    t = L.next_tokens("the file ends after its hierarchy: no MOTION section (a file cut short, or a skeleton "
                      "alone)")
    if t[0].upper() == "ROOT":
        raise L.error("several ROOT skeletons in one file are not supported")
    if t[0].upper() != "MOTION":
        raise L.error(f"expected MOTION, found {t[0][:40]!r}")
    if n_channels == 0:
        raise L.error("the hierarchy has no CHANNELS: there is no motion to read")
    t = " ".join(L.next_tokens())
    m = _FRAMES.match(t)
    try:
        n_frames = _count(m.group(1)) if m else None
    except ValueError:
        n_frames = None
    if n_frames is None:
        raise L.error(f"expected 'Frames: N', found {t[:80]!r}")
    if n_frames < 1:
        raise L.error(f"'Frames: {n_frames}': no frames")
    t = " ".join(L.next_tokens())
    m = _FRAME_TIME.match(t)
    try:
        v = m.group(1) if m else None  # a decimal comma (a European locale's writer) where there is no point
        frame_time = float(v if "." in v else v.replace(",", ".")) if m else None
    except ValueError:
        frame_time = None
    if frame_time is None:
        raise L.error(f"expected 'Frame Time: seconds', found {t[:80]!r}")
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise L.error(f"Frame Time must be positive, got {frame_time}")
    if frame_time < MIN_FRAME_TIME:
        raise L.error(f"Frame Time {frame_time:g} s is under {MIN_FRAME_TIME:g} s")

    # Read the frames that are there, never ``n_frames`` rows up front: the count is a claim. Rows
    # past it (an exporter that wrote the wrong count) are read too, and said; past the count the
    # first line that is no frame row ends the frames (trailing text, ignored as before).
    values = array("d")
    f, at = 0, L.i
    while (line := L.next_line()) is not None:
        toks = line.split()
        if not toks:
            continue
        row, problem = _frame_row(toks, n_channels)
        if problem is not None:
            if f >= n_frames:
                break
            raise L.error(f"frame {f}: {problem}")
        values.extend(row)
        f += 1
        if f == n_frames:
            at = L.i
    if f < n_frames:
        raise PoseSourceError(f"{source}: truncated: 'Frames: {n_frames}' but the file ends after {f} frames")
    if f > n_frames:
        warnings.warn(f"{source}:{at}: 'Frames: {n_frames}' but {f - n_frames} more frame rows follow; "
                      f"read all {f} frames", BvhCountWarning, stacklevel=3)
    frames = np.frombuffer(values, dtype=np.float64).reshape(f, n_channels)  # shares the buffer: no copy
    return BvhMotion(tuple(joints), frames, frame_time, source)


class BvhCountWarning(PoseSourceWarning):
    """A BVH file holds more frame rows than its ``Frames:`` line says (all of them are read)."""


_FRAMES = re.compile(r"^frames\s*:?\s*(\S+)$", re.IGNORECASE)
_FRAME_TIME = re.compile(r"^frame\s*time\s*:?\s*(\S+)$", re.IGNORECASE)


def _count(s: str) -> int:
    """A frame count, also written as a float with no fraction ('524.0')."""
    try:
        return int(s)
    except ValueError:
        v = float(s)
        if not (np.isfinite(v) and v == int(v)):
            raise
        return int(v)


def _frame_row(toks: list[str], n_channels: int) -> tuple[list[float] | None, str | None]:
    """A motion line's values, or None and what is wrong with it."""
    if len(toks) != n_channels:
        return None, f"{len(toks)} values, the hierarchy has {n_channels} channels"
    try:
        row = [float(x) for x in toks]
    except ValueError:
        return None, f"not a number: {next(x for x in toks if not _is_float(x))[:40]!r}"
    if not all(abs(x) <= MAX_VALUE for x in row):  # also NaN
        return None, f"NaN/inf or a value beyond +-{MAX_VALUE:g}"
    return row, None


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
        raw = path.read_bytes()
    except OSError as e:
        raise PoseSourceError(f"{path}: cannot read ({e.strerror})") from None
    return parse_bvh_text(decode_bvh_bytes(raw), str(path))


def decode_bvh_bytes(raw: bytes) -> str:
    """A BVH file's text: UTF-16 with its byte-order mark (Windows tools) or without it (its first
    characters ASCII, every other byte NUL), else UTF-8 (its
    byte-order mark dropped), else Windows-1252 / Latin-1, which older exporters write joint names
    such as ``Genou_Gauche`` with accents in (every byte decodes, so a name keeps its letters
    instead of turning into U+FFFD). Binary junk still fails in the parser, naming the line."""
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
        return raw.decode("utf-16", errors="replace")
    head = raw[:256]
    if len(head) >= 8:  # UTF-16 without its mark: mostly ASCII, every other byte NUL
        odd, even = head[1::2], head[0::2]
        nul = lambda b: b.count(0) / len(b)  # noqa: E731
        if nul(odd) > 0.9 and nul(even) < 0.1:
            return raw.decode("utf-16-le", errors="replace")
        if nul(even) > 0.9 and nul(odd) < 0.1:
            return raw.decode("utf-16-be", errors="replace")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        pass
    try:
        return raw.decode("cp1252")
    except UnicodeDecodeError:  # the five bytes cp1252 leaves undefined
        return raw.decode("latin-1")
