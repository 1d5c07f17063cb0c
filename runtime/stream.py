"""The frame loop of the streaming runtime: poses in at the source's rate, meshes out as fast as they can be made.

:class:`FrameLoop` makes the newest pose of any source into a mesh on a worker thread, skipping and timing;
:class:`SequencePlayer` plays a file on its own clock like a live source; :func:`run_sequence` makes every frame.
"""
from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Protocol

import numpy as np

from runtime.poses.frame import PoseFrame, PoseSequence
from runtime.poses.live import Arrival, LiveSource, PoseMailbox, monotonic

if TYPE_CHECKING:  # only for annotations: the loop never looks inside a mesh
    from runtime.surface import SurfaceExtractor
    from runtime.mesh import Mesh

STAGES = ("pose", "field", "grid", "mesh", "normals")
"""The stages a producer times, in the order a frame goes through them."""

_EPS = 1e-9
"""Slack on a frame boundary so that exactly i / fps (give or take rounding) is frame i, not i - 1."""


# ----------------------------------------------------------------------------------------------
# A motion file played at its own rate


def _frame_number(position: float, fps: float) -> int:
    """The unwrapped frame number at ``position`` seconds of sequence time (it keeps growing over loops)."""
    return math.floor(position * fps + _EPS)


def frame_index_at(elapsed: float, fps: float, n: int, loop: bool = False, speed: float = 1.0) -> int:
    """The frame of an ``n``-frame sequence at ``fps`` showing ``elapsed`` wall seconds after frame 0
    started playing at ``speed`` times its rate: it wraps round when ``loop``, else stays on the
    last frame; frame 0 before the start."""
    if n < 1:
        raise ValueError(f"a sequence needs at least one frame, got {n}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be positive, got {speed}")
    k = max(_frame_number(elapsed * speed, fps), 0)
    return k % n if loop else min(k, n - 1)


class SequencePlayer(LiveSource):
    """Plays a :class:`PoseSequence` on its own thread, offering each frame into a mailbox when it is
    due, so the frame loop sees a file exactly as it sees a socket.

    The frames offered carry ``t`` = their sequence time (frame index / fps), so ``t`` goes back to 0
    when the sequence loops or is sought backwards; the mailbox takes them anyway (it has no stale
    check here) and stamps each with an arrival number, which is what tells poses apart.

    >>> with SequencePlayer(seq, loop=True) as player:   # start() ... close()
    ...     player.pause(); player.step(1); player.set_speed(0.5); player.play()
    ...     player.index                                  # the frame offered last

    ``clock`` (seconds, monotonic) is injectable: a test drives :meth:`tick` with a fake clock and
    never starts the thread.
    """

    def __init__(self, seq: PoseSequence, speed: float = 1.0, loop: bool = False,
                 clock: Callable[[], float] = monotonic, queue: int = 4096) -> None:
        _check_speed(speed)
        self.seq = seq
        self._speed = float(speed)
        self._loop = bool(loop)
        self._clock = clock
        # restart_after=0: one producer offers in order, so a smaller t is a loop or a seek, never stale
        self.box = PoseMailbox(capacity=queue, restart_after=0.0)
        self._lock = threading.RLock()
        self._playing = True
        # the clock: sequence seconds (unwrapped over loops) _anchor_pos at wall time _anchor_clock
        self._anchor_pos = 0.0
        self._anchor_clock = clock()
        self._last_number: int | None = None
        self._index: int | None = None
        self._force = True  # offer the current frame on the next tick even if its number did not change
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ngif-sequence-player", daemon=True)

    # -- the clock ---------------------------------------------------------------------------

    def _position(self, now: float) -> float:
        if not self._playing:
            return self._anchor_pos
        return self._anchor_pos + (now - self._anchor_clock) * self._speed

    def _reanchor(self, position: float | None = None) -> None:
        now = self._clock()
        self._anchor_pos = self._position(now) if position is None else position
        self._anchor_clock = now

    def _wrap(self, index: int) -> int:
        n = self.seq.num_frames
        return index % n if self._loop else min(max(index, 0), n - 1)

    def _number(self, pos: float) -> int:
        """The frame number at ``pos``: unwrapped when looping (each pass offers its frames anew),
        else clamped to the sequence (the end holds the last frame without offering it again)."""
        number = _frame_number(pos, self.seq.fps)
        return number if self._loop else self._wrap(number)

    def tick(self) -> float | None:
        """Offer the frame due now if it is not the one offered last; the wall seconds until the next
        one is due, or None when none will be (paused, or at the end without ``loop``)."""
        with self._lock:
            fps, n = self.seq.fps, self.seq.num_frames
            pos = self._position(self._clock())
            if not self._loop and pos >= self.seq.duration and self._playing:
                # the end: stop the clock there, so play() starts over and position stays put
                self._playing, self._anchor_pos = False, self.seq.duration
                pos = self.seq.duration
            number = self._number(pos)
            index = number % n
            if self._force or number != self._last_number:
                # every new frame number is offered, a repeat of the same index across a loop included
                self.box.offer(PoseFrame(pose=self.seq.poses[index], trans=self.seq.trans[index], t=index / fps,
                                         betas=self.seq.betas), peer=self.seq.source)
                self._last_number, self._index, self._force = number, index, False
            if not self._playing:
                return None
            due = (number + 1) / fps if self._loop or number + 1 < n else self.seq.duration
            return max(0.0, (due - pos) / self._speed)

    def _run(self) -> None:
        while not self._stop.is_set():
            # clear before tick: a change made after it sets the event again and is seen next round
            self._wake.clear()
            try:
                delay = self.tick()
            except Exception:  # a bug of ours: say so (counted in internal_errors) rather than spin on it
                self.box.internal_error("sequence player")
                return
            self._wake.wait(delay)

    def _changed(self) -> None:
        self._wake.set()

    # -- LiveSource ----------------------------------------------------------------------------

    def start(self) -> "SequencePlayer":
        with self._lock:
            self._reanchor(self._anchor_pos)  # play from where it is now, not from construction time
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)

    def stats(self) -> dict[str, Any]:
        d = self.box.snapshot()
        d.update(index=self.index, position=self.position, playing=self.playing, speed=self.speed,
                 loop=self.loop, frames=self.seq.num_frames, fps=self.seq.fps)
        return d

    # -- transport controls ----------------------------------------------------------------------

    @property
    def index(self) -> int | None:
        """The sequence frame offered last (None before the first tick)."""
        with self._lock:
            return self._index

    @property
    def position(self) -> float:
        """Where playback is, seconds of sequence time in [0, duration] (wrapped when looping)."""
        with self._lock:
            pos = self._position(self._clock())
            return pos % self.seq.duration if self._loop else min(max(pos, 0.0), self.seq.duration)

    @property
    def playing(self) -> bool:
        """Playing now: false once the clock has passed the end without ``loop``, even before the
        player's thread has ticked there (so ``playing`` and ``ended`` never disagree)."""
        with self._lock:
            return self._playing and (self._loop or self._position(self._clock()) < self.seq.duration)

    @property
    def ended(self) -> bool:
        """Played to the end without ``loop`` (``play()`` starts over)."""
        with self._lock:
            return not self._loop and self._position(self._clock()) >= self.seq.duration

    @property
    def speed(self) -> float:
        return self._speed

    @property
    def loop(self) -> bool:
        return self._loop

    def play(self) -> None:
        """Resume (from the start when the sequence had ended)."""
        with self._lock:
            if self.ended:
                self._playing, self._anchor_pos, self._force = False, 0.0, True
            if not self._playing:  # paused, the position is the anchor: the clock restarts from there
                self._anchor_clock = self._clock()
                self._playing = True
        self._changed()

    def pause(self) -> None:
        with self._lock:
            self._reanchor()
            self._playing = False
        self._changed()

    def toggle(self) -> None:
        """Pause when playing, else play."""
        with self._lock:
            self.pause() if self._playing else self.play()

    def seek(self, index: int) -> None:
        """Show frame ``index`` now (wrapped when looping, else clamped), playing or paused as before."""
        with self._lock:
            self._reanchor(self._wrap(int(index)) / self.seq.fps)
            self._force = True
        self._changed()

    def step(self, frames: int = 1) -> None:
        """Pause and move ``frames`` frames (negative: back) from the frame shown."""
        with self._lock:
            current = self._index if self._index is not None else 0
            self._playing = False
            self._anchor_pos = self._wrap(current + int(frames)) / self.seq.fps
            self._force = True
        self._changed()

    def set_speed(self, speed: float) -> None:
        """Play at ``speed`` times the sequence's rate from now on (> 0; pause() to stop)."""
        _check_speed(speed)
        with self._lock:
            self._reanchor()
            self._speed = float(speed)
        self._changed()

    def set_loop(self, loop: bool) -> None:
        with self._lock:
            pos = self._position(self._clock())
            # keep the frame shown (a looping position is unwrapped: bring it into the sequence first)
            pos = pos % self.seq.duration if self._loop else min(pos, self.seq.duration)
            self._loop = bool(loop)
            self._reanchor(pos % self.seq.duration if loop else pos)
            # renumber the frame shown so the next tick neither repeats it nor misses a different one due
            number = self._number(self._anchor_pos)
            if number % self.seq.num_frames == self._index:
                self._last_number = number
            else:
                self._force = True
        self._changed()


def _check_speed(speed: float) -> None:
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"playback speed must be positive, got {speed}")


# ----------------------------------------------------------------------------------------------
# The frame loop


@dataclass(frozen=True)
class FrameOutput:
    """What a producer returns for one pose."""

    mesh: "Mesh"
    """The posed surface."""
    timings: dict[str, float] = field(default_factory=dict)
    """Milliseconds per stage, keys among :data:`STAGES` (others are kept too)."""
    counters: dict[str, int] = field(default_factory=dict)
    """Work done, e.g. ``queries``: the points the field was evaluated at."""


Producer = Callable[[PoseFrame], FrameOutput]
"""pose -> mesh: poses the body, evaluates the field on a sparse grid, meshes it, predicts normals."""


@dataclass(frozen=True)
class FrameResult:
    """One finished frame, as published by the loop."""

    mesh: "Mesh"
    """The surface for ``frame``."""
    frame: PoseFrame
    """The pose it was made from."""
    index: int
    """0 for the loop's first result, then 1, 2... (publish order)."""
    arrival: int
    """Which pose of the source: its mailbox arrival number (1 for the first pose the source accepted);
    the sequence frame index for :func:`run_sequence`."""
    timings: dict[str, float]
    """Milliseconds per stage, as the producer measured them (keys among :data:`STAGES`)."""
    counters: dict[str, int]
    """The producer's counters (``queries``...)."""
    compute_ms: float
    """Wall milliseconds of the producer call."""
    latency_ms: float
    """Pose to mesh: publish time minus the time the pose was offered to the source's mailbox."""
    skipped: int
    """Poses that arrived while the loop ran and were never made into a mesh, in total so far."""
    published_at: float
    """:func:`monotonic` when it was published, seconds."""

    @property
    def queries(self) -> int:
        """Field evaluations this frame took (0 when the producer does not count them)."""
        return int(self.counters.get("queries", 0))


@dataclass(frozen=True)
class FrameLoopConfig:
    """Settings of the frame loop."""

    poll_s: float = 0.001
    """How long the worker sleeps between looks for a new pose while it has none (seconds): the most
    latency the wait adds. Polling, not an event, so any source with ``latest()`` will do."""
    window: int = 120
    """Recent frames the running statistics (percentiles, fps) are taken over."""
    drain: bool = True
    """Empty the source's queue (``drain()``) each frame, being its consumer, so its overflow counter
    means something; False when something else (a recorder) drains it."""
    join_timeout_s: float = 5.0
    """How long close() waits for a producer call in progress to return."""


class PoseSource(Protocol):
    """What the loop needs of a source: the newest pose and counters (``latest_arrival()`` and
    ``drain()`` are used when present)."""

    def latest(self) -> PoseFrame | None: ...

    def stats(self) -> dict[str, Any]: ...


class _FirstSeen:
    """Stamps the poses of a source without ``latest_arrival()``: a pose is new when it is a different
    object from the last one, and arrives when the loop first sees it (so latency misses the wait in the
    source, and poses replaced between two looks are not counted as skipped)."""

    def __init__(self, source: PoseSource) -> None:
        self.source = source
        self.last: Arrival | None = None

    def __call__(self) -> Arrival | None:
        frame = self.source.latest()
        if frame is None:
            return None
        if self.last is None or frame is not self.last.frame:
            self.last = Arrival(frame, (self.last.seq if self.last else 0) + 1, monotonic())
        return self.last


class LoopStopped(RuntimeError):
    """Asked for a result of a loop that was closed (the producer's own errors are re-raised as they are)."""


class FrameLoop:
    """Makes meshes from the newest pose of ``source`` on a worker thread, as fast as ``produce`` goes.

    The worker waits for a pose newer than the last it made (by arrival number: ``t`` restarts when a
    file loops), takes the newest, counts the ones in between as skipped and publishes a
    :class:`FrameResult`. Arrival times come from the source's mailbox (:meth:`PoseMailbox.offer` stamps
    them); a source without ``latest_arrival()`` is stamped when the loop first sees a pose.

    >>> with FrameLoop(player, produce) as loop:          # start() ... close()
    ...     r = loop.latest_result()                       # newest FrameResult or None, never blocks

    An exception in ``produce`` (or ``on_result``) stops the loop and is re-raised, unchanged, by the
    next :meth:`latest_result` / :meth:`wait_result`. The loop does not close the source.
    """

    def __init__(self, source: PoseSource, produce: Producer, cfg: FrameLoopConfig = FrameLoopConfig(),
                 on_result: Callable[[FrameResult], None] | None = None) -> None:
        self.source, self.produce, self.cfg, self.on_result = source, produce, cfg, on_result
        latest_arrival = getattr(source, "latest_arrival", None)
        self._poll: Callable[[], Arrival | None] = latest_arrival if callable(latest_arrival) else _FirstSeen(source)
        drain = getattr(source, "drain", None)
        self._drain = drain if cfg.drain and callable(drain) else None
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._result: FrameResult | None = None
        self._error: BaseException | None = None
        self._frames = 0
        self._skipped = 0
        self._recent: deque[FrameResult] = deque(maxlen=max(2, cfg.window))
        self._thread = threading.Thread(target=self._run, name="ngif-frame-loop", daemon=True)
        self._started = False

    # -- life cycle ----------------------------------------------------------------------------

    def start(self) -> "FrameLoop":
        if not self._started:
            self._started = True
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the worker and join it (it finishes the producer call in progress first); idempotent."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=self.cfg.join_timeout_s)

    def __enter__(self) -> "FrameLoop":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def running(self) -> bool:
        return self._thread.is_alive() and not self._stop.is_set()

    @property
    def error(self) -> BaseException | None:
        """What stopped the worker, if the producer raised."""
        return self._error

    # -- the worker ----------------------------------------------------------------------------

    def _next_arrival(self, last_seq: int) -> Arrival | None:
        """Block (polling) until the source has a pose newer than ``last_seq``; None when stopped."""
        while not self._stop.is_set():
            if self._drain is not None:
                self._drain()
            arrival = self._poll()
            if arrival is not None and arrival.seq != last_seq:
                return arrival
            self._stop.wait(self.cfg.poll_s)
        return None

    def _run(self) -> None:
        try:
            first = self._poll()
            # poses that came before the loop started are history, not skips: count from the newest one
            last_seq = first.seq - 1 if first is not None else 0
            while True:
                arrival = self._next_arrival(last_seq)
                if arrival is None:
                    return
                # a smaller number than the last: the source was replaced or restarted; nothing skipped
                skipped_now = max(0, arrival.seq - last_seq - 1)
                last_seq = arrival.seq
                t0 = monotonic()
                out = self.produce(arrival.frame)
                now = monotonic()
                with self._cond:
                    self._skipped += skipped_now
                    result = FrameResult(mesh=out.mesh, frame=arrival.frame, index=self._frames,
                                         arrival=arrival.seq, timings=dict(out.timings),
                                         counters=dict(getattr(out, "counters", {}) or {}),
                                         compute_ms=(now - t0) * 1e3, latency_ms=(now - arrival.at) * 1e3,
                                         skipped=self._skipped, published_at=now)
                    self._frames += 1
                    self._result = result
                    self._recent.append(result)
                    self._cond.notify_all()
                if self.on_result is not None:
                    self.on_result(result)
        except BaseException as e:  # noqa: BLE001 - handed to the caller, who decides
            with self._cond:
                self._error = e
                self._stop.set()
                self._cond.notify_all()

    # -- results ---------------------------------------------------------------------------------

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise self._error

    def latest_result(self) -> FrameResult | None:
        """The newest finished frame, or None before the first; never blocks. Re-raises the producer's
        exception once the worker has died of it."""
        with self._cond:
            self._raise_if_failed()
            return self._result

    def wait_result(self, timeout: float, after: int | None = None) -> FrameResult | None:
        """Block up to ``timeout`` s for a result with ``index`` > ``after`` (default: newer than the
        newest at the call; -1 takes any). None on timeout; :class:`LoopStopped` once the loop is closed
        without one; the producer's exception when it raised."""
        deadline = monotonic() + timeout
        with self._cond:
            if after is None:
                after = self._result.index if self._result is not None else -1
            while True:
                self._raise_if_failed()
                if self._result is not None and self._result.index > after:
                    return self._result
                if self._stop.is_set():
                    raise LoopStopped("the frame loop was closed")
                left = deadline - monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    # -- statistics ------------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Running counters and timings over the last ``cfg.window`` frames, JSON-serialisable:
        frames, skipped, fps (meshes), source_fps (poses taken), latency/compute/stage ms summaries
        (mean, p50, p95, max), mean counters, and the source's own counters."""
        with self._cond:
            recent = list(self._recent)
            d: dict[str, Any] = {"frames": self._frames, "skipped": self._skipped, "running": self.running,
                                 "error": None if self._error is None else f"{type(self._error).__name__}: "
                                                                          f"{self._error}"}
        # While the loop runs the rates are over the window up to now, so they fall when the source
        # stops (they stayed at their last value before: 31 meshes/s ten seconds into silence).
        now = monotonic() if d["running"] else None
        d["fps"] = _rate([r.published_at for r in recent], len(recent) - 1, now)
        # poses per second the source delivered: arrival numbers over the arrival times of the taken ones
        d["source_fps"] = _rate([r.published_at - r.latency_ms * 1e-3 for r in recent],
                                max(0, recent[-1].arrival - recent[0].arrival) if len(recent) >= 2 else 0, now)
        d["latency_ms"] = _summary([r.latency_ms for r in recent])
        d["compute_ms"] = _summary([r.compute_ms for r in recent])
        keys = [k for k in STAGES if any(k in r.timings for r in recent)]
        keys += sorted({k for r in recent for k in r.timings} - set(keys))
        d["stages_ms"] = {k: _summary([r.timings[k] for r in recent if k in r.timings]) for k in keys}
        counters = sorted({k for r in recent for k in r.counters})
        d["counters"] = {k: float(np.mean([r.counters[k] for r in recent if k in r.counters])) for k in counters}
        try:
            d["source"] = self.source.stats()
        except Exception as e:  # noqa: BLE001 - a HUD line must not take the app down
            d["source"] = {"error": f"{type(e).__name__}: {e}"}
        return d


def _summary(values: list[float]) -> dict[str, float] | None:
    """mean, p50, p95, max of ``values`` (None when there are none)."""
    if not values:
        return None
    a = np.asarray(values, dtype=np.float64)
    p50, p95 = np.percentile(a, [50, 95])
    return {"mean": float(a.mean()), "p50": float(p50), "p95": float(p95), "max": float(a.max())}


def _rate(times: list[float], events: int, now: float | None = None) -> float | None:
    """``events`` per second over the span of ``times``, to ``now`` when given (None without a span)."""
    if len(times) < 2:
        return None
    end = times[-1] if now is None else max(times[-1], now)
    if end <= times[0]:
        return None
    return float(events / (end - times[0]))


# ----------------------------------------------------------------------------------------------
# Every frame, in order (recording, benchmarks)


def run_sequence(seq: PoseSequence, produce: Producer, frames: Iterable[int] | None = None
                 ) -> Iterator[FrameResult]:
    """Make the mesh of every frame of ``seq`` (or of the indices ``frames``), in order, on the caller's
    thread, skipping none; ``latency_ms`` is the compute time (each pose is ready when asked for)."""
    indices = range(seq.num_frames) if frames is None else frames
    for k, i in enumerate(indices):
        frame = seq.frame(int(i))
        t0 = monotonic()
        out = produce(frame)
        now = monotonic()
        ms = (now - t0) * 1e3
        yield FrameResult(mesh=out.mesh, frame=frame, index=k, arrival=int(i), timings=dict(out.timings),
                          counters=dict(getattr(out, "counters", {}) or {}), compute_ms=ms, latency_ms=ms,
                          skipped=0, published_at=now)


def surface_producer(extractor: "SurfaceExtractor") -> Producer:
    """The runtime's producer: pose the field's body (``pose``), then the extractor's band, marching
    cubes and normals (``field``, ``grid``, ``mesh``, ``normals``). One extractor per loop: it keeps the
    previous frame's band for the next."""
    import time as _time

    def produce(frame: PoseFrame) -> FrameOutput:
        t = _time.perf_counter()
        extractor.field.set_frame(frame.pose, frame.trans, frame.betas if extractor.field.profile.takes_betas else None)
        pose_ms = (_time.perf_counter() - t) * 1e3
        s = extractor.extract()
        return FrameOutput(mesh=s.mesh, timings={"pose": pose_ms, **s.timings},
                           counters={k: int(v) for k, v in s.counters.items()})
    return produce
