"""The frame loop: newest pose wins, skipped poses are counted, timings and latency, worker thread,
prompt close, producer errors surface; the sequence player's clock; every frame in order."""
from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from runtime.mesh import Mesh
from runtime.poses.frame import PoseFrame, PoseSequence
from runtime.poses.live import LiveSource, PoseMailbox
from runtime.stream import (FrameLoop, FrameLoopConfig, FrameOutput, LoopStopped, SequencePlayer,
                            frame_index_at, run_sequence)

TINY = Mesh(np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.int32))


def _seq(n: int, fps: float) -> PoseSequence:
    """``n`` frames whose pose[5] is the frame index (so a frame names itself)."""
    poses = np.zeros((n, 72))
    poses[:, 5] = np.arange(n)
    return PoseSequence(poses=poses, trans=np.zeros((n, 3)), fps=fps)


def _pose_id(frame: PoseFrame) -> int:
    return int(round(frame.pose[5]))


def _pose(i: int, t: float | None = None) -> PoseFrame:
    p = np.zeros(72)
    p[5] = i
    return PoseFrame(pose=p, trans=np.zeros(3), t=float(i if t is None else t))


class ManualSource(LiveSource):
    """A live source the test offers poses into by hand."""

    def __init__(self) -> None:
        self.box = PoseMailbox()

    def start(self) -> "ManualSource":
        return self

    def close(self) -> None:
        pass

    def offer(self, i: int) -> None:
        assert self.box.offer(_pose(i))


def sleeping_produce(ms: float, calls: list | None = None):
    def produce(frame: PoseFrame) -> FrameOutput:
        if calls is not None:
            calls.append((_pose_id(frame), threading.get_ident()))
        time.sleep(ms * 1e-3)
        return FrameOutput(TINY, {"pose": ms * 0.1, "field": ms * 0.6, "grid": 0.1, "mesh": ms * 0.2,
                                  "normals": ms * 0.1}, {"queries": 1000})
    return produce


def _our_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("ngif-") and t.is_alive()]


@pytest.fixture(autouse=True)
def no_thread_left_behind():
    yield
    assert _our_threads() == []


# ----------------------------------------------------------------------------------------------
# frame timing (pure) and the player on a fake clock


@pytest.mark.parametrize("elapsed, fps, n, loop, speed, expected", [
    (0.0, 30, 10, False, 1.0, 0),
    (-1.0, 30, 10, False, 1.0, 0),       # before the start
    (-1.0, 30, 10, True, 1.0, 0),
    (0.0333, 30, 10, False, 1.0, 0),     # just before frame 1 is due
    (1 / 30, 30, 10, False, 1.0, 1),     # exactly on the boundary
    (0.29, 100, 1000, False, 1.0, 29),   # 0.29 * 100 = 28.999999999999996 in floats: still frame 29
    (0.2, 30, 10, False, 1.0, 6),
    (0.2, 30, 10, False, 2.0, 9),        # 12 at double speed, held on the last frame
    (5.0, 30, 10, False, 1.0, 9),
    (0.5, 30, 10, True, 1.0, 5),         # 15 % 10
    (0.5, 30, 10, True, 0.5, 7),
    (10.0, 24, 7, True, 1.5, 360 % 7),
    (0.0999, 10, 3, True, 1.0, 0),
    (0.1, 10, 3, True, 1.0, 1),
    (0.3, 10, 3, True, 1.0, 0),          # the loop starts over
])
def test_frame_index_at(elapsed, fps, n, loop, speed, expected):
    assert frame_index_at(elapsed, fps, n, loop, speed) == expected


@pytest.mark.parametrize("kwargs", [dict(n=0), dict(fps=0.0), dict(fps=float("nan")), dict(speed=0.0),
                                    dict(speed=-1.0)])
def test_frame_index_at_refuses_nonsense(kwargs):
    args = dict(elapsed=1.0, fps=30.0, n=10, loop=False, speed=1.0) | kwargs
    with pytest.raises(ValueError):
        frame_index_at(**args)


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _offered(player: SequencePlayer) -> list[int]:
    return [_pose_id(f) for f in player.drain()]


def test_player_offers_each_frame_when_due_and_stops_at_the_end():
    clock = FakeClock()
    player = SequencePlayer(_seq(5, 10.0), clock=clock)   # never started: the test ticks it
    assert player.tick() == pytest.approx(0.1)
    assert _offered(player) == [0] and player.index == 0
    clock.now += 0.05
    assert player.tick() == pytest.approx(0.05) and _offered(player) == []
    clock.now += 0.05
    player.tick()
    assert _offered(player) == [1]
    clock.now += 0.25                                   # a late tick offers the frame due now, once
    player.tick()
    assert _offered(player) == [3] and player.position == pytest.approx(0.35)
    clock.now += 10.0
    assert player.tick() is None                        # the end: nothing more is due
    assert _offered(player) == [4] and player.ended and not player.playing
    assert player.tick() is None and _offered(player) == []
    assert [f.t for f in [player.latest()]] == [pytest.approx(0.4)]   # t is the sequence time
    player.play()                                       # after the end: from the start
    player.tick()
    assert _offered(player) == [0] and player.playing


def test_player_loops_with_t_going_back_and_arrival_numbers_going_on():
    clock = FakeClock()
    player = SequencePlayer(_seq(2, 10.0), loop=True, clock=clock)
    seen = []
    for _ in range(5):
        player.tick()
        a = player.latest_arrival()
        seen.append((_pose_id(a.frame), a.frame.t, a.seq))
        clock.now += 0.1
    assert seen == [(0, 0.0, 1), (1, 0.1, 2), (0, 0.0, 3), (1, 0.1, 4), (0, 0.0, 5)]
    assert player.stats()["stale"] == 0 and player.stats()["delivered"] == 5


def test_player_pause_step_seek_speed():
    clock = FakeClock()
    player = SequencePlayer(_seq(10, 10.0), clock=clock)
    player.tick()
    clock.now += 0.15
    player.tick()
    assert player.index == 1
    player.pause()
    clock.now += 5.0
    assert player.tick() is None and _offered(player) == [0, 1]
    player.step(1)
    player.tick()
    player.step(2)
    player.tick()
    assert _offered(player) == [2, 4] and not player.playing
    player.step(-100)                                   # clamped without loop
    player.tick()
    assert _offered(player) == [0]
    player.seek(7)
    player.tick()
    assert _offered(player) == [7] and not player.playing
    player.set_speed(2.0)
    player.play()
    assert player.tick() == pytest.approx(0.05)         # a frame of 0.1 s at double speed
    clock.now += 0.05
    player.tick()
    assert _offered(player) == [8]
    player.toggle()
    assert not player.playing
    with pytest.raises(ValueError):
        player.set_speed(0.0)


def test_player_play_while_playing_and_loop_switch_keep_the_position():
    clock = FakeClock()
    player = SequencePlayer(_seq(4, 10.0), clock=clock)
    player.tick()
    clock.now += 0.25
    player.play()                                       # already playing: no jump back
    assert player.position == pytest.approx(0.25)
    player.tick()
    player.set_loop(True)                               # frame 2 is shown and stays the one shown
    player.tick()
    assert _offered(player) == [0, 2]
    clock.now += 0.2                                    # 0.45 s: past the end, so round to frame 0
    player.tick()
    assert _offered(player) == [0] and player.loop and player.position == pytest.approx(0.05)
    clock.now += 0.1
    player.set_loop(False)                              # 0.55 s unwrapped is 0.15 s: frame 1, not the end
    player.tick()
    assert _offered(player) == [1] and player.position == pytest.approx(0.15) and player.playing


def test_player_thread_plays_in_real_time():
    t0 = time.monotonic()
    with SequencePlayer(_seq(6, 100.0)) as player:       # 60 ms of motion
        deadline = t0 + 2.0
        while not player.ended and time.monotonic() < deadline:
            time.sleep(0.002)
        took = time.monotonic() - t0
        assert player.ended and not player.playing
        frames = player.drain()
    ids = [_pose_id(f) for f in frames]
    # on an idle machine every frame; a thread woken late offers the frame due then, never a past one
    assert ids[0] == 0 and ids[-1] == 5 and ids == sorted(set(ids)) and len(ids) >= 3
    assert [f.t for f in frames] == pytest.approx([i / 100 for i in ids])
    assert took >= 0.06 - 0.005                         # not faster than the file's own rate


def test_mailbox_stamps_arrivals():
    box = PoseMailbox(restart_after=1.0)
    assert box.latest_arrival() is None
    t0 = time.monotonic()
    box.offer(_pose(0, t=5.0))
    assert not box.offer(_pose(1, t=4.5))              # stale: not stamped
    box.offer(_pose(2, t=6.0))
    a = box.latest_arrival()
    assert (_pose_id(a.frame), a.seq) == (2, 2) and t0 <= a.at <= time.monotonic()


# ----------------------------------------------------------------------------------------------
# the frame loop


def test_newest_pose_wins_and_the_rest_are_counted_skipped():
    """Poses arrive while produce is busy: the loop takes the newest and counts those in between."""
    src = ManualSource()
    started, gate = threading.Event(), threading.Event()

    def produce(frame):
        started.set()
        assert gate.wait(5.0)
        return FrameOutput(TINY, {"field": 1.0})

    results = []
    with FrameLoop(src, produce, on_result=results.append) as loop:
        src.offer(1)
        assert started.wait(2.0)                        # busy with pose 1
        for i in range(2, 7):
            src.offer(i)
        time.sleep(0.02)                                # pose 6 waits at least this long
        gate.set()
        second = loop.wait_result(2.0, after=0)         # then pose 6, the newest
        assert loop.wait_result(0.05) is None           # nothing newer to make
    first = results[0]
    assert results == [first, second]
    assert (_pose_id(first.frame), first.arrival, first.skipped) == (1, 1, 0)
    assert (_pose_id(second.frame), second.arrival, second.skipped) == (6, 6, 4)
    assert (first.index, second.index) == (0, 1)
    # latency runs from the pose's arrival, so it takes in the wait for the producer, not just its work
    assert first.latency_ms >= first.compute_ms >= 20.0
    assert second.latency_ms >= second.compute_ms + 20.0
    assert loop.stats()["frames"] == 2 and loop.stats()["skipped"] == 4
    assert src.stats()["overflow"] == 0 and src.drain() == []   # the loop drains its source


def test_poses_before_the_loop_started_are_not_skips():
    src = ManualSource()
    for i in range(1, 4):
        src.offer(i)
    with FrameLoop(src, sleeping_produce(0)) as loop:
        r = loop.wait_result(2.0, after=-1)
    assert (_pose_id(r.frame), r.skipped) == (3, 0)


def test_fast_source_slow_produce_skips_and_accounts_for_every_pose():
    """A 500 fps file into a 10 ms producer: fewer meshes than poses, and every pose either made or skipped."""
    calls = []
    results = []
    with SequencePlayer(_seq(50, 500.0), loop=True) as player, \
            FrameLoop(player, sleeping_produce(10, calls), on_result=results.append) as loop:
        deadline = time.monotonic() + 3.0
        while len(results) < 8 and time.monotonic() < deadline:
            time.sleep(0.01)
        loop.close()
        st = loop.stats()
    assert len(results) >= 8
    arrivals = [r.arrival for r in results]
    assert arrivals == sorted(set(arrivals))            # newer each time
    assert results[-1].skipped > 0
    assert results[-1].skipped == (arrivals[-1] - arrivals[0] + 1) - len(results)
    # each result's skip count grows by the gap to the previous pose taken
    for prev, r in zip(results, results[1:]):
        assert r.skipped - prev.skipped == r.arrival - prev.arrival - 1
    assert [r.index for r in results] == list(range(len(results)))
    assert st["source_fps"] > st["fps"] > 0


def test_results_come_from_the_worker_thread_and_latency_covers_produce():
    calls, on_publish = [], []
    src = ManualSource()
    with FrameLoop(src, sleeping_produce(5, calls),
                   on_result=lambda r: on_publish.append(threading.current_thread().name)) as loop:
        src.offer(1)
        r = loop.wait_result(2.0, after=-1)
        assert loop.latest_result() is r
    me = threading.get_ident()
    assert calls and all(tid != me for _, tid in calls)
    assert on_publish == ["ngif-frame-loop"]
    assert r.compute_ms >= 5.0 and r.latency_ms >= r.compute_ms
    assert r.timings["field"] == pytest.approx(3.0) and r.queries == 1000
    assert r.mesh is TINY and _pose_id(r.frame) == 1


def test_stats_are_json_and_name_the_stages():
    src = ManualSource()
    with FrameLoop(src, sleeping_produce(1)) as loop:
        assert json.loads(json.dumps(loop.stats()))["frames"] == 0   # before any frame too
        for i in range(1, 4):
            src.offer(i)
            assert loop.wait_result(2.0, after=i - 2) is not None    # pose i makes result i - 1
        st = json.loads(json.dumps(loop.stats()))
    assert st["frames"] == 3 and st["skipped"] == 0 and st["error"] is None
    assert list(st["stages_ms"]) == ["pose", "field", "grid", "mesh", "normals"]
    assert st["stages_ms"]["field"]["mean"] == pytest.approx(0.6)
    assert st["latency_ms"]["p95"] >= st["compute_ms"]["p50"] >= 1.0
    assert st["counters"] == {"queries": 1000.0}
    assert st["source"]["delivered"] == 3 and st["fps"] > 0


def test_close_while_the_source_runs_is_prompt_and_leaves_no_thread():
    with SequencePlayer(_seq(10, 240.0), loop=True) as player:
        loop = FrameLoop(player, sleeping_produce(2)).start()
        assert loop.wait_result(2.0) is not None
        t0 = time.monotonic()
        loop.close()
        assert time.monotonic() - t0 < 0.5
        assert "ngif-frame-loop" not in _our_threads()
        loop.close()                                    # idempotent
        assert not loop.running
        with pytest.raises(LoopStopped):
            loop.wait_result(1.0)
        assert "ngif-sequence-player" in _our_threads()  # the loop leaves its source alone
    assert _our_threads() == []


def test_close_while_waiting_for_a_first_pose_is_prompt():
    src = ManualSource()
    loop = FrameLoop(src, sleeping_produce(0)).start()
    assert loop.wait_result(0.02) is None and loop.latest_result() is None
    t0 = time.monotonic()
    loop.close()
    assert time.monotonic() - t0 < 0.5 and _our_threads() == []


def test_an_exception_in_produce_reaches_the_caller():
    src = ManualSource()
    n = []

    def produce(frame):
        n.append(1)
        if len(n) == 2:
            raise ValueError(f"field evaluation failed at pose {_pose_id(frame)}")
        return FrameOutput(TINY)

    loop = FrameLoop(src, produce).start()
    src.offer(1)
    assert loop.wait_result(2.0, after=-1) is not None
    src.offer(2)
    with pytest.raises(ValueError, match="field evaluation failed at pose 2"):
        loop.wait_result(2.0)
    with pytest.raises(ValueError, match="at pose 2"):
        loop.latest_result()
    assert not loop.running and "at pose 2" in loop.stats()["error"]
    loop._thread.join(1.0)
    assert _our_threads() == []
    loop.close()


def test_a_source_without_arrival_stamps():
    """Anything with latest()/stats() will do: a new object is a new pose, stamped when first seen."""
    class Bare:
        frame = None

        def latest(self):
            return self.frame

        def stats(self):
            return {}

    src = Bare()
    with FrameLoop(src, sleeping_produce(0)) as loop:
        src.frame = _pose(1)
        a = loop.wait_result(2.0, after=-1)
        assert loop.wait_result(0.02) is None           # the same object is not a new pose
        src.frame = _pose(2, t=0.0)                     # an older t is still a new pose
        b = loop.wait_result(2.0, after=a.index)
    assert (_pose_id(a.frame), _pose_id(b.frame), b.arrival) == (1, 2, 2)


# ----------------------------------------------------------------------------------------------
# every frame, in order


def test_run_sequence_makes_every_frame_in_order():
    calls = []
    results = list(run_sequence(_seq(7, 30.0), sleeping_produce(0, calls)))
    assert [_pose_id(r.frame) for r in results] == list(range(7))
    assert [r.arrival for r in results] == list(range(7)) and [r.index for r in results] == list(range(7))
    assert all(r.skipped == 0 and r.latency_ms == r.compute_ms for r in results)
    assert [r.frame.t for r in results] == pytest.approx([i / 30 for i in range(7)])
    assert all(tid == threading.get_ident() for _, tid in calls)
    some = list(run_sequence(_seq(7, 30.0), sleeping_produce(0), frames=[5, 2, 6]))
    assert [(r.index, r.arrival, _pose_id(r.frame)) for r in some] == [(0, 5, 5), (1, 2, 2), (2, 6, 6)]


def test_frame_loop_config_is_frozen():
    with pytest.raises(Exception):
        FrameLoopConfig().poll_s = 1.0  # type: ignore[misc]


def test_the_rates_fall_when_the_source_stops():
    """They were over the last results' own span, so ten seconds into silence the HUD still said
    31 meshes/s; while the loop runs they are over the window up to now."""
    src = ManualSource()
    with FrameLoop(src, sleeping_produce(0)) as loop:
        for i in range(1, 21):
            src.offer(i)
            loop.wait_result(2.0, after=i - 2)
            time.sleep(0.01)
        busy = loop.stats()["fps"]
        time.sleep(0.6)  # the source stops
        quiet = loop.stats()["fps"]
    assert busy > 20 and quiet < busy / 2, (busy, quiet)
