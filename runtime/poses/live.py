"""What live sources share: message validation, a bounded queue, the newest-pose slot, counters.

A live source runs its network I/O on a background thread and never blocks the frame loop:
``latest()`` returns the newest complete pose, ``drain()`` the poses received since the last
call (bounded; the oldest are dropped and counted when the consumer lags).
"""
from __future__ import annotations

import math
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime.fileio import is_number
from runtime.poses.frame import MAX_ANGLE, MAX_BETA, MAX_DISTANCE, PoseFrame
from runtime.skeleton import POSE_DIM

MAX_BETAS = 300


@dataclass
class LiveStats:
    """Counters a live source keeps; ``dropped`` totals every reason."""

    received: int = 0
    delivered: int = 0
    malformed: int = 0
    """Not JSON/msgpack, not an object, or missing/mistyped fields."""
    non_finite: int = 0
    """NaN or inf in a field."""
    oversized: int = 0
    """Messages (lines, datagrams) longer than the size limit."""
    stale: int = 0
    """Older than the newest pose already delivered (out of order)."""
    overflow: int = 0
    """Dropped because the consumer did not drain fast enough, or (UDP, on Linux) by the system when
    the socket's receive buffer was full."""
    over_rate: int = 0
    """Skipped unread, beyond what a source reads (``SocketConfig.max_rate``, ``VmcConfig.max_share``:
    a flooding peer); the newest of each read are still read, so the newest pose still wins."""
    restarts: int = 0
    """Poses more than ``PoseMailbox.restart_after`` seconds older than the newest, taken as the
    sender's clock starting again (a restarted sender, a looping file), not dropped as stale."""
    refused_peers: int = 0
    """Connections turned away (too many at once)."""
    internal_errors: int = 0
    """Messages whose handling hit a bug of ours (the first traceback is printed); the source goes on."""
    senders: int = 0
    """Senders (peers: address and port) whose poses came within the ``SENDER_WINDOW`` seconds before
    the last pose came (0 before any). Over 1, the newest pose of any wins: their poses alternate,
    or the one whose clock runs ahead wins."""
    last_error: str = ""
    """The latest reason a message was dropped, with the peer that sent it."""

    @property
    def dropped(self) -> int:
        return (self.malformed + self.non_finite + self.oversized + self.stale + self.overflow + self.over_rate
                + self.internal_errors)

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["dropped"] = self.dropped
        return d


class MessageError(ValueError):
    def __init__(self, kind: str, msg: str) -> None:
        super().__init__(msg)
        self.kind = kind


def _numbers(value: Any, name: str, n: int | None, max_n: int | None = None, max_abs: float = math.inf) -> np.ndarray:
    if not isinstance(value, (list, tuple)):
        raise MessageError("malformed", f"{name}: expected a list of numbers")
    if n is not None and len(value) != n:
        raise MessageError("malformed", f"{name}: expected {n} numbers, got {len(value)}")
    if max_n is not None and len(value) > max_n:
        raise MessageError("malformed", f"{name}: more than {max_n} numbers")
    if not all(is_number(x) for x in value):
        raise MessageError("malformed", f"{name}: non-numeric entry")
    try:
        a = np.asarray(value, dtype=np.float64)
    except OverflowError:  # a JSON integer of hundreds of digits
        raise MessageError("non_finite", f"{name}: a number beyond float range") from None
    if not np.all(np.isfinite(a)):
        raise MessageError("non_finite", f"{name}: NaN/inf")
    if a.size and np.abs(a).max() > max_abs:  # as files are read: beyond it is garbage, not a pose
        raise MessageError("malformed", f"{name}: a value of magnitude {np.abs(a).max():.3g}, over {max_abs:g}")
    return a


BODY_POSE_DIM = 66
"""A pose of the 22 body joints SMPL, SMPL-H and SMPL-X share (SMPL's two hand joints, 22 and 23, left
at rest): what SMPL-X and SMPL-H tools send, and the first values of their longer poses."""
LONGER_POSES = {156: "SMPL-H", 165: "SMPL-X"}
"""Whole SMPL-H and SMPL-X poses, whose first 66 values are the body's."""


def _flat(value: Any, name: str) -> Any:
    """A list of lists (numpy's ``tolist()`` of (24, 3), (23, 3), and of a batch of one, (1, 72),
    (1, 156), (1, 24, 3), (1, 10)...) as one flat list; anything else as it is. Rows of numbers, all
    of one length, after a batch of one is unwrapped."""
    for _ in range(2):  # a batch of one: [[...]], [[[x, y, z], ...]]
        if isinstance(value, (list, tuple)) and len(value) == 1 and isinstance(value[0], (list, tuple)) \
                and value[0] and isinstance(value[0][0], (list, tuple, int, float)):
            value = value[0]
    if not (isinstance(value, (list, tuple)) and value and all(isinstance(r, (list, tuple)) for r in value)):
        return value
    if any(isinstance(x, (list, tuple)) for r in value for x in r):
        nested = all(isinstance(x, (list, tuple)) and len(x) == 3 for r in value for x in r) and \
            all(len(r) == 3 for r in value)
        raise MessageError("malformed", f"{name}: " + ("rotation matrices are not taken (axis-angle: 3 numbers a "
                                                        "joint)" if nested else "nested deeper than rows of numbers"))
    if len(value) > 64 or len({len(r) for r in value}) > 1:
        raise MessageError("malformed", f"{name}: expected numbers, or rows of numbers of one length (axis-angle: "
                                        "24 rows of 3)")
    return [x for r in value for x in r]


def _pose(msg: dict) -> np.ndarray:
    """The message's (72,) SMPL pose: ``pose`` (72 numbers, 24 rows of 3, or an SMPL-X/SMPL-H body of
    22 joints, 66 numbers, whose hands stay at rest; a whole SMPL-H or SMPL-X pose gives its body), or
    ``global_orient`` (3) + ``body_pose`` (69 or 63), as SMPL's and SMPL-X's own code name them."""
    if msg.get("pose") is not None:
        name, value = "pose", _flat(msg["pose"], "pose")
    else:
        go, bp = _flat(msg["global_orient"], "global_orient"), _flat(msg["body_pose"], "body_pose")
        if not isinstance(go, (list, tuple)) or len(go) != 3:
            raise MessageError("malformed", "global_orient: expected 3 numbers (the root's axis-angle)")
        if not isinstance(bp, (list, tuple)) or len(bp) not in (POSE_DIM - 3, BODY_POSE_DIM - 3):
            got = f"got {len(bp)}" if isinstance(bp, (list, tuple)) else "got no list"
            raise MessageError("malformed", f"body_pose: expected {POSE_DIM - 3} numbers (SMPL's 23 joints) or "
                                            f"{BODY_POSE_DIM - 3} (SMPL-X's 21), {got}")
        name, value = "global_orient + body_pose", [*go, *bp]
    if isinstance(value, (list, tuple)) and len(value) in LONGER_POSES:
        value = value[:BODY_POSE_DIM]
    if isinstance(value, (list, tuple)) and len(value) == BODY_POSE_DIM:
        return np.concatenate([_numbers(value, name, BODY_POSE_DIM, max_abs=MAX_ANGLE), np.zeros(POSE_DIM - BODY_POSE_DIM)])
    if isinstance(value, (list, tuple)) and len(value) != POSE_DIM:
        raise MessageError("malformed", f"{name}: expected {POSE_DIM} numbers (24 joints' axis-angle) or "
                                        f"{BODY_POSE_DIM} (22 body joints), got {len(value)}")
    return _numbers(value, name, POSE_DIM, max_abs=MAX_ANGLE)


def frame_from_message(msg: Any, now: float) -> PoseFrame:
    """Validate one native-protocol message {"pose": [72], "trans": [3], "betas": [...], "t": s}
    (``pose`` also in the shapes :func:`_pose` takes; ``transl``, SMPL's own name, for ``trans``).

    Whatever ``msg`` is (any JSON or msgpack value), the result is a PoseFrame or a MessageError.
    """
    if not isinstance(msg, dict):
        raise MessageError("malformed", f"expected an object, got {type(msg).__name__}")
    if any(isinstance(k, bytes) for k in msg):  # msgpack keys packed as binary (Python bytes with use_bin_type)
        msg = {k.decode("utf-8", "replace") if isinstance(k, bytes) else k: v for k, v in msg.items()}
    if msg.get("pose") is None and not ("global_orient" in msg and "body_pose" in msg):
        keys = ", ".join(repr(k)[:20] for k in list(msg)[:5]) + (", ..." if len(msg) > 5 else "")
        raise MessageError("malformed", "missing 'pose' (or 'global_orient' + 'body_pose')"
                           + (f" (keys: {keys})" if msg else " (an empty object)"))
    pose = _pose(msg)
    key = "trans" if msg.get("trans") is not None or msg.get("transl") is None else "transl"
    trans = _numbers(_flat(msg.get(key) if msg.get(key) is not None else [0.0, 0.0, 0.0], key), key, 3,
                     max_abs=MAX_DISTANCE)
    betas = _numbers(_flat(msg["betas"], "betas"), "betas", None, MAX_BETAS, max_abs=MAX_BETA) \
        if msg.get("betas") is not None else None
    t = msg.get("t", now)
    if not is_number(t):
        raise MessageError("malformed", "t: expected a number (seconds)")
    try:
        t = float(t)
    except OverflowError:
        t = math.inf
    if not math.isfinite(t):
        raise MessageError("non_finite", "t: NaN/inf")
    return PoseFrame(pose=pose, trans=trans, t=t, betas=betas)


@dataclass(frozen=True)
class Arrival:
    """A pose as a mailbox accepted it, stamped so a consumer can tell poses apart and time them."""

    frame: PoseFrame
    seq: int
    """1 for the first pose this mailbox accepted, then 2, 3...: tells a new pose from the one already
    seen (``t`` cannot: a looping file or a restarted stream goes back in time)."""
    at: float
    """:func:`monotonic` when it was offered, seconds (the start of pose-to-mesh latency)."""


SENDER_WINDOW = 0.5
"""Seconds within which a sender's last pose counts it in ``LiveStats.senders``."""
MAX_SENDERS_COUNTED = 64
"""Senders a mailbox remembers for ``LiveStats.senders`` (the ones heard from longest ago are forgotten)."""


@dataclass
class PoseMailbox:
    """Thread-safe hand-over from the I/O thread to the frame loop."""

    capacity: int = 4096
    restart_after: float = 1.0
    """A timestamp this many seconds older than the newest is a restarted stream, not a stale pose."""
    stats: LiveStats = field(default_factory=LiveStats)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._queue: deque[PoseFrame] = deque()
        self._latest: PoseFrame | None = None
        self._latest_t = -math.inf
        self._arrival: Arrival | None = None
        self._accepted = 0
        self._event = threading.Event()
        self._peers: dict[str, float] = {}  # when each sender's last pose came, the longest ago first

    def reject(self, kind: str, why: str) -> None:
        self.reject_many(kind, 1, why)

    def reject_many(self, kind: str, n: int, why: str) -> None:
        """``n`` messages dropped at once for ``kind`` (datagrams the system dropped, counted late); a
        refused peer is no message received."""
        with self._lock:
            self.stats.received += n if kind != "refused_peers" else 0
            setattr(self.stats, kind, getattr(self.stats, kind) + n)
            self.stats.last_error = why

    def internal_error(self, where: str) -> None:
        """A bug of ours while handling a message: print its traceback the first time, count it, go on."""
        with self._lock:
            self.stats.internal_errors += 1
            first = self.stats.internal_errors == 1
        if first:
            traceback.print_exc()
            print(f"ngif: {where}: internal error (counted in internal_errors; the source keeps running)",
                  file=sys.stderr)

    def offer(self, frame: PoseFrame, peer: str = "") -> bool:
        """Hand a pose over; False (counted as stale) when it is older than the newest, by less than
        ``restart_after`` seconds. ``peer`` names the sender in ``last_error``."""
        with self._lock:
            self.stats.received += 1
            self._count_sender(peer)
            if frame.t < self._latest_t and frame.t >= self._latest_t - self.restart_after:
                self.stats.stale += 1
                self.stats.last_error = f"{peer}: t={frame.t:g} is older than the newest pose ({self._latest_t:g})"
                return False
            self.stats.restarts += frame.t < self._latest_t
            self._latest, self._latest_t = frame, frame.t
            self._accepted += 1
            self._arrival = Arrival(frame, self._accepted, monotonic())
            if len(self._queue) >= self.capacity:
                self._queue.popleft()
                self.stats.overflow += 1
                self.stats.delivered -= 1
            self._queue.append(frame)
            self.stats.delivered += 1
        self._event.set()
        return True

    def _count_sender(self, peer: str) -> None:
        """``peer``'s pose came now: ``stats.senders`` counted again (under the lock)."""
        now = monotonic()
        self._peers.pop(peer, None)
        self._peers[peer] = now
        while len(self._peers) > MAX_SENDERS_COUNTED:
            del self._peers[next(iter(self._peers))]
        self.stats.senders = sum(now - t <= SENDER_WINDOW for t in self._peers.values())

    def forget_sender(self, peer: str) -> None:
        """``peer`` has gone (a TCP peer closed): not counted in ``stats.senders`` any longer."""
        with self._lock:
            if self._peers.pop(peer, None) is not None:
                now = monotonic()
                self.stats.senders = sum(now - t <= SENDER_WINDOW for t in self._peers.values())

    def latest(self) -> PoseFrame | None:
        with self._lock:
            return self._latest

    def latest_arrival(self) -> Arrival | None:
        """The newest pose with its arrival number and time (taken together, under the lock)."""
        with self._lock:
            return self._arrival

    def drain(self) -> list[PoseFrame]:
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
            self._event.clear()
        return out

    def wait(self, timeout: float) -> bool:
        """Block up to ``timeout`` s for a new pose (for tools and tests, not the frame loop)."""
        return self._event.wait(timeout)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return self.stats.as_dict()


def monotonic() -> float:
    return time.monotonic()


class _Bucket:
    """A token bucket: ``rate`` tokens a second, at most ``burst`` held (a quiet spell's worth)."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = float(rate), float(burst)
        self.tokens = self.burst
        self._at: float | None = None
        self.short = False
        """The last take could not give all that was asked (messages came faster than the budget)."""

    def _refill(self, now: float) -> None:
        if self._at is not None:
            self.tokens = min(self.burst, self.tokens + self.rate * max(0.0, now - self._at))
        self._at = now

    def _unit(self) -> float:
        """Tokens one message takes."""
        return 1.0

    def resume_at(self, now: float, window: float) -> float | None:
        """When reading should go on after a take that could not give all it was asked (or that left
        a debt): in ``window`` seconds, or once a message's worth is back if that is later (reads
        batched, not one message per wake-up); None when the last take gave all."""
        if self.rate <= 0 or not (self.short or self.tokens < 0):
            return None
        self.short = False
        self._refill(now)
        return now + max(window, (self._unit() - self.tokens) / self.rate)


class RateBudget(_Bucket):
    """At most ``rate`` messages a second read on average, and a burst of ``burst`` after a quiet
    spell (a sender catching up), so a flooding peer costs a bounded share of a core. ``rate`` 0:
    no limit."""

    def __init__(self, rate: float, burst: int) -> None:
        super().__init__(rate, max(1, int(burst)))

    def take(self, n: int, now: float) -> int:
        """How many of ``n`` messages may be read now (they are taken from the bucket)."""
        if self.rate <= 0:
            return n
        self._refill(now)
        k = min(n, int(self.tokens))
        self.tokens -= k  # (never below zero: a take gives at most the whole tokens held)
        self.short = k < n
        return k


class CostBudget(_Bucket):
    """Handling time as the tokens: messages take at most ``share`` of a core on average (each batch
    spends the seconds it took), and ``burst`` seconds' worth after a quiet spell; for messages whose
    cost varies a hundredfold (an OSC bundle of every bone against one bone). The same ``take`` as
    :class:`RateBudget`, counting messages at their mean cost so far (and ``resume_at``, the bucket's).
    Costs are the reading thread's own CPU time (``time.thread_time``): waiting for the interpreter's
    lock while the frame loop holds it is no cost (it throttled a legit sender, tearing its frames)."""

    def __init__(self, share: float, burst: float, first_cost: float = 1e-3) -> None:
        super().__init__(share, burst)
        self.cost = first_cost  # mean seconds a message took (moving average)

    def take(self, n: int, now: float) -> int:
        if self.rate <= 0:
            return n
        self._refill(now)
        k = min(n, max(1 if self.tokens >= self.burst else 0, int(self.tokens / self.cost)))
        self.short = k < n
        return k

    def spend(self, seconds: float, n: int = 1) -> None:
        """What ``n`` messages took to handle (``n`` 0: other work, such as reading them). The mean
        starts high (``first_cost``), so a first batch cannot overspend by much; it stays under a
        quarter of the burst, and a full bucket always lets one message through, so one slow message
        (a stall, a swap) cannot stop the source for good; a debt is never more than a burst."""
        self.tokens = max(-self.burst, self.tokens - seconds)
        if n > 0:
            self.cost = min(self.burst / 4, self.cost + 0.2 * (seconds / n - self.cost))

    def _unit(self) -> float:
        return self.cost  # a message's mean handling time


class LiveSource:
    """What the frame loop sees of any live source: ``latest()``, ``latest_arrival()``, ``drain()``, ``stats()``.

    Subclasses own their I/O thread and set ``self.box`` (a :class:`PoseMailbox`); they
    implement ``start()`` (returning self) and ``close()``.
    """

    box: PoseMailbox

    def start(self) -> "LiveSource":
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def latest(self) -> PoseFrame | None:
        """The newest complete pose, or None before the first; never blocks."""
        return self.box.latest()

    def latest_arrival(self) -> Arrival | None:
        """The newest pose stamped with its arrival number and time (see :class:`Arrival`), or None."""
        return self.box.latest_arrival()

    def drain(self) -> list[PoseFrame]:
        """Every pose received since the last call, oldest first (bounded)."""
        return self.box.drain()

    def stats(self) -> dict[str, Any]:
        return self.box.snapshot()

    def __enter__(self) -> "LiveSource":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
