"""Live sources against real peers on loopback: the native socket protocol and VMC."""
import json
import socket
import time

import numpy as np
import pytest

from runtime.poses.socket_source import SocketConfig, SocketPoseSource, encode_frame
from runtime.poses.frame import PoseFrame, PoseSourceError


def _pose(i):
    p = np.zeros(72)
    p[5] = i * 1e-3
    return p


def _wait_until(condition, timeout=10.0):
    """Poll ``condition`` until it holds (True) or ``timeout`` seconds pass (False)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.01)
    return False


def _wait_for(src, n_received, timeout=10.0):
    return _wait_until(lambda: src.stats()["received"] >= n_received, timeout)


def _stream_tcp(addr, chunks):
    with socket.create_connection(addr) as c:
        for ch in chunks:
            c.sendall(ch)


def test_tcp_json_good_bad_nan_oversized():
    """1,000 messages with garbage, NaN and a 100 MB line: every good pose arrives, in order."""
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0", max_message=65536)) as src:
        good, chunks, bad = [], [], {"malformed": 0, "non_finite": 0, "oversized": 0}
        for i in range(1000):
            if i % 10 == 3:
                chunks.append(b'{"pose": [1, 2, oops\n' if i % 20 == 3 else b"\x00\xff garbage \x01\n")
                bad["malformed"] += 1
            elif i % 10 == 7:
                chunks.append(b'{"pose": [NaN' + b", 0" * 71 + b'], "t": 1}\n')
                bad["non_finite"] += 1
            elif i == 500:
                # 100 MB without a newline, sent in 1 MB pieces, then the end of the line
                chunks.extend([b"[" + b"1," * (512 * 1024 - 1)] * 100 + [b"1]\n"])
                bad["oversized"] += 1
            else:
                good.append(i)
                chunks.append(encode_frame(PoseFrame(_pose(i), np.array([0, 0, i * 0.01]), t=i * 0.01)))
        chunks.append(b'{"pose": [1, 2, 3]}\n')  # wrong length
        bad["malformed"] += 1
        _stream_tcp(src.address, chunks)
        assert _wait_for(src, 1001)
        got = src.drain()
        st = src.stats()
    assert [round(f.pose[5] * 1e3) for f in got] == good
    assert all(a.t < b.t for a, b in zip(got, got[1:]))
    for k, v in bad.items():
        assert st[k] == v, (k, st)
    assert st["dropped"] == sum(bad.values()) and st["delivered"] == len(good)


def test_tcp_msgpack_and_latest():
    import msgpack
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        msgs = [encode_frame(PoseFrame(_pose(i), np.zeros(3), t=float(i)), "msgpack") for i in range(50)]
        msgs.insert(10, msgpack.packb({"pose": [0.0] * 71}))
        _stream_tcp(src.address, msgs)
        assert _wait_for(src, 51)
        assert round(src.latest().pose[5] * 1e3) == 49
        assert len(src.drain()) == 50 and src.stats()["malformed"] == 1


def test_msgpack_maps_with_binary_keys_are_read():
    """A sender packing Python bytes keys (msgpack's use_bin_type) sends {b"pose": ...}: read as
    "pose"; a message without one names the keys it had."""
    import msgpack

    from runtime.poses.live import MessageError, frame_from_message
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        msgs = [msgpack.packb({b"pose": _pose(i).tolist(), b"trans": [0.0, 0.0, 0.0], b"t": float(i)}, use_bin_type=True)
                for i in range(5)]
        _stream_tcp(src.address, msgs)
        assert _wait_for(src, 5)
        got = src.drain()
    assert [round(f.pose[5] * 1e3) for f in got] == list(range(5)) and [f.t for f in got] == [0.0, 1.0, 2.0, 3.0, 4.0]
    with pytest.raises(MessageError, match=r"missing 'pose' \(or 'global_orient' \+ 'body_pose'\) \(keys: 'poses', 'trans'\)"):
        frame_from_message({"poses": [0.0] * 72, "trans": [0, 0, 0]}, 0.0)
    with pytest.raises(MessageError, match="an empty object"):
        frame_from_message({}, 0.0)


_P = np.random.default_rng(5).normal(scale=0.3, size=72)
_BODY = np.r_[_P[:66], np.zeros(6)]  # the 22 body joints, SMPL's hands at rest


@pytest.mark.parametrize("msg, want", [
    ({"pose": _P.tolist()}, _P),
    ({"pose": _P.reshape(24, 3).tolist()}, _P),  # numpy's tolist() of (24, 3)
    ({"pose": [_P.tolist()]}, _P),  # (1, 72)
    ({"global_orient": _P[:3].tolist(), "body_pose": _P[3:].tolist()}, _P),  # SMPL's names
    ({"global_orient": [_P[:3].tolist()], "body_pose": _P[3:66].reshape(21, 3).tolist()}, _BODY),  # SMPL-X's
    ({"pose": _P[:66].tolist()}, _BODY),  # SMPL-X / SMPL-H body
    ({"pose": _P[:66].tolist() + [0.5] * 90}, _BODY),  # a whole SMPL-H pose: its body
    ({"pose": _P[:66].tolist() + [0.5] * 99}, _BODY),  # a whole SMPL-X pose
    ({"pose": [_P[:66].tolist() + [0.5] * 90]}, _BODY),  # a batch of one: (1, 156)
    ({"pose": [_P.reshape(24, 3).tolist()]}, _P),  # (1, 24, 3)
    ({"pose": None, "global_orient": _P[:3].tolist(), "body_pose": _P[3:].tolist()}, _P),  # a null pose beside them
])
def test_a_pose_message_takes_the_shapes_smpl_tools_send(msg, want):
    """Senders built on SMPL or SMPL-X code send (24, 3) rows, global_orient + body_pose, or the 22
    body joints SMPL-X and SMPL-H share; each was refused as "expected 72 numbers" before, and
    ``transl`` (SMPL's own name) was ignored, so the body stood still."""
    from runtime.poses.live import frame_from_message
    f = frame_from_message({**msg, "trans": None, "transl": [[0.5, 1.0, 2.0]], "betas": [[0.25] * 10]}, 0.0)
    assert np.array_equal(f.pose, want) and f.trans.tolist() == [0.5, 1.0, 2.0] and f.betas.tolist() == [0.25] * 10


@pytest.mark.parametrize("msg, match", [
    ({"pose": np.tile(np.eye(3), (24, 1, 1)).tolist()}, "rotation matrices are not taken"),
    ({"pose": [np.tile(np.eye(3), (24, 1, 1)).tolist()]}, "rotation matrices are not taken"),  # a batch of one
    ({"pose": [_P.tolist(), _P.tolist()]}, "got 144"),  # a batch of two: which pose?
    ({"pose": [[0.0, 0.0, 0.0]] * 23 + [[0.0, 0.0]]}, "rows of numbers of one length"),
    ({"pose": [0.0] * 71}, r"expected 72 numbers \(24 joints' axis-angle\) or 66 \(22 body joints\), got 71"),
    ({"global_orient": [0.0, 0.0], "body_pose": [0.0] * 69}, "global_orient: expected 3 numbers"),
    ({"global_orient": [0.0] * 3, "body_pose": [0.0] * 60}, "body_pose: expected 69 numbers .* or 63 .*, got 60"),
    ({"pose": [["a", "b", "c"]] * 24}, "pose: non-numeric entry"),
    ({"pose": [0.0] * 72, "trans": [[0.0, 0.0], [0.0]]}, "trans: expected numbers, or rows"),
])
def test_a_pose_message_of_another_shape_is_refused_naming_it(msg, match):
    from runtime.poses.live import MessageError, frame_from_message
    with pytest.raises(MessageError, match=match):
        frame_from_message(msg, 0.0)


def test_the_readmes_sender_example_streams_poses_that_move_the_right_arm(default_body):
    """The README's example of a sender in the user's own code, run as written (fewer poses, faster,
    to this test's port): every pose arrives, and joint 17 lowers the right arm as it says."""
    import re
    from pathlib import Path

    from runtime.body import pose_body
    from runtime.skeleton import JOINT_INDEX
    readme = (Path(__file__).resolve().parents[3] / "README.md").read_text()
    code = readme.split("<!-- the sender example:", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    code = "\n".join(line[2:] for line in code.splitlines())  # the list item's indent
    with SocketPoseSource(SocketConfig("udp://127.0.0.1:0")) as src:
        port = src.address[1]
        fast = re.sub(r"range\(300\)", "range(12)", code).replace("time.sleep(1 / 30)", "time.sleep(0.02)")
        fast = fast.replace('("127.0.0.1", 9750)', f'("127.0.0.1", {port})')
        assert fast.count(str(port)) == 1 and "range(12)" in fast and "sleep(0.02)" in fast
        exec(compile(fast, "README.md sender example", "exec"), {})
        assert _wait_for(src, 12)
        got = src.drain()
    assert len(got) == 12 and all(a.t < b.t for a, b in zip(got, got[1:]))
    wrist, shoulder = JOINT_INDEX["right_wrist"], JOINT_INDEX["right_shoulder"]
    for f in got:
        J = pose_body(default_body, f.pose[None]).joints[0]
        down = J[shoulder, 1] - J[wrist, 1]  # how far the wrist hangs below the shoulder
        assert down == pytest.approx(np.sin(f.pose[3 * shoulder + 2]) * np.linalg.norm(J[wrist] - J[shoulder]), abs=0.03)


def test_udp_datagrams_and_stale_order():
    with SocketPoseSource(SocketConfig("udp://127.0.0.1:0", max_message=4096)) as src:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ts = [0.0, 0.1, 0.2, 0.15, 0.3]  # 0.15 arrives late: stale
        for i, t in enumerate(ts):
            s.sendto(encode_frame(PoseFrame(_pose(i), np.zeros(3), t=t)), src.address)
        s.sendto(b"x" * 5000, src.address)  # over the size limit
        s.sendto(json.dumps({"pose": [0.0] * 72, "trans": [0, 0, float("inf")]}).encode(), src.address)
        s.close()
        assert _wait_for(src, 7)
        got = [f.t for f in src.drain()]
        st = src.stats()
    assert got == [0.0, 0.1, 0.2, 0.3]
    assert st["stale"] == 1 and st["oversized"] == 1 and st["non_finite"] == 1


def test_flood_keeps_memory_bounded_and_newest_wins():
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0", queue=256)) as src:
        n = 5000
        _stream_tcp(src.address, [b"".join(encode_frame(PoseFrame(_pose(i), np.zeros(3), t=i * 1e-3))
                                           for i in range(n))])
        assert _wait_for(src, n)
        assert round(src.latest().pose[5] * 1e3) == n - 1
        got = src.drain()
        st = src.stats()
    # the queue keeps 256; of the rest, what came faster than the source reads was never read
    assert len(got) == 256 and st["overflow"] + st["over_rate"] == n - 256 and st["over_rate"] > 0
    assert round(got[-1].pose[5] * 1e3) == n - 1


def test_too_many_peers_are_refused():
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0", max_peers=2)) as src:
        conns = [socket.create_connection(src.address) for _ in range(4)]
        assert _wait_until(lambda: src.stats()["refused_peers"] >= 2)
        assert src.stats()["refused_peers"] == 2
        for c in conns:
            c.close()


def test_vmc_bones_round_trip():
    pytest.importorskip("pythonosc")
    from pythonosc.udp_client import SimpleUDPClient
    from runtime.body.rotations import matrix_to_axis_angle, quaternion_to_matrix
    from runtime.poses.vmc import HUMAN_BODY_BONES_TO_SMPL, VmcConfig, VmcPoseSource
    from runtime.skeleton import JOINT_INDEX

    rng = np.random.default_rng(7)
    pelvis_rest = np.array([0.0, -0.2, 0.03])
    with VmcPoseSource(VmcConfig(port=0), pelvis_rest=pelvis_rest) as src:
        client = SimpleUDPClient(*src.address)
        sent = {}
        for bone in ("Hips", "Spine", "Chest", "LeftUpperArm", "RightLowerLeg", "Head", "LeftHand"):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)  # Unity order x, y, z, w
            sent[bone] = q
            client.send_message("/VMC/Ext/Bone/Pos", [bone, 0.0, 0.9 if bone == "Hips" else 0.1, 0.0, *map(float, q)])
        client.send_message("/VMC/Ext/Bone/Pos", ["LeftEye", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # ignored
        client.send_message("/VMC/Ext/Bone/Pos", ["Spine", "bad"])  # malformed
        client.send_message("/VMC/Ext/Root/Pos", ["root", 1.0, 0.0, 2.0, 0.0, 0.0, 0.0, 1.0])
        client.send_message("/VMC/Ext/T", [12.5])  # a datagram of its own: the sender's clock, no pose
        # the stream's first frame (no frame learnt yet): each datagram that moved a bone (or the
        # root) gives the pose as it stands: 7 bones, the root
        _wait_until(lambda: src.stats()["delivered"] >= 8)
        f = src.latest()
        st = src.stats()
    assert f is not None and st["delivered"] == 8 and st["malformed"] == 1
    M = np.diag([-1.0, 1.0, 1.0])  # Unity's left-handed X mirrored
    for bone, q in sent.items():
        x, y, z, w = q
        R_unity = quaternion_to_matrix(np.array([w, x, y, z]))
        expect = matrix_to_axis_angle(M @ R_unity @ M)
        j = JOINT_INDEX[HUMAN_BODY_BONES_TO_SMPL[bone]]
        got = f.pose[3 * j:3 * j + 3]
        np.testing.assert_allclose(_aa_to_R(got), _aa_to_R(expect), atol=1e-6)  # OSC sends float32
    # hips at (0, 0.9, 0) under a root at Unity (1, 0, 2) -> ours (-1, 0.9, 2); trans = that - pelvis
    np.testing.assert_allclose(f.trans, np.array([-1.0, 0.9, 2.0]) - pelvis_rest, atol=1e-6)
    untouched = JOINT_INDEX["right_elbow"]
    assert np.allclose(f.pose[3 * untouched:3 * untouched + 3], 0)


def _aa_to_R(aa):
    from runtime.body.rotations import axis_angle_to_matrix
    return axis_angle_to_matrix(aa)


def test_ngif_send_streams_a_motion_file(walk_seq):
    from app.cli import main
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        url = "tcp://%s:%d" % src.address
        assert main(["send", str(DEFAULT_MOTION_PATH), "--to", url, "--speed", "0", "--frames", "100", "--quiet"]) == 0
        assert _wait_for(src, 100)
        got = src.drain()
    # every frame of the file with --keep-calibration; without, from the frame after the walk's T-pose
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        url = "tcp://%s:%d" % src.address
        assert main(["send", str(DEFAULT_MOTION_PATH), "--to", url, "--speed", "0", "--frames", "100", "--quiet",
                     "--keep-calibration"]) == 0
        assert _wait_for(src, 100)
        kept = src.drain()
    assert len(got) == len(kept) == 100
    np.testing.assert_allclose(np.stack([f.pose for f in got]), walk_seq.poses[1:101], atol=1e-12)
    np.testing.assert_allclose(np.stack([f.pose for f in kept]), walk_seq.poses[:100], atol=1e-12)
    np.testing.assert_allclose([f.t for f in got], np.arange(100) / walk_seq.fps, atol=1e-9)


def test_ngif_send_to_nobody_is_a_clear_error(capsys):
    from app.cli import main
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    with socket.socket() as s:  # bound but not listening: the port is ours and refuses connections
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert main(["send", str(DEFAULT_MOTION_PATH), "--to", f"tcp://127.0.0.1:{port}", "--quiet"]) == 2
    assert "cannot connect" in capsys.readouterr().err


def test_input_that_used_to_kill_the_io_thread_is_counted_and_good_poses_follow():
    """A 400-digit integer (float() overflows), a 400-digit t, 50k nested brackets, bad UTF-8."""
    bad = [b'{"pose": [' + b"1" * 400 + b', 0' * 71 + b']}\n', b'{"pose": [0' + b', 0' * 71 + b'], "t": ' + b"9" * 400 + b'}\n',
           b"[" * 50_000 + b"\n", b'{"pose": "\xff\xfe"}\n', b"1" * 5000 + b"\n"]
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        _stream_tcp(src.address, bad + [encode_frame(PoseFrame(_pose(7), np.zeros(3), t=1.0))])
        assert _wait_for(src, len(bad) + 1)
        st = src.stats()
        assert round(src.latest().pose[5] * 1e3) == 7
    assert st["non_finite"] == 2 and st["malformed"] == 3 and st["internal_errors"] == 0
    assert st["last_error"].startswith("127.0.0.1:")  # the peer is named


def test_vmc_flood_uses_one_thread_and_keeps_serving():
    """20,000 datagrams as fast as they go: python-osc's threading server spawned a thread per datagram."""
    import threading
    from pythonosc.udp_client import SimpleUDPClient
    from runtime.poses.vmc import VmcConfig, VmcPoseSource
    with VmcPoseSource(VmcConfig(port=0), pelvis_rest=np.zeros(3)) as src:
        client = SimpleUDPClient(*src.address)
        threads = threading.active_count()
        most = threads
        for i in range(20_000):
            client.send_message("/VMC/Ext/Bone/Pos", ["Hips", 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
            client.send_message("/VMC/Ext/T", [float(i)])
            if i % 500 == 0:
                most = max(most, threading.active_count())

        from app.fuzz.seeds import vmc_bundle
        last = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def newest_arrives() -> bool:  # UDP: the kernel drops what a full buffer cannot take, so resend
            last.sendto(vmc_bundle(t=1e6), src.address)  # one datagram: its bones, stamped with its T
            return _wait_until(lambda: (f := src.latest()) is not None and f.t == 1e6, timeout=0.2)

        assert _wait_until(newest_arrives, timeout=20)
        assert src.stats()["delivered"] > 10  # what a quarter of a core handles of the flood (max_share)
        last.close()
    assert most == threads


@pytest.mark.parametrize("framing", ["no T", "T first", "T last"])
def test_vmc_poses_need_no_t_and_take_their_own_bundles_bones(framing):
    """/VMC/Ext/T is the sender's clock, not the end of a frame: Virtual Motion Capture may send it
    on a status period or not at all (no pose ever came before), SlimeVR first in its bundle (each
    pose came one frame late). Every bundle gives its own bones, stamped with its T when it has one."""
    pytest.importorskip("pythonosc")
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import build_msg
    from runtime.poses.vmc import VmcConfig, VmcPoseSource

    def bundle(k: int) -> bytes:
        b = OscBundleBuilder(IMMEDIATELY)
        t = [build_msg("/VMC/Ext/T", [100.0 + k])] if framing != "no T" else []
        bones = [build_msg("/VMC/Ext/Bone/Pos", ["Hips", 0.0, 0.9 + 0.01 * k, 0.0, 0.0, 0.0, 0.0, 1.0])]
        for m in (t + bones if framing == "T first" else bones + t):
            b.add_content(m)
        return b.build().dgram

    with VmcPoseSource(VmcConfig(port=0), pelvis_rest=np.zeros(3)) as src, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        got = []
        for k in range(5):
            s.sendto(bundle(k), src.address)
            assert _wait_until(lambda: len(got) > k or bool(got.extend(src.drain())) and len(got) > k), (framing, k)
    for k, f in enumerate(got):
        assert f.trans[1] == pytest.approx(0.9 + 0.01 * k, abs=1e-6)  # this bundle's hips, not the last one's
        if framing != "no T":
            assert f.t == 100.0 + k


def _fuzz_corpus(target, n, seed):
    """``n`` messages of the fuzz harness's corpus for ``target`` (mutated from a valid one)."""
    import random
    from app.fuzz.targets import TARGETS, native_message_case, vmc_datagram_case
    ctx = TARGETS[target].setup()
    make = vmc_datagram_case if target == "vmc_osc" else native_message_case
    rnd = random.Random(seed)
    return [make(rnd, ctx) for _ in range(n)]


class _Collector:
    """Drains a source and keeps the good poses (t from T0, pose[5] the marker), in arrival order."""
    T0 = 1e6

    def __init__(self, src):
        self.src, self.good = src, []

    def poll(self):
        self.good += [round(f.t - self.T0) for f in self.src.drain()
                      if self.T0 <= f.t < self.T0 + 1e5 and f.t == round(f.t)]
        return self.good


def test_tcp_peers_sending_the_fuzz_corpus_never_cost_a_good_pose():
    """A good peer streams 300 poses while two others send 300 fuzzed JSON lines and 300 fuzzed
    msgpack messages on their own connections (reconnecting when dropped, as a sender would)."""
    n = 300
    corpus = {"json": _fuzz_corpus("native_json", n, 1), "msgpack": _fuzz_corpus("native_msgpack", n, 2)}
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        got = _Collector(src)
        good = socket.create_connection(src.address)
        fuzzers = {"json": None, "msgpack": None}
        for i in range(n):
            good.sendall(encode_frame(PoseFrame(_pose(i), np.zeros(3), t=_Collector.T0 + i)))
            for fmt, conn in fuzzers.items():
                try:
                    if conn is None:
                        conn = fuzzers[fmt] = socket.create_connection(src.address)
                    conn.sendall(corpus[fmt][i] + (b"\n" if fmt == "json" else b""))
                except OSError:  # the source dropped this peer (a corrupt msgpack stream): reconnect
                    conn.close()
                    fuzzers[fmt] = None
            got.poll()
        # (10 s ran out once, the machine loaded five times over)
        assert _wait_until(lambda: len(got.poll()) >= n, timeout=30.0)
        st = src.stats()
        good.close()
        for conn in fuzzers.values():
            if conn is not None:
                conn.close()
    assert got.good == list(range(n))
    assert st["dropped"] >= 20 and st["internal_errors"] == 0, st


def test_udp_and_vmc_peers_sending_the_fuzz_corpus_never_cost_a_good_pose():
    """Good datagrams interleaved with fuzzed ones (native JSON and msgpack, then VMC) from another
    peer: each good pose arrives, in order."""
    from runtime.poses.vmc import VmcConfig, VmcPoseSource
    from app.fuzz.seeds import vmc_bundle
    n = 200
    fuzz = [m for pair in zip(_fuzz_corpus("native_json", n, 3), _fuzz_corpus("native_msgpack", n, 4)) for m in pair]
    sources = [(SocketPoseSource(SocketConfig("udp://127.0.0.1:0")),
                lambda i: encode_frame(PoseFrame(_pose(i), np.zeros(3), t=_Collector.T0 + i)), fuzz),
               (VmcPoseSource(VmcConfig(port=0), pelvis_rest=np.zeros(3)),
                lambda i: vmc_bundle(t=_Collector.T0 + i), _fuzz_corpus("vmc_osc", 2 * n, 5))]
    for src, good_datagram, corpus in sources:
        with src:
            got = _Collector(src)
            good, bad = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            for i in range(n):
                for m in corpus[2 * i:2 * i + 2]:
                    try:
                        bad.sendto(m, src.address)
                    except OSError:  # over the largest UDP datagram: cannot be sent at all
                        pass
                good.sendto(good_datagram(i), src.address)
                assert _wait_until(lambda: i in got.poll()), (type(src).__name__, i)  # paced: UDP drops when full
            st = src.stats()
            good.close()
            bad.close()
        assert got.good == list(range(n)), type(src).__name__
        assert st["malformed"] > 50 and st["internal_errors"] == 0, st


def test_a_live_url_scheme_is_read_in_any_case():
    """``TCP://`` is ``tcp://`` (URL schemes are case-insensitive, and parse_url reads them so);
    another scheme is refused naming the three."""
    from app.verbs.motion import open_live
    src = open_live("TCP://127.0.0.1:0")
    try:
        assert src.address[1] > 0
    finally:
        src.close()
    with pytest.raises(PoseSourceError, match="expected tcp://HOST:PORT, udp://HOST:PORT or vmc://HOST:PORT"):
        open_live("osc://127.0.0.1:9000")
    with pytest.raises(PoseSourceError, match="port 99999: expected 0 to 65535"):  # it was 'expected tcp://...'
        open_live("tcp://127.0.0.1:99999")


def test_finite_but_huge_values_are_refused_like_a_files_and_good_poses_follow():
    """1e300 is finite: it passed the NaN check and killed the frame loop (a grid of negative size).
    Live messages are held to the limits files are read with."""
    big = [b'{"pose": [0' + b', 0' * 71 + b'], "trans": [1e300, 0, 0]}\n',
           b'{"pose": [1e200' + b', 0' * 71 + b']}\n',
           b'{"pose": [0' + b', 0' * 71 + b'], "betas": [1e9]}\n']
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        _stream_tcp(src.address, big + [encode_frame(PoseFrame(_pose(3), np.array([1.0, 0.9, 2.0]), t=1.0))])
        assert _wait_for(src, len(big) + 1)
        st = src.stats()
        assert src.latest().trans[0] == 1.0
    assert st["malformed"] == 3 and st["delivered"] == 1 and "betas: a value of magnitude 1e+09, over 1000" in st["last_error"]


def test_vmc_huge_positions_and_quaternions_are_refused():
    """OSC doubles reach 1e308: finite, and beyond any pose."""
    pytest.importorskip("pythonosc")
    from pythonosc.osc_message_builder import OscMessageBuilder
    from runtime.poses.vmc import VmcConfig, VmcPoseSource

    def message(address, name, values):
        b = OscMessageBuilder(address)
        b.add_arg(name)
        for v in values:
            b.add_arg(float(v), "d")  # 64-bit, as some senders write them
        return b.build().dgram
    with VmcPoseSource(VmcConfig(port=0), pelvis_rest=np.zeros(3)) as src, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for m in (message("/VMC/Ext/Root/Pos", "root", [1e300, 0, 0, 0, 0, 0, 1]),
                  message("/VMC/Ext/Bone/Pos", "Hips", [0, 0.9, 0, 1e300, 0, 0, 1]),
                  message("/VMC/Ext/Bone/Pos", "Hips", [0, 0.9, 0, 0, 0, 0, 1])):
            s.sendto(m, src.address)
        assert _wait_until(lambda: src.stats()["received"] >= 3)
        st = src.stats()
        f = src.latest()
    assert st["malformed"] == 2 and st["delivered"] == 1 and np.allclose(f.trans, [0.0, 0.9, 0.0])


def test_idle_tcp_peers_give_their_places_to_new_senders():
    """max_peers connections that send nothing (or trickle bytes) locked every real sender out."""
    cfg = SocketConfig("tcp://127.0.0.1:0", max_peers=3, idle_evict=0.3)
    with SocketPoseSource(cfg) as src:
        idle = [socket.create_connection(src.address) for _ in range(3)]
        idle[0].sendall(b'{"pose": [0')  # a slow loris: bytes, never a whole message
        time.sleep(0.1)
        early = socket.create_connection(src.address)  # the idle peers are too young to give way
        assert _wait_until(lambda: src.stats()["refused_peers"] >= 1)
        early.close()
        time.sleep(0.4)
        with socket.create_connection(src.address) as c:
            c.sendall(encode_frame(PoseFrame(_pose(9), np.zeros(3), t=1.0)))
            assert _wait_until(lambda: src.latest() is not None)
        st = src.stats()
        for s in idle:
            s.close()
    assert round(src.latest().pose[5] * 1e3) == 9 and "no pose for over 0.3 s" in st["last_error"]


def test_a_vmc_message_of_unknown_type_tags_is_malformed_and_logs_nothing(caplog):
    """python-osc logged a warning for each message with a type tag it does not read."""
    from runtime.poses.vmc import VmcReceiver
    r = VmcReceiver(np.zeros(3))
    msg = b"/VMC/Ext/Bone/Pos\x00\x00\x00,sQ\x00Hips\x00\x00\x00\x00"
    with caplog.at_level("WARNING"):
        for _ in range(50):
            r.handle_datagram(msg, "peer:1")
    st = r.box.snapshot()
    assert st["malformed"] == 50 and "type tag 'Q'" in st["last_error"] and not caplog.records


def _every_bone_bundle(positions: dict | None = None, rotations: dict | None = None) -> bytes:
    """An OSC bundle of a /VMC/Ext/Bone/Pos for every bone the receiver maps: ``positions`` {bone: (x,
    y, z)} and ``rotations`` {bone: Unity (x, y, z, w)} where given, the origin and identity elsewhere."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import build_msg
    from runtime.poses.vmc import HUMAN_BODY_BONES_TO_SMPL
    b = OscBundleBuilder(IMMEDIATELY)
    for bone in HUMAN_BODY_BONES_TO_SMPL:
        p = (positions or {}).get(bone, (0.0, 0.0, 0.0))
        q = (rotations or {}).get(bone, (0.0, 0.0, 0.0, 1.0))
        b.add_content(build_msg("/VMC/Ext/Bone/Pos", [bone, *map(float, p), *map(float, q)]))
    return b.build().dgram


def test_vmc_rotations_are_taken_from_unitys_t_pose_onto_the_bodys_rest(default_body):
    """VMC's rotations are relative to Unity's humanoid T-pose (straight legs, arms out); the
    default body's rest bends its knees about 9 degrees. A sender in T-pose gives straight legs and
    level arms, and a knee bent 90 degrees bends 90 (it was 81.6)."""
    from runtime.body import pose_body, shape_body
    from runtime.body.rotations import axis_angle_to_matrix, matrix_to_quaternion
    from runtime.poses.vmc import VmcReceiver
    from runtime.skeleton import JOINT_INDEX as JI
    J = shape_body(default_body, None)[1][0]
    r = VmcReceiver(J[0], rest_joints=J)

    def send(bent_knee: float) -> np.ndarray:
        w, x, y, z = matrix_to_quaternion(axis_angle_to_matrix(np.array([np.radians(bent_knee), 0, 0])))
        r.handle_datagram(_every_bone_bundle({"Hips": (0.0, 0.9, 0.0)}, {"RightLowerLeg": (x, y, z, w)}), "peer:1")
        f = r.box.latest()
        return pose_body(default_body, f.pose[None], trans=f.trans[None], with_vertices=False).joints[0]

    def unit(v):
        return v / np.linalg.norm(v)

    P = send(0.0)
    for s, x in (("left", 1.0), ("right", -1.0)):
        for a, b in (("hip", "knee"), ("knee", "ankle")):
            assert np.degrees(np.arccos(unit(P[JI[f"{s}_{b}"]] - P[JI[f"{s}_{a}"]]) @ [0, -1, 0])) < 0.5, (s, a)
        for a, b in (("shoulder", "elbow"), ("elbow", "wrist")):
            assert np.degrees(np.arccos(unit(P[JI[f"{s}_{b}"]] - P[JI[f"{s}_{a}"]]) @ [x, 0, 0])) < 0.5, (s, a)
    P = send(90.0)
    thigh, shin = (unit(P[JI[b]] - P[JI[a]]) for a, b in (("right_hip", "right_knee"), ("right_knee", "right_ankle")))
    assert np.degrees(np.arccos(thigh @ shin)) == pytest.approx(90.0, abs=0.5)
    assert np.degrees(np.arccos(unit(P[JI["left_ankle"]] - P[JI["left_knee"]]) @ [0, -1, 0])) < 0.5


@pytest.mark.parametrize("scale", [True, False])
def test_vmc_hips_are_scaled_by_the_legs_so_any_avatar_stands_on_the_floor(default_body, scale):
    """VMC sends the hips in the sender's metres: a VTuber avatar smaller than the body moved it with
    its own hips height and strides, sinking it 0.1-0.4 m into the floor (a review's finding). The
    hips are scaled by the body's thigh + shin over the avatar's (its LowerLeg and Foot bones' local
    positions), as a BVH's root is: avatars of 0.5-0.93 m hips put the body's soles at one height."""
    from runtime.body import pose_body, shape_body
    from runtime.poses.vmc import VmcReceiver, leg_length
    J = shape_body(default_body, None)[1][0]
    soles, steps = [], []
    for hips in (0.93, 0.7, 0.5):
        r = VmcReceiver(J[0], rest_joints=J, scale_translation=scale)
        k = hips / 0.93  # an adult's proportions, scaled
        r.handle_datagram(_every_bone_bundle({"Hips": (0.0, hips, 0.3 * k), **{
            f"{s}{b}": (0.0, -0.4 * k, 0.0) for s in ("Left", "Right") for b in ("LowerLeg", "Foot")}}), "peer:1")
        f = r.box.latest()
        soles.append(float(pose_body(default_body, f.pose[None], trans=f.trans[None]).vertices[0][:, 1].min()))
        steps.append(float(f.trans[2]))  # a step forward of 0.3 of the avatar's leg scale
    if scale:
        assert max(soles) - min(soles) < 1e-6 and max(steps) - min(steps) < 1e-6, (soles, steps)
        assert r.translation_scale() == pytest.approx(leg_length(J) / (0.8 * 0.5 / 0.93), rel=1e-6)  # thigh + shin (OSC floats)
    else:
        assert soles[0] - soles[2] == pytest.approx(0.43, abs=1e-6)  # the sender's metres: 0.43 m lower


def test_a_msgpack_stream_in_bursts_and_one_oversized_message_keep_the_peer():
    """Before, a message pending when 64 KiB more arrived overflowed the unpacker: the peer was
    dropped as "oversized" after 245 of 524 poses (ngif send --speed 0). A whole message over the
    limit is now skipped and the stream goes on (held until whole, up to twice the limit: a read
    may end anywhere in it); one still arriving past twice the limit ends the peer."""
    import msgpack
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        good = [encode_frame(PoseFrame(_pose(i), np.zeros(3), t=float(i)), "msgpack") for i in range(600)]
        big = msgpack.packb({"pose": [0.0] * 72, "t": 600.5, "pad": "x" * 70_000})
        last = encode_frame(PoseFrame(_pose(601), np.zeros(3), t=601.0), "msgpack")
        _stream_tcp(src.address, [b"".join(good), big[:30_000], big[30_000:], last])
        assert _wait_for(src, 602)
        st = src.stats()
        assert st["delivered"] == 601 and st["oversized"] == 1, st
        assert round(src.latest().pose[5] * 1e3) == 601
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        with socket.create_connection(src.address) as c:
            huge = msgpack.packb({"pose": [0.0] * 72, "pad": "x" * 200_000})
            c.sendall(good[0] + big[:68_000])  # still arriving, over the limit but within twice it
            time.sleep(0.3)
            assert src.stats()["oversized"] == 0
            c.sendall(big[68_000:] + huge[:140_000])  # that one whole (skipped); this one past twice the limit
            assert _wait_until(lambda: src.stats()["oversized"] == 2)
            assert _wait_until(lambda: c.recv(1) == b"")  # the peer was let go
        assert src.stats()["delivered"] == 1


def test_a_msgpack_stream_whose_first_message_is_no_map_or_follows_a_space():
    """The first byte chose the format: an array first made the connection JSON, and every later
    msgpack pose was lost as "not JSON"; a space before the stream was read as the integer 32."""
    import msgpack
    for lead in (msgpack.packb([1, 2, 3]), b" \r\n"):
        with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
            msgs = [encode_frame(PoseFrame(_pose(i), np.zeros(3), t=float(i)), "msgpack") for i in range(10)]
            _stream_tcp(src.address, [lead + msgs[0]] + msgs[1:])
            assert _wait_until(lambda: src.stats()["delivered"] == 10)
            assert src.stats()["malformed"] == (1 if lead.strip() else 0), src.stats()


def test_what_a_peer_leaves_unfinished_is_counted():
    """A last JSON line without its newline is a whole pose; a msgpack message cut off is malformed
    (both were dropped uncounted)."""
    with SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")) as src:
        _stream_tcp(src.address, [encode_frame(PoseFrame(_pose(7), np.zeros(3), t=1.0)).rstrip(b"\n")])
        assert _wait_until(lambda: src.stats()["delivered"] == 1)
        _stream_tcp(src.address, [encode_frame(PoseFrame(_pose(8), np.zeros(3), t=2.0), "msgpack")[:300]])
        assert _wait_until(lambda: src.stats()["malformed"] == 1)
        assert "cut off" in src.stats()["last_error"]


def test_a_udp_port_in_use_is_refused_and_a_burst_fits_the_buffer():
    with SocketPoseSource(SocketConfig("udp://127.0.0.1:0")) as src:
        with pytest.raises(PoseSourceError, match="cannot listen"):  # SO_REUSEADDR let two UDP listeners share it
            SocketPoseSource(SocketConfig(f"udp://127.0.0.1:{src.address[1]}"))
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(500):  # as fast as the loop goes, 700 bytes each
            s.sendto(encode_frame(PoseFrame(_pose(i), np.zeros(3), t=float(i)), "msgpack"), src.address)
        s.close()
        assert _wait_until(lambda: src.stats()["received"] >= 500)
        st = src.stats()
        assert st["delivered"] + st["overflow"] == 500  # whatever the system dropped is counted


def test_a_malformed_ipv6_address_is_a_clear_error():
    with pytest.raises(PoseSourceError, match=r"tcp://\[::1:9: expected tcp://HOST:PORT"):
        SocketPoseSource(SocketConfig("tcp://[::1:9"))


def test_a_pose_far_older_than_the_newest_restarts_the_stream_and_is_counted():
    from runtime.poses.live import PoseMailbox
    box = PoseMailbox()
    for t in (10.0, 9.5, 8.9, 9.0):
        box.offer(PoseFrame(_pose(0), np.zeros(3), t=t))
    st = box.snapshot()
    assert st["stale"] == 1 and st["restarts"] == 1 and box.latest().t == 9.0


@pytest.mark.parametrize("proto", ["tcp", "udp"])
def test_ngif_send_loop_waits_for_a_receiver_that_restarts(proto):
    """With --loop a receiver going away (a preview restarting) ended the sender at once (UDP at the
    first "port unreachable"); it is waited for, and the motion goes on when it is back."""
    import threading
    from app.cli import main
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    first = SocketPoseSource(SocketConfig(f"{proto}://127.0.0.1:0")).start()
    port = first.address[1]
    rc = []
    t = threading.Thread(target=lambda: rc.append(main(["send", str(DEFAULT_MOTION_PATH), "--to",
                                                        f"{proto}://127.0.0.1:{port}", "--loop", "--speed", "4",
                                                        "--frames", "700", "--quiet"])))
    t.start()
    try:
        assert _wait_until(lambda: first.stats()["delivered"] >= 30)
    finally:
        first.close()
    time.sleep(1.0)  # nobody there: the sender waits
    with SocketPoseSource(SocketConfig(f"{proto}://127.0.0.1:{port}")) as again:
        assert _wait_until(lambda: again.stats()["delivered"] >= 30, timeout=20)
        t.join(timeout=60)
    assert rc == [0]


def test_ngif_send_loop_waits_for_a_receiver_not_started_yet():
    """``ngif send --loop`` started before the preview gave up at once ("cannot connect"); it waits.
    Without --loop it still refuses in one line."""
    import threading
    from app.cli import main
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # a port nobody listens on, for now
    assert main(["send", str(DEFAULT_MOTION_PATH), "--to", f"tcp://127.0.0.1:{port}", "--quiet"]) == 2
    rc = []
    t = threading.Thread(target=lambda: rc.append(main(["send", str(DEFAULT_MOTION_PATH), "--to",
                                                        f"tcp://127.0.0.1:{port}", "--loop", "--speed", "4",
                                                        "--frames", "60", "--quiet"])))
    t.start()
    time.sleep(1.2)  # the sender waits meanwhile
    assert t.is_alive()
    with SocketPoseSource(SocketConfig(f"tcp://127.0.0.1:{port}")) as late:
        assert _wait_until(lambda: late.stats()["delivered"] >= 30, timeout=20)
        t.join(timeout=60)
    assert rc == [0]


_VMC_BONES = ["Hips", "LeftUpperLeg", "RightUpperLeg", "LeftLowerLeg", "RightLowerLeg", "LeftFoot", "RightFoot",
              "Spine", "Chest", "Neck", "Head", "LeftShoulder", "RightShoulder", "LeftUpperArm", "RightUpperArm",
              "LeftLowerArm", "RightLowerArm", "LeftHand", "RightHand", "LeftToes", "RightToes", "UpperChest"]


def _vmc_frame(k: int, framing: str) -> list[bytes]:
    """Frame ``k`` of a sender whose left thigh and right upper arm both turn 2 degrees a frame, as
    datagrams: ``vmcapp`` as Virtual Motion Capture sends (bundles of 8 bones, then the rest with
    the root, OK and T), ``sample`` as the protocol's sample (root, bones, OK, T each on its own)."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import build_msg
    a = np.radians(2.0 * k) / 2

    def bone(name):
        q = {"LeftUpperLeg": (np.sin(a), 0, 0, np.cos(a)), "RightUpperArm": (0, 0, np.sin(a), np.cos(a))}.get(name, (0, 0, 0, 1))
        return build_msg("/VMC/Ext/Bone/Pos", [name, 0.0, 0.9 if name == "Hips" else 0.1, 0.0, *map(float, q)])

    def bundle(msgs):
        b = OscBundleBuilder(IMMEDIATELY)
        for m in msgs:
            b.add_content(m)
        return b.build().dgram
    root = build_msg("/VMC/Ext/Root/Pos", ["root", 0.0, 0.0, 0.01 * k, 0.0, 0.0, 0.0, 1.0])
    ok, t = build_msg("/VMC/Ext/OK", [1]), build_msg("/VMC/Ext/T", [100.0 + k / 30])
    if framing == "vmcapp":
        return [bundle([bone(b) for b in _VMC_BONES[:8]]), bundle([bone(b) for b in _VMC_BONES[8:16]]),
                bundle([bone(b) for b in _VMC_BONES[16:]] + [root, ok, t])]
    if framing == "single":  # a message a bone, no T, no OK
        return [root.dgram] + [bone(b).dgram for b in _VMC_BONES]
    if framing == "status":  # two bundles, T now and then, in the first one (mid-frame)
        return [bundle([bone(b) for b in _VMC_BONES[:11]] + ([t] if k % 10 == 3 else [])),
                bundle([bone(b) for b in _VMC_BONES[11:]] + [root])]
    return [root.dgram, bundle([bone(b) for b in _VMC_BONES]), ok.dgram, t.dgram]


@pytest.mark.parametrize("framing", ["vmcapp", "sample", "single", "status"])
def test_a_vmc_frame_in_several_datagrams_is_one_whole_pose(framing):
    """A pose per datagram gave Virtual Motion Capture's frames (13 bones a bundle) as five poses,
    one with the new thigh and the old arm, on two clocks (the sender's T and ours); senders with
    no T, or T on a status period mid-frame, frame by where the stream repeats itself."""
    pytest.importorskip("pythonosc")
    from runtime.poses.vmc import VmcReceiver
    from runtime.skeleton import JOINT_INDEX
    r = VmcReceiver(np.zeros(3))
    got = []
    for k in range(40):
        for d in _vmc_frame(k, framing):
            r.handle_datagram(d, "sender")
        got += [(k, f) for f in r.box.drain()]
    got = [f for k, f in got if k > 0]  # frame 0: datagram by datagram, before the stream's frames are known
    assert len(got) == 39  # one pose a frame
    ks = []
    for f in got:
        hip = np.linalg.norm(f.pose[3 * JOINT_INDEX["left_hip"]:][:3])
        arm = np.linalg.norm(f.pose[3 * JOINT_INDEX["right_shoulder"]:][:3])
        assert hip == pytest.approx(arm, abs=1e-6), (f.t, hip, arm)  # never a torn pose
        k = round(np.degrees(hip) / 2)
        assert f.trans[2] == pytest.approx(0.01 * k, abs=1e-6)  # the frame's root with the frame's bones
        if framing in ("vmcapp", "sample"):
            # on the sender's clock: its T (the protocol's sample sends T after the bones: the last T
            # carried on by the time since it came)
            assert 100.0 + (k - 1) / 30 < f.t <= 100.0 + k / 30 + 1e-5, (k, f.t)  # (OSC sends float32)
        ks.append(k)
    assert ks == list(range(1, 40))
    # one clock, forward (with T on a status period, from the first T: our clock before it)
    later = got[2:] if framing == "status" else got
    assert all(a.t < b.t for a, b in zip(later, later[1:]))
    assert r.box.snapshot()["restarts"] <= 1  # from our clock to the sender's, at its first T


def _hands_bundle(j: int) -> bytes:
    """A second tool's datagram: both hands (MiddleProximal, SMPL's hand joints) turned 3 degrees a step."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import build_msg
    a = np.radians(3.0 * j) / 2
    b = OscBundleBuilder(IMMEDIATELY)
    for name in ("LeftMiddleProximal", "RightMiddleProximal"):
        b.add_content(build_msg("/VMC/Ext/Bone/Pos", [name, 0.0, 0.05, 0.0, 0.0, float(np.sin(a)), 0.0, float(np.cos(a))]))
    b.add_content(build_msg("/VMC/Ext/OK", [1]))
    return b.build().dgram


def _with_hands(bundle: bytes) -> bytes:
    """A VMC bundle with both MiddleProximal bones at rest added (the body's sender moves the hands too)."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import build_msg
    from pythonosc.osc_packet import OscPacket
    b = OscBundleBuilder(IMMEDIATELY)
    for timed in OscPacket(bundle).messages:
        b.add_content(timed.message)
    for name in ("LeftMiddleProximal", "RightMiddleProximal"):
        b.add_content(build_msg("/VMC/Ext/Bone/Pos", [name, 0.0, 0.05, 0.0, 0.0, 0.0, 0.0, 1.0]))
    return b.build().dgram


@pytest.mark.parametrize("markers_only, body_hands", [(0, False), (16, False), (0, True)])
def test_a_body_sender_and_a_hands_sender_give_whole_poses_of_one_avatar(markers_only, body_hands):
    """Two tools on one port, one sending the body (three bundles a frame), one the hands between
    them or between frames: the bones of both drive one avatar, as VMC receivers apply them, but one
    stream's framing, learnt from both, tore the poses. Each sender's frames are learnt apart now:
    after each frame of the body the newest pose (the one the frame loop takes) holds that whole
    frame, with the hands as last sent, and the stats say two senders send. Peers sending markers
    alone (OK) push no sender's framing out (16 of them did). ``body_hands``: the body's sender moves
    the hands too (VMC tools send every bone), which the hands' sender then overrides."""
    pytest.importorskip("pythonosc")
    from pythonosc.osc_message_builder import build_msg
    from runtime.poses.vmc import VmcReceiver
    from runtime.skeleton import JOINT_INDEX
    r = VmcReceiver(np.zeros(3))
    ok = build_msg("/VMC/Ext/OK", [1]).dgram
    got, hands_sent = [], 0
    for k in range(30):
        frame = _vmc_frame(k, "vmcapp")
        if body_hands:  # the body's own hands at rest, in its first bundle
            frame[0] = _with_hands(frame[0])
        for i, d in enumerate(frame):
            r.handle_datagram(d, "10.0.0.1:5000")
            for m in range(markers_only):
                r.handle_datagram(ok, f"10.0.0.9:{6000 + m}")
            if i == k % 3:  # the hands mid-frame (after the first or second bundle) or after the frame
                hands_sent += 1
                r.handle_datagram(_hands_bundle(hands_sent), "10.0.0.2:5001")
        poses = r.box.drain()
        if k > 0:  # frame 0: datagram by datagram, before the body's frames are known
            assert poses, k
            got.append((k, poses[-1]))
    for k, f in got:
        hip = np.linalg.norm(f.pose[3 * JOINT_INDEX["left_hip"]:][:3])
        arm = np.linalg.norm(f.pose[3 * JOINT_INDEX["right_shoulder"]:][:3])
        assert hip == pytest.approx(arm, abs=1e-6), (f.t, hip, arm)  # one whole frame of the body
        assert round(np.degrees(hip) / 2) == k and f.trans[2] == pytest.approx(0.01 * k, abs=1e-6)  # this frame
        hand = np.degrees(np.linalg.norm(f.pose[3 * JOINT_INDEX["left_hand"]:][:3]))
        assert hand == pytest.approx(3.0 * (k + 1), abs=1e-3)  # the hands as last sent (once a frame)
    assert len(got) == 29 and r.box.snapshot()["senders"] == 2


def test_the_mailbox_counts_the_senders_of_the_last_half_second(monkeypatch):
    """``senders``: the peers whose poses came within 0.5 s of the last pose, on any live source (the
    native protocol's peers too), so a listener can say that two senders are mixing their poses; a
    TCP peer that closed is forgotten at once (a sender reconnecting is not two)."""
    import runtime.poses.live as live
    from runtime.poses.frame import PoseFrame
    now = [100.0]
    monkeypatch.setattr(live, "monotonic", lambda: now[0])
    box = live.PoseMailbox()
    pose = lambda t: PoseFrame(pose=np.zeros(72), trans=np.zeros(3), t=t)  # noqa: E731
    assert box.snapshot()["senders"] == 0
    box.offer(pose(1.0), "127.0.0.1:5000")
    box.offer(pose(1.1), "127.0.0.1:5001")
    box.offer(pose(1.2), "127.0.0.1:5000")
    assert box.snapshot()["senders"] == 2
    now[0] += 0.3
    box.offer(pose(1.5), "127.0.0.1:5000")
    assert box.snapshot()["senders"] == 2
    now[0] += 0.3  # the second sender has gone quiet
    box.offer(pose(1.8), "127.0.0.1:5000")
    assert box.snapshot()["senders"] == 1
    box.offer(pose(1.9), "127.0.0.1:5002")
    assert box.snapshot()["senders"] == 2
    box.forget_sender("127.0.0.1:5002")  # it closed
    assert box.snapshot()["senders"] == 1
    box.forget_sender("127.0.0.1:7777")  # one never seen: nothing
    now[0] += 2.0
    box.offer(pose(3.7), "127.0.0.1:5000")
    assert box.snapshot()["senders"] == 1
    for k in range(200):  # many peers: a bounded memory of them
        box.offer(pose(4.0 + k / 1000), f"10.0.0.{k % 250}:9")
    assert len(box._peers) == live.MAX_SENDERS_COUNTED and box.snapshot()["senders"] == live.MAX_SENDERS_COUNTED


def test_the_budget_reads_the_newest_of_each_peer_when_over_its_rate():
    """Within the budget every message of a read is read, in order; over it the newest of each peer
    (the peer that sent last first), then the newest of the rest, in their order."""
    from runtime.poses.live import RateBudget
    from runtime.poses.socket_source import newest_within
    b = RateBudget(rate=100.0, burst=5)
    items = [("a", 0), ("b", 1), ("a", 2), ("c", 3), ("a", 4), ("b", 5)]
    read, skipped = newest_within(items, b, now=0.0, peer_of=lambda x: x[0])
    assert skipped == 1 and read == items[1:]
    assert newest_within(items, b, now=0.0) == ([], 6)  # the bucket is empty
    assert b.resume_at(0.0, 0.02) == pytest.approx(0.02)
    read, skipped = newest_within(items, b, now=0.025, peer_of=lambda x: x[0])  # 2.5 tokens back
    assert read == [("a", 4), ("b", 5)] and skipped == 4
    read, skipped = newest_within(items[:3], b, now=0.045, peer_of=lambda x: x[0])  # 2 tokens, two peers
    assert read == [("b", 1), ("a", 2)] and skipped == 1
    assert newest_within(items, RateBudget(0, 1), now=0.0) == (items, 0)  # rate 0: no limit


@pytest.mark.parametrize("proto", ["udp", "tcp"])
def test_a_flood_is_read_at_the_rate_and_the_newest_pose_still_wins(proto):
    """A peer sending as fast as it can (100k+ messages a second) held a core and the interpreter's
    lock, and slowed the frame loop 2-3 times: the source reads at most max_rate a second (a burst
    after a quiet spell), counts the rest in over_rate, and the flood's newest pose still arrives;
    over TCP a good peer beside the flood gets every pose (each peer has its own budget)."""
    import threading
    rate, burst = 400.0, 64
    cfg = SocketConfig(f"{proto}://127.0.0.1:0", max_rate=rate, burst=burst, queue=1 << 20)
    msg = encode_frame(PoseFrame(_pose(1), np.zeros(3), t=1.0), "msgpack")
    with SocketPoseSource(cfg) as src:
        got = _Collector(src)
        stop = threading.Event()

        def flood():
            if proto == "udp":
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                while not stop.is_set():
                    for _ in range(200):
                        try:
                            s.sendto(msg, src.address)
                        except OSError:
                            pass
            else:
                s = socket.create_connection(src.address)
                try:
                    while not stop.is_set():
                        s.sendall(msg * 200)
                except OSError:
                    pass
            s.close()
        t0 = time.monotonic()
        th = threading.Thread(target=flood, daemon=True)
        th.start()
        if proto == "tcp":  # a good peer, paced, beside the flood
            with socket.create_connection(src.address) as good:
                for i in range(40):
                    good.sendall(encode_frame(PoseFrame(_pose(i), np.zeros(3), t=_Collector.T0 + i), "msgpack"))
                    time.sleep(0.02)
                assert _wait_until(lambda: len(got.poll()) >= 40, timeout=10), got.good
        else:
            time.sleep(1.0)
        st = src.stats()
        elapsed = time.monotonic() - t0
        read = st["received"] - st["over_rate"] - st["overflow"]  # overflow: what the system dropped (queue 1M)
        assert st["over_rate"] > read, st
        peers = 2 if proto == "tcp" else 1
        assert read <= peers * (burst + rate * elapsed) + 50, (read, elapsed, st)
        stop.set()
        th.join(timeout=5)
        if proto == "udp":  # the flood's last pose, then a newer one: it arrives
            last = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

            def newest_arrives() -> bool:
                last.sendto(encode_frame(PoseFrame(_pose(7), np.zeros(3), t=_Collector.T0 + 7)), src.address)
                return _wait_until(lambda: 7 in got.poll(), timeout=0.2)
            assert _wait_until(newest_arrives, timeout=10)
            last.close()
        else:
            assert got.good[:40] == list(range(40))
        assert st["internal_errors"] == 0


def test_a_vmc_flood_is_read_within_its_share_of_a_core_and_the_newest_pose_still_wins():
    """Parsing an OSC bundle of every bone takes about 0.4 ms: a sender as fast as it could go held
    a whole core (socketserver, datagram after datagram). The receiver now reads in batches within
    ``max_share`` of a core, skips the rest (``over_rate``), and the newest pose still arrives."""
    import threading
    from app.fuzz.seeds import vmc_bundle
    from runtime.poses.vmc import VmcConfig, VmcPoseSource
    with VmcPoseSource(VmcConfig(port=0, max_share=0.1), pelvis_rest=np.zeros(3)) as src:
        stop = threading.Event()
        bundle = vmc_bundle(t=1.0)
        sent = [0]

        def flood():
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            while not stop.is_set():
                for _ in range(100):
                    try:
                        s.sendto(bundle, src.address)
                        sent[0] += 1
                    except OSError:
                        pass
            s.close()
        th = threading.Thread(target=flood, daemon=True)
        th.start()
        time.sleep(1.0)  # and at least 20,000 sent (a loaded machine's loopback can hold a sender back)
        assert _wait_until(lambda: sent[0] >= 20_000, timeout=20)
        st = src.stats()
        stop.set()
        th.join(timeout=5)
        read = st["received"] - st["over_rate"] - st["overflow"]
        # 0.4 ms a bundle here: 0.1 s a second reads some 250 a second (a burst of 0.05 s first)
        assert st["over_rate"] > read > 0 and st["internal_errors"] == 0, st
        last = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def newest_arrives() -> bool:
            last.sendto(vmc_bundle(t=1e6), src.address)
            return _wait_until(lambda: (f := src.latest()) is not None and f.t == 1e6, timeout=0.2)
        assert _wait_until(newest_arrives, timeout=10)
        last.close()


def test_a_flood_of_blank_lines_pauses_the_peer_as_one_of_poses_does():
    """Blank lines are no message, so the message budget never saw them: a peer sending newlines
    as fast as it could held a core (and each line split off copied the rest of the read: 0.5 s
    for 256 KiB). JSON lines are counted too (50,000 a second); a few poses pause nothing."""
    from runtime.poses.live import PoseMailbox
    from runtime.poses.socket_source import MAX_JSON_LINES_RATE, TcpStream, monotonic
    calm = TcpStream(SocketConfig(), PoseMailbox(), "calm")
    calm.feed(b"".join(encode_frame(PoseFrame(_pose(i), np.zeros(3), t=float(i))) for i in range(10)))
    assert calm.resume_at(monotonic()) is None and calm.box.snapshot()["delivered"] == 10
    flood = TcpStream(SocketConfig(), PoseMailbox(), "flood")
    flood.feed(b"{}\n")  # a JSON stream
    for _ in range(MAX_JSON_LINES_RATE // 65536 + 2):
        flood.feed(b"\n" * 65536)
    assert flood.resume_at(monotonic()) is not None
    flood.feed(b" \n\r\n" + encode_frame(PoseFrame(_pose(7), np.zeros(3), t=7.0)) + b"\n\n")
    assert flood.box.latest().t == 7.0  # what it reads it still reads


def test_one_slow_datagram_never_stops_the_vmc_budget_for_good():
    """A message that took 0.3 s (a stall: the frame loop holding the interpreter's lock, a swap)
    left the mean cost above the burst: no message could be afforded again, and the source
    delivered nothing more. The mean stays under a quarter of the burst and decays."""
    from runtime.poses.live import CostBudget
    b = CostBudget(0.25, 0.05)
    assert b.take(10, 0.0) == 10
    b.spend(0.3, 1)
    got = []
    for t in (1.0, 2.0, 3.0, 4.0):
        k = b.take(10, t)
        got.append(k)
        b.spend(1e-4 * k, k)
    assert all(k >= 1 for k in got) and got[-1] > got[0] and b.cost < 0.0125
