"""The VMC protocol (OSC over UDP, default port 39539), as VTuber and mocap tools send it.

``/VMC/Ext/Root/Pos name px py pz qx qy qz qw`` places the avatar root; ``/VMC/Ext/Bone/Pos
name px py pz qx qy qz qw`` gives each Unity HumanBodyBones bone's local position and rotation;
``/VMC/Ext/T time`` is the sender's clock (the spec's check that the link works, sent by some
tools on a status period, by others first in each bundle), so it frames nothing. A sender's frame
may come in several datagrams (Virtual Motion Capture: bundles of 13 bones, then the rest with
the root, OK and T); the receiver learns what a frame moves from where the stream repeats itself
and publishes each frame whole (:meth:`VmcReceiver.handle_datagram`), the bones it did not name
keeping their last values (as the reference receiver applies them), stamped on the sender's
clock once it has sent a T, else on the receiver's. Rotations are Unity's (left-handed, Y up, avatar facing +Z)
local rotations of a normalised humanoid (identity in its T-pose, as VRM models are); we mirror
X to get our right-handed frame, in which the body also faces +Z.

:class:`VmcReceiver` turns datagrams into poses (python-osc parses them); :class:`VmcPoseSource`
serves one UDP socket on one thread, in batches, so a flooding sender costs no threads and no
memory beyond the bounded queue, and at most ``VmcConfig.max_share`` of a core: parsing an OSC
bundle of every bone takes about 0.4 ms, and a sender as fast as it could go held a whole core.
"""
from __future__ import annotations

import math
import selectors
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from runtime.body.rotations import (matrix_to_axis_angle, quaternion_multiply, quaternion_to_axis_angle,
                                    quaternion_to_matrix)
from runtime.fileio import is_number, why
from runtime.poses.frame import MAX_DISTANCE, PoseFrame, PoseSourceError
from runtime.poses.live import CostBudget, LiveSource, PoseMailbox, monotonic
from runtime.skeleton import JOINT_INDEX, LEG_CHAINS, NUM_JOINTS, PARENTS, chain_length

DEFAULT_VMC_PORT = 39539

HUMAN_BODY_BONES_TO_SMPL: dict[str, str] = {
    "Hips": "pelvis", "Spine": "spine1", "Chest": "spine2", "UpperChest": "spine3",
    "Neck": "neck", "Head": "head",
    **{f"{S}{b}": f"{s}_{j}" for S, s in (("Left", "left"), ("Right", "right"))
       for b, j in (("UpperLeg", "hip"), ("LowerLeg", "knee"), ("Foot", "ankle"), ("Toes", "foot"),
                    ("Shoulder", "collar"), ("UpperArm", "shoulder"), ("LowerArm", "elbow"),
                    ("Hand", "wrist"), ("MiddleProximal", "hand"))},
}
"""Unity HumanBodyBones name -> SMPL joint. Bones not listed (fingers, eyes, jaw) are ignored."""


def unity_to_ours_quat(q_xyzw: np.ndarray) -> np.ndarray:
    """Unity (x, y, z, w), left-handed -> ours (w, x, y, z): mirror X, i.e. R' = M R M, M = diag(-1, 1, 1)."""
    x, y, z, w = np.moveaxis(np.asarray(q_xyzw, dtype=np.float64), -1, 0)
    return np.stack([w, x, -y, -z], axis=-1)


def unity_to_ours_pos(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    return p * np.array([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class VmcConfig:
    """Settings of the VMC receiver."""

    host: str = "127.0.0.1"
    """Address to listen on; 0.0.0.0 to accept senders on other machines."""
    port: int = DEFAULT_VMC_PORT
    """UDP port (39539 is VMC's; 0 picks a free one)."""
    queue: int = 4096
    """Poses kept for ``drain()`` before the oldest are dropped."""
    max_share: float = 0.25
    """Share of a core the receiver spends handling datagrams, at most, on average (a sender at 60
    frames a second, one datagram a bone, takes about 5 %); beyond it only the newest datagrams of
    each peer are read and the rest counted in ``over_rate``. 0: no limit."""
    scale_translation: bool = True
    """Scale the hips' position by the body's leg length over the sender's avatar's (from the
    LowerLeg and Foot bones' local positions, thigh and shin), as a BVH's root is: a VTuber avatar
    of 1.4 m moved the 1.75 m body with its own hips height and strides, sinking it up to 0.4 m into
    the floor, its feet sliding. Off, or without those bones' positions: the sender's metres."""


MAX_BUNDLE_DEPTH = 16
"""Bundles nested deeper are refused (VMC senders do not nest them at all)."""


def osc_shape_problem(data: bytes) -> str:
    """What is wrong with the framing of an OSC datagram ("" when nothing): every bundle element
    must be a message or a bundle that fits its size. Checked before python-osc parses, which
    would log each stray element (with its bytes) as a warning and recurse into any depth."""
    stack = [(data, 0)]
    while stack:
        d, depth = stack.pop()
        if d.startswith(b"/"):
            bad = _unknown_type_tag(d)
            if bad:
                return f"a message with the type tag {bad!r}, which python-osc does not read"
            continue
        if not d.startswith(b"#bundle\x00") or len(d) < 16:
            return "an element is neither a message nor a bundle"
        if depth >= MAX_BUNDLE_DEPTH:
            return f"bundles nested over {MAX_BUNDLE_DEPTH} deep"
        pos = 16
        while pos < len(d):
            size = struct.unpack(">i", d[pos:pos + 4])[0] if pos + 4 <= len(d) else -1
            if size <= 0 or pos + 4 + size > len(d):
                return "a bundle element's size does not fit the datagram"
            stack.append((d[pos + 4:pos + 4 + size], depth + 1))
            pos += 4 + size
    return ""


_TYPE_TAGS = frozenset("ihfdsbrmtTFN[]")
"""OSC type tags python-osc reads; it logs a warning for any other (once per message, so a
flooding peer would fill the log) and gives up on the rest of the message."""


def _unknown_type_tag(message: bytes) -> str:
    """The first type tag of an OSC message that python-osc does not read ("" when none)."""
    end = message.find(b"\x00")
    if end < 0:
        return ""  # no address terminator: python-osc's parser refuses it with its own error
    start = (end // 4 + 1) * 4
    if message[start:start + 1] != b",":
        return ""
    stop = message.find(b"\x00", start)
    tags = message[start + 1:stop if stop >= 0 else len(message)].decode("latin-1")
    return next((c for c in tags if c not in _TYPE_TAGS), "")


UNITY_T_POSE_BONES: dict[str, tuple[str, tuple[float, float, float]]] = {
    **{f"{s}_{j}": (f"{s}_{c}", (0.0, -1.0, 0.0)) for s in ("left", "right")
       for j, c in (("hip", "knee"), ("knee", "ankle"))},
    **{f"{s}_{j}": (f"{s}_{c}", (x, 0.0, 0.0)) for s, x in (("left", 1.0), ("right", -1.0))
       for j, c in (("collar", "shoulder"), ("shoulder", "elbow"), ("elbow", "wrist"), ("wrist", "hand"))},
}
"""SMPL joint -> (its child, the direction of that bone in Unity's humanoid T-pose, ours): legs
straight down, arms and collars straight out to the side (left on +X once mirrored)."""


def leg_length(rest_joints: np.ndarray) -> float:
    """(24, 3) rest joints -> the mean of the two legs' thigh + shin (hip to knee to ankle), metres."""
    return float(np.mean([chain_length(rest_joints, chain) for chain in LEG_CHAINS]))


def rest_corrections(rest_joints: np.ndarray) -> np.ndarray:
    """(24, 3, 3) per SMPL joint, the turn that takes the body's rest bone onto Unity's T-pose bone
    (:data:`UNITY_T_POSE_BONES`; identity elsewhere). VMC's rotations are relative to that T-pose,
    whose legs are straight, and a body whose rest knees bend 9 degrees would keep the bend in
    every pose: world rotation G (Unity's) times this correction points the body's bone where the
    sender's points."""
    from runtime.body.rotations import rotation_between
    J = np.asarray(rest_joints, dtype=np.float64).reshape(NUM_JOINTS, 3)
    C = np.tile(np.eye(3), (NUM_JOINTS, 1, 1))
    for name, (child, d) in UNITY_T_POSE_BONES.items():
        bone = J[JOINT_INDEX[child]] - J[JOINT_INDEX[name]]
        if np.linalg.norm(bone) > 1e-9:
            C[JOINT_INDEX[name]] = rotation_between(bone / np.linalg.norm(bone), np.asarray(d))
    return C


MAX_SENDERS = 16
"""Senders whose framing a receiver learns apart at once; a new one beyond them takes the place of the
one heard from longest ago (which learns its framing afresh if it comes back). Only a datagram that
moves a bone or the root makes a sender known: markers alone (OK, T) or bones SMPL has no joint for
push no sender out."""


class _Sender:
    """How one sender's frames are framed, and its clock."""

    def __init__(self) -> None:
        self.pending: set[str] = set()  # what moved since the last pose: "root" and SMPL joint names
        self.frame: set[str] = set()  # what moved in the frame being gathered
        self.expected: set[str] | None = None  # what a whole frame of this sender moves (None: not learnt yet)
        self.frame_t: float | None = None  # the /VMC/Ext/T of the frame being gathered
        self.last_t: tuple[float, float] | None = None  # the last T and when it came (monotonic)


class VmcReceiver:
    """VMC datagrams in, poses out (into ``box``): the protocol without the socket.

    The bones of every sender drive one avatar, as VMC receivers apply them (a tool sending the
    hands beside one sending the body), but each sender's frames are learnt apart (address and
    port): learnt from one stream of both, with the body's sender moving the hands too, the hands'
    datagrams broke the framing, and poses came out with one frame's root and another's bones. Two
    tools sending a whole body each still mix their bones (``LiveStats.senders`` counts the
    senders: send from one).

    ``pelvis_rest`` (3,) is the body's rest pelvis joint, used to turn the hips' world position
    into SMPL's root translation; ``rest_joints`` (24, 3) the body's rest joints, whose limbs'
    rest directions are matched to Unity's T-pose (:func:`rest_corrections`; None: the rotations
    are taken as they are, as if the body's rest were that T-pose).
    """

    def __init__(self, pelvis_rest: np.ndarray, queue: int = 4096, rest_joints: np.ndarray | None = None,
                 scale_translation: bool = True) -> None:
        self.box = PoseMailbox(capacity=queue)
        self.pelvis_rest = np.asarray(pelvis_rest, dtype=np.float64)
        self._correct = None if rest_joints is None else rest_corrections(rest_joints)
        # the body's thigh + shin (VmcConfig.scale_translation; None: the sender's metres as they are)
        self._body_leg = leg_length(np.asarray(rest_joints, dtype=np.float64).reshape(NUM_JOINTS, 3)) \
            if rest_joints is not None and scale_translation else None
        self._bone_len = np.zeros(NUM_JOINTS)  # each bone's local position's length, as last sent
        self._lock = threading.Lock()
        self._local = np.tile([1.0, 0, 0, 0], (NUM_JOINTS, 1))  # (24, 4) local quats, ours
        self._root_q = np.array([1.0, 0, 0, 0])
        self._root_p = np.zeros(3)
        self._hips_p = np.zeros(3)
        self._senders: dict[str, _Sender] = {}  # each sender's framing, the one heard from longest ago first

    def _sender(self, peer: str, moves: bool) -> _Sender | None:
        """``peer``'s framing, as the one heard from last (under the lock); a new one only for a
        datagram that ``moves`` something (else None)."""
        s = self._senders.pop(peer, None)
        if s is None:
            if not moves:
                return None
            s = _Sender()
            while len(self._senders) >= MAX_SENDERS:
                del self._senders[next(iter(self._senders))]
        self._senders[peer] = s
        return s

    def handle_datagram(self, data: bytes, peer: str) -> None:
        """One UDP datagram: an OSC message or bundle. Anything else is counted as malformed.

        A pose is published once the sender's frame is whole, not per datagram: Virtual Motion
        Capture sends each frame as several bundles of 13 bones and the rest with the root and T
        last, the protocol's own sample the root, the bones, OK and T each on its own, other tools
        one message per bone, and a pose per datagram mixed two frames (new legs, old arms) four
        times a frame. A datagram that moves again what the frame its sender is gathering already
        moved begins a new frame: what moved since the last such boundary is what this sender's
        frames move, and once that is learnt a frame is published as soon as all of it has moved (no
        wait for the next frame). Until a sender's first boundary (its stream's first frame) each of
        its datagrams gives a pose, as a single message does. Markers (T, OK) frame nothing: some
        tools send T on a status period, mid-frame."""
        from pythonosc.osc_packet import OscPacket
        problem = osc_shape_problem(data)
        if problem:
            self.box.reject("malformed", f"{peer}: not an OSC packet ({problem})")
            return
        try:
            packet = OscPacket(data)
        except Exception as e:  # python-osc's parser meets damaged bytes (ParseError and others)
            self.box.reject("malformed", f"{peer}: not an OSC packet ({why(e)})")
            return
        t = None
        updates: list[tuple[str, np.ndarray, np.ndarray]] = []  # (key, position, quaternion), ours
        for timed in packet.messages:
            address, args = timed.message.address, list(timed.message.params)
            if address == "/VMC/Ext/T":
                v = args[:1]
                if v and is_number(v[0]) and math.isfinite(v[0]):
                    t = float(v[0])
            elif address in ("/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos"):
                u = self._parse(peer, address, args)
                if u is not None:
                    updates.append(u)
        with self._lock:
            now = monotonic()
            s = self._sender(peer, bool(updates))
            if s is None:  # markers (or bones SMPL has none of) from a sender that never moved a bone
                return
            keys = {k for k, _, _ in updates}
            poses = []
            if keys & s.frame:  # a new frame begins: the one gathered was all there was of it
                s.expected, s.frame = set(s.frame), set()
                if s.pending:
                    self._publish(s, now, poses)
            if t is not None:
                s.last_t = (t, now)
            for key, pos, q in updates:
                if key == "root":
                    self._root_p, self._root_q = pos, q
                else:
                    self._local[JOINT_INDEX[key]] = q
                    self._bone_len[JOINT_INDEX[key]] = np.linalg.norm(pos)
                    if key == "pelvis":
                        self._hips_p = pos
            s.pending |= keys
            s.frame |= keys
            if t is not None and s.pending:
                s.frame_t = t
            if s.pending and (s.expected is None or s.frame >= s.expected):
                if s.expected is not None:  # the frame is whole: the next datagram begins another
                    s.frame = set()
                self._publish(s, now, poses)
        for pose in poses:
            self.box.offer(pose, peer)

    def _publish(self, s: _Sender, now: float, poses: list[PoseFrame]) -> None:
        """Sender ``s``'s frame is whole: the avatar's pose into ``poses`` (under the lock). Another
        sender halfway through a frame of its own then has its bones half new in it, until its own
        end publishes the avatar whole, a millisecond or two later; holding the pose back instead let
        a peer that never ends a frame hold back every other sender's poses."""
        poses.append(self._take(s, now))

    def _parse(self, peer: str, address: str, args: list) -> tuple[str, np.ndarray, np.ndarray] | None:
        """A Root or Bone message -> (key, position, unit quaternion), ours; None for a bone SMPL has
        no joint for (fingers, eyes, jaw), or a malformed message (counted)."""
        v = self._floats(args[1:], 7) if args and isinstance(args[0], str) else None
        if v is None:
            self.box.reject("malformed", f"{peer}: {address}: expected name px py pz qx qy qz qw (finite, "
                                         f"|p| <= {MAX_DISTANCE:g} m)")
            return None
        q = unity_to_ours_quat(v[3:7])
        if address == "/VMC/Ext/Root/Pos":
            return "root", unity_to_ours_pos(v[:3]), q
        name = HUMAN_BODY_BONES_TO_SMPL.get(args[0])
        if name is None:
            return None
        if np.linalg.norm(q) < 1e-6:
            self.box.reject("malformed", f"{peer}: {address}: {args[0]}: zero quaternion")
            return None
        return name, unity_to_ours_pos(v[:3]), q / np.linalg.norm(q)

    @staticmethod
    def _floats(args, n: int) -> np.ndarray | None:
        """The first ``n`` arguments of a Root/Bone message (px py pz qx qy qz qw) as numbers:
        finite, the position within MAX_DISTANCE metres and the quaternion's components within
        +-1e6 (OSC doubles reach 1e308, which would overflow the pose); else None."""
        if len(args) < n or not all(is_number(a) for a in args[:n]):
            return None
        a = np.asarray(args[:n], dtype=np.float64)
        if not np.all(np.isfinite(a)) or np.abs(a[:3]).max() > MAX_DISTANCE or np.abs(a[3:]).max(initial=0) > 1e6:
            return None
        return a

    def _take(self, s: _Sender, now: float) -> PoseFrame:
        """The pose as it stands (under the lock), at the end of sender ``s``'s frame, and its pending
        moves cleared. Stamped with the frame's /VMC/Ext/T; a frame without one (T on a status
        period) with the sender's clock carried on from its last T, so one stream keeps one clock; a
        stream that never sent T with the time it came."""
        if s.frame_t is not None:
            t = s.frame_t
        elif s.last_t is not None:
            t = s.last_t[0] + (now - s.last_t[1])
        else:
            t = now
        s.pending, s.frame_t = set(), None
        local = self._local.copy()
        local[0] = quaternion_multiply(self._root_q, local[0])
        pelvis_world = self._root_p + quaternion_to_matrix(self._root_q) @ self._hips_p
        if self._correct is None:
            pose = quaternion_to_axis_angle(local).reshape(-1)
        else:
            pose = self._corrected(quaternion_to_matrix(local))
        return PoseFrame(pose=pose, trans=self.translation_scale() * pelvis_world - self.pelvis_rest, t=t)

    def translation_scale(self) -> float:
        """The body's leg length over the sender's avatar's (thigh + shin: the LowerLeg and Foot
        bones' local positions, each leg that has both, averaged), by which the hips' position is
        scaled; 1 where off, where those bones have not come with positions, or where the ratio is
        beyond 4 either way (positions that are not an avatar's bones)."""
        if self._body_leg is None:
            return 1.0
        # a bone's local position is the segment from its parent: the knee's the thigh, the ankle's the shin
        segments = [self._bone_len[list(chain[1:])] for chain in LEG_CHAINS]
        sides = [float(s.sum()) for s in segments if s.min() > 0.01]
        if not sides:
            return 1.0
        ratio = self._body_leg / float(np.mean(sides))
        return ratio if 0.25 <= ratio <= 4.0 else 1.0

    def _corrected(self, local: np.ndarray) -> np.ndarray:
        """(24, 3, 3) the sender's local rotations -> (72,) SMPL pose whose bones point as the
        sender's do: world G_j = G_parent L_j, the body's world G_j C_j, back to local."""
        from runtime.body.lbs import forward_kinematics, local_rotations
        parents = np.asarray(PARENTS)
        G = forward_kinematics(local[None], np.zeros((1, NUM_JOINTS, 3)), parents)[0][0, :, :3, :3]
        return matrix_to_axis_angle(local_rotations(G @ self._correct, parents)).reshape(-1)


class VmcPoseSource(LiveSource):
    """Receives VMC over UDP on one background thread; ``latest()`` never blocks.

    ``pelvis_rest`` (3,) is the body's rest pelvis joint and ``rest_joints`` (24, 3) all its rest
    joints (both the default body's when ``pelvis_rest`` is None; :class:`VmcReceiver`). An exception
    in handling a datagram would be a bug of ours: its traceback is printed once, it is counted in
    ``internal_errors``, and the source serves on.
    """

    def __init__(self, cfg: VmcConfig = VmcConfig(), pelvis_rest: np.ndarray | None = None,
                 rest_joints: np.ndarray | None = None) -> None:
        from runtime.poses.socket_source import DatagramReader
        self.cfg = cfg
        if pelvis_rest is None:
            from runtime.body import load_body_model, shape_body
            J = shape_body(load_body_model(), None)[1][0]
            pelvis_rest, rest_joints = J[0], J if rest_joints is None else rest_joints
        self.receiver = VmcReceiver(pelvis_rest, cfg.queue, rest_joints, scale_translation=cfg.scale_translation)
        self.box = self.receiver.box
        self.url = f"udp://{cfg.host}:{cfg.port}"
        self.sock = socket.socket(socket.AF_INET6 if ":" in cfg.host else socket.AF_INET, socket.SOCK_DGRAM)
        self.budget = CostBudget(cfg.max_share, burst=0.05)
        self._reader = DatagramReader(self.sock, self.box, self.url, self.budget,
                                      f"{100 * cfg.max_share:g} % of a core")
        try:
            self.sock.bind((cfg.host, cfg.port))
        except OSError as e:
            self.sock.close()
            raise PoseSourceError(f"{self.url}: cannot listen for VMC ({e.strerror})") from None
        self.sock.setblocking(False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ngif-vmc", daemon=True)

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def start(self) -> "VmcPoseSource":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        self.sock.close()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.sock, selectors.EVENT_READ)
        while not self._stop.is_set():
            if not sel.select(timeout=0.05):
                continue
            t0 = time.thread_time()  # this thread's own time, not its waits for the interpreter's lock
            batch = self._reader.read(65535)  # a VMC bundle of every bone is a few kB
            t1 = time.thread_time()
            self.budget.spend(t1 - t0, 0)  # the reading counts too
            done = 0
            for data, peer in batch:
                if self._stop.is_set():  # close() does not wait for a batch of thousands
                    break
                try:
                    self.receiver.handle_datagram(data, peer)
                except Exception:  # a bug of ours, never the peer's input: shown once, and we go on
                    self.box.internal_error(self.url)
                done += 1
            self.budget.spend(time.thread_time() - t1, done)
            until = self._reader.resume_at()
            if until is not None:  # over its share of a core: the system queues (and drops) meanwhile
                self._stop.wait(max(0.0, until - monotonic()))
        sel.close()
