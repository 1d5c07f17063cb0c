"""The native live protocol: one pose per message, newline-delimited JSON or msgpack, TCP or UDP.

    {"pose": [72 floats], "trans": [3 floats], "betas": [...], "t": seconds}

``pose`` is SMPL axis-angle (global orientation first), ``trans`` metres, Y up; ``trans``,
``betas`` and ``t`` are optional. Over TCP a connection carries JSON lines or a msgpack stream
(told apart by its first byte); over UDP each datagram is one message. Binds 127.0.0.1 by
default. A peer that floods, sends garbage, NaN or a 100 MB line cannot block the frame loop
or grow memory: lines and datagrams over ``max_message`` bytes are skipped, the queue is
bounded, and every dropped message is counted by reason. Nor can it take the frame loop's cores:
each TCP peer, and the UDP socket as a whole, is read at most ``max_rate`` messages a second (a
burst of ``burst`` after a quiet spell); beyond that only the newest of each read are read, and
the source stops reading for a moment (TCP's flow control then slows the peer; over UDP the
system drops what its buffer, made small while the flood lasts, cannot hold).
"""
from __future__ import annotations

import json
import re
import selectors
import socket
import sys
import threading
from dataclasses import dataclass
from urllib.parse import urlparse

from runtime.poses.frame import PoseFrame, PoseSourceError
from runtime.poses.live import LiveSource, MessageError, PoseMailbox, RateBudget, frame_from_message, monotonic

DEFAULT_PORT = 9750
UDP_RECEIVE_BUFFER = 4 << 20
"""Bytes asked of the kernel for a UDP socket's receive buffer (it caps the ask at net.core.rmem_max)."""
FLOOD_RECEIVE_BUFFER = 64 << 10
"""A UDP socket's receive buffer while a peer sends over ``max_rate``: what the system queues while
the source pauses is read and skipped on waking, so a small queue keeps that work (and the age of
the poses read) small; the large one is asked again after a second within the rate."""
RATE_WINDOW = 0.02
"""Seconds a source over its rate pauses at least, so its reads come in batches, not one message a wake-up."""
MAX_DATAGRAMS_READ = 4096
"""Datagrams read at most per wake-up (the whole queue of a full 4 MiB buffer), so the newest are read."""
MAX_JSON_LINES_RATE = 50_000
"""Lines a second of one TCP peer's JSON stream looked at, at most, on average, blank ones too (the
message budget counts messages): a flood of newlines is bounded as one of poses is."""
MAX_TCP_READ = 64 << 10
"""Bytes read at most from one TCP peer per wake-up (the next wake-up reads on at once)."""


@dataclass(frozen=True)
class SocketConfig:
    """Settings of the socket pose source."""

    url: str = f"tcp://127.0.0.1:{DEFAULT_PORT}"
    """tcp://HOST:PORT or udp://HOST:PORT to listen on (port 0 picks a free one)."""
    max_message: int = 64 * 1024
    """Largest accepted message in bytes; longer lines/datagrams are dropped."""
    max_peers: int = 8
    """TCP connections served at once. A new one beyond them takes the place of the peer that has
    sent no pose for longest, when that is over ``idle_evict`` seconds (a sender that stopped, or a
    peer that trickles bytes without a whole message); else it is refused."""
    idle_evict: float = 2.0
    """Seconds without a pose after which a TCP peer gives its place to a new connection."""
    queue: int = 4096
    """Poses kept for ``drain()`` before the oldest are dropped."""
    max_rate: float = 2000.0
    """Messages read a second at most, on average, from each TCP peer and from the UDP socket as a
    whole (a motion capture stream sends 30-1000); beyond it only the newest of each read are read
    (the UDP socket's: the newest of each peer) and the rest counted in ``over_rate``. Before this
    limit a peer sending as fast as it could (100k+ messages a second) held a core and the
    interpreter's lock, and slowed the frame loop 2-3 times. 0: no limit."""
    burst: int = 1024
    """Messages read at once after a quiet spell, however fast they came (a sender catching up after
    a stall of seconds: 2 s of a 240 Hz stream is 480)."""


def parse_url(url: str, schemes: tuple[str, ...] = ("tcp", "udp"), default_port: int | None = None
              ) -> tuple[str, str, int]:
    """(scheme, host, port) of ``SCHEME://HOST:PORT``; errors name the URL."""
    expected = " or ".join(f"{s}://HOST:PORT" for s in schemes)
    try:
        u = urlparse(url)
    except ValueError:  # "Invalid IPv6 URL": a bracket left open
        raise PoseSourceError(f"{url}: expected {expected} (an IPv6 host in brackets: [::1])") from None
    try:
        port = u.port if u.port is not None else default_port
    except ValueError:  # a port out of range or not a number
        digits = u.netloc.rpartition(":")[2]
        if u.scheme in schemes and digits.isdigit():
            raise PoseSourceError(f"{url}: port {int(digits)}: expected 0 to 65535") from None
        port = None
    if u.scheme not in schemes or port is None:
        raise PoseSourceError(f"{url}: expected {expected}")
    return u.scheme, u.hostname or "127.0.0.1", port


def _decode_json(raw: bytes):
    try:
        return json.loads(raw)
    except (ValueError, RecursionError) as e:  # bad UTF-8, bad JSON, integers of 5,000 digits, [[[[...
        raise MessageError("malformed", f"not JSON ({e.__class__.__name__})") from None


def _decode_msgpack(raw: bytes):
    import msgpack
    try:
        return msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises many kinds (ExtraData, FormatError, StackError, ValueError...)
        raise MessageError("malformed", f"not msgpack ({e.__class__.__name__})") from None


def _is_msgpack_start(b: int) -> bool:
    """Whether a message whose first byte (after whitespace) is ``b`` is msgpack: JSON text starts
    with printable ASCII (``{``, or garbage) or a UTF-8 byte-order mark (0xEF); msgpack's maps,
    arrays and the rest of its non-ASCII types start at 0x80 and up (a stream whose first message
    is an array, not a map, is still a msgpack stream)."""
    return b >= 0x80 and b != 0xEF


def _deliver(box: PoseMailbox, peer: str, decode) -> bool:
    """Decode one message and offer its pose, or count why it was dropped (naming the peer);
    True when a pose was taken."""
    try:
        return box.offer(frame_from_message(decode(), monotonic()), peer)
    except MessageError as e:
        box.reject(e.kind, f"{peer}: {e}")
        return False


def newest_within(items: list, budget: RateBudget, now: float, peer_of=None) -> tuple[list, int]:
    """The items (oldest first) of one read that ``budget`` lets be read now, and how many are
    skipped: all of them within the budget; over it, the newest (with ``peer_of``, the newest of
    each peer, the peers that sent last first), in their order."""
    k = budget.take(len(items), now)
    if k >= len(items):
        return items, 0
    if k <= 0:
        return [], len(items)
    if peer_of is None:
        return items[len(items) - k:], len(items) - k
    chosen: dict = {}
    for i in range(len(items) - 1, -1, -1):  # the newest item of each peer, newest first
        chosen.setdefault(peer_of(items[i]), i)
        if len(chosen) == k:
            break
    picked = set(chosen.values())
    for i in range(len(items) - 1, -1, -1):  # what the budget has left: the newest of the rest
        if len(picked) >= k:
            break
        picked.add(i)
    return [items[i] for i in sorted(picked)], len(items) - len(picked)


def handle_datagram(data: bytes, peer: str, cfg: SocketConfig, box: PoseMailbox) -> None:
    """One UDP datagram: one JSON or msgpack message (told apart by its first byte)."""
    if len(data) > cfg.max_message:
        box.reject("oversized", f"{peer}: datagram over {cfg.max_message} bytes")
        return
    stripped = data.lstrip()
    decode = _decode_msgpack if stripped and _is_msgpack_start(stripped[0]) else _decode_json
    _deliver(box, peer, lambda: decode(data))


_NOT_BLANK = re.compile(rb"(?<=\n)[ \t\r\f\v]*\n")
"""Blank lines after the first of a read (collapsed in one pass: a flood of newlines was split
and looked at one by one)."""


class TcpStream:
    """One TCP peer's byte stream: JSON lines, or a msgpack stream, decided by the first byte."""

    def __init__(self, cfg: SocketConfig, box: PoseMailbox, peer: str) -> None:
        self.cfg, self.box, self.peer = cfg, box, peer
        self.budget = RateBudget(cfg.max_rate, cfg.burst)
        self.lines = RateBudget(MAX_JSON_LINES_RATE if cfg.max_rate > 0 else 0, MAX_JSON_LINES_RATE)
        self.buf = bytearray()
        self.mode: str | None = None
        self.skipping = False  # inside an oversized line: discard up to the next newline
        self.unpacker = None
        self.fed = 0  # bytes given to the unpacker
        self.done = 0  # where its last whole message ended
        self.last_pose = monotonic()
        """When this peer's last pose was taken (its connection time before the first)."""

    def resume_at(self, now: float) -> float | None:
        """When to read this peer again, if it went over its messages (or JSON lines) a second."""
        at = [t for t in (self.budget.resume_at(now, RATE_WINDOW), self.lines.resume_at(now, RATE_WINDOW))
              if t is not None]
        return max(at) if at else None

    def feed(self, data: bytes) -> bool:
        """Consume bytes; False when the connection should be closed."""
        if self.mode is None:
            stripped = data.lstrip()
            if not stripped:
                return True
            self.mode = "msgpack" if _is_msgpack_start(stripped[0]) else "json"
            if self.mode == "msgpack":
                import msgpack
                # a message at the limit, and the next piece fed behind it (see _feed_msgpack)
                self.unpacker = msgpack.Unpacker(raw=False, max_buffer_size=2 * self.cfg.max_message + 16)
                data = stripped  # whitespace before a msgpack stream is no message (0x20 is the integer 32)
        return self._feed_msgpack(data) if self.mode == "msgpack" else self._feed_json(data)

    def close(self) -> None:
        """The peer went away: what it left unfinished is counted (a last JSON line without its
        newline is a whole message, and taken)."""
        if self.mode == "json" and self.buf.strip() and not self.skipping:
            line, self.buf = bytes(self.buf), bytearray()
            _deliver(self.box, self.peer, lambda: _decode_json(line))
        elif self.mode == "msgpack" and self.unpacker is not None and self.fed > self.done:
            self.box.reject("malformed", f"{self.peer}: a msgpack message cut off when the peer disconnected "
                                         f"({self.fed - self.done} bytes)")
            self.done = self.fed

    def _take(self, messages: list, decode) -> None:
        """Read the whole messages of one feed (oldest first) with ``decode``, as many as the budget
        allows, the newest first among them."""
        if not messages:
            return
        read, skipped = newest_within(messages, self.budget, monotonic())
        if skipped:
            self.box.reject_many("over_rate", skipped, f"{self.peer}: {skipped} messages over "
                                 f"{self.cfg.max_rate:g} a second skipped unread; the newest are read")
        for m in read:
            if _deliver(self.box, self.peer, lambda m=m: decode(m)):
                self.last_pose = monotonic()

    def _feed_json(self, data: bytes) -> bool:
        """Split in one pass (slicing off each line copied the rest of the read: 256 KiB of newlines
        took half a second); blank lines are no message."""
        parts = data.split(b"\n")  # every part but the last ends a line
        self.lines.take(len(parts) - 1, monotonic())  # read already: this only decides the pause after it
        limit = self.cfg.max_message
        lines = []
        head = parts[0]
        if len(parts) > 1:  # the line under way (or the one being skipped) ends here
            if self.skipping:
                self.skipping = False
            else:
                line, self.buf = bytes(self.buf) + head, bytearray()
                if len(line) > limit:
                    self.box.reject("oversized", f"{self.peer}: line over {limit} bytes")
                elif line.strip():
                    lines.append(line)
            middle = parts[1:-1] if len(parts) < 64 else _NOT_BLANK.sub(b"", data).split(b"\n")[1:-1]
            over = sum(len(p) > limit for p in middle)
            if over:
                self.box.reject_many("oversized", over, f"{self.peer}: line over {limit} bytes")
            lines += [p for p in middle if len(p) <= limit and p.strip()]
        if not self.skipping:
            self.buf += parts[-1]
            if len(self.buf) > limit:  # unfinished and over the limit already: skip to its end
                self.box.reject("oversized", f"{self.peer}: line over {limit} bytes")
                self.buf.clear()
                self.skipping = True
        self._take(lines, _decode_json)
        return True

    def _feed_msgpack(self, data: bytes) -> bool:
        """Feed the stream in pieces of at most ``max_message`` bytes, taking the whole messages after
        each: only a message that is itself over the limit overflows the unpacker (before, a
        message pending when 64 KiB more arrived did, and the peer was dropped as "oversized").
        A msgpack stream has no message boundaries to skip to, so such a message, or a corrupt
        stream, ends the connection."""
        import msgpack
        view, step = memoryview(data), self.cfg.max_message
        whole: list = []
        try:
            return self._unpack(view, step, whole)
        finally:  # what came before a corrupt stream's end is read too
            self._take(whole, lambda obj: obj)

    def _unpack(self, view: memoryview, step: int, whole: list) -> bool:
        import msgpack
        room = 2 * step + 16  # the unpacker's buffer: a message under way and the piece fed behind it
        i = 0
        while i < len(view):
            # a piece that fits beside the message under way (a read may end anywhere in a message:
            # one over the limit is held until it is whole, up to twice the limit, and then skipped)
            piece = view[i:i + min(step, room - (self.fed - self.done))]
            i += len(piece)
            try:
                self.unpacker.feed(piece)
            except msgpack.BufferFull:  # cannot happen with the pending check below; kept as a guard
                self.box.reject("oversized", f"{self.peer}: msgpack message over {step} bytes; peer dropped")
                return False
            self.fed += len(piece)
            while True:
                try:
                    obj = next(self.unpacker)
                except StopIteration:
                    break
                except Exception as e:  # a corrupt stream cannot be resynchronised
                    self.box.reject("malformed", f"{self.peer}: bad msgpack stream ({e.__class__.__name__}); "
                                                 "peer dropped")
                    return False
                # (the unpacker's tell() is exact only after a whole message: it counts a partial one's bytes)
                size, self.done = self.unpacker.tell() - self.done, self.unpacker.tell()
                if size > step:  # whole, so the stream goes on after it
                    self.box.reject("oversized", f"{self.peer}: msgpack message of {size} bytes, over {step}")
                else:
                    whole.append(obj)
            if self.fed - self.done > 2 * step:  # the message under way cannot be held whole
                self.box.reject("oversized", f"{self.peer}: msgpack message over {2 * step} bytes; peer dropped")
                return False
        return True


class DatagramReader:
    """A bound UDP socket read in batches under a budget (the native protocol's and VMC's): each
    wake-up reads all that is queued (bounded), counts what the system dropped (Linux), and keeps
    what the budget allows, the newest of each peer first; once the budget is spent the caller
    pauses until :meth:`resume_at`, with a small receive buffer while the flood lasts (what it
    queues meanwhile is read and skipped on waking), the large one again after a calm second."""

    def __init__(self, sock: socket.socket, box: PoseMailbox, url: str, budget, what: str) -> None:
        self.sock, self.box, self.url, self.budget, self.what = sock, box, url, budget, what
        self._kernel_dropped = 0
        self._rxq_ovfl = None
        opt = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
        try:  # Linux counts the datagrams it dropped for a full buffer; each recvmsg carries the count
            if opt is not None:
                sock.setsockopt(socket.SOL_SOCKET, opt, 1)
                self._rxq_ovfl = opt
        except OSError:
            pass
        self._big_buffer = self._set_buffer(UDP_RECEIVE_BUFFER)
        self._small_since: float | None = None  # the flood buffer asked, and the last pause

    def _set_buffer(self, size: int) -> bool:
        """Ask for a receive buffer of ``size`` bytes (the kernel caps it at its rmem_max); False
        where the system refuses."""
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
            return True
        except OSError:
            return False

    def read(self, size: int) -> list[tuple[bytes, str]]:
        """(datagram, peer) of this wake-up that the budget lets be handled, oldest first."""
        counted = self._rxq_ovfl is not None and hasattr(self.sock, "recvmsg")  # no recvmsg on Windows
        anc = socket.CMSG_SPACE(4) if counted else 0
        batch: list[tuple[bytes, str]] = []
        for _ in range(MAX_DATAGRAMS_READ):  # bounded work per wake-up so close() stays responsive under a flood
            try:
                if counted:
                    data, ancdata, _, addr = self.sock.recvmsg(size, anc)
                else:
                    (data, addr), ancdata = self.sock.recvfrom(size), []
            except (BlockingIOError, InterruptedError):
                break
            for level, kind, cdata in ancdata:
                if level == socket.SOL_SOCKET and kind == self._rxq_ovfl and len(cdata) >= 4:
                    total = int.from_bytes(cdata[:4], sys.byteorder)
                    if total > self._kernel_dropped:
                        self.box.reject_many("overflow", total - self._kernel_dropped,
                                             f"{self.url}: {total - self._kernel_dropped} datagrams dropped by "
                                             "the system (its receive buffer was full)")
                        self._kernel_dropped = total
            batch.append((data, _peer_name(addr)))
        read, skipped = newest_within(batch, self.budget, monotonic(), peer_of=lambda d: d[1])
        if skipped:
            self.box.reject_many("over_rate", skipped, f"{self.url}: {skipped} datagrams over {self.what} skipped "
                                                       "unread; the newest of each peer are read")
        return read

    def resume_at(self) -> float | None:
        """When to read again, if the budget is spent (a flood); None to go on reading."""
        now = monotonic()
        until = self.budget.resume_at(now, RATE_WINDOW)
        if until is None:
            if self._small_since is not None and now - self._small_since > 1.0:
                self._small_since = None  # a second within the budget: room for bursts again
                self._set_buffer(UDP_RECEIVE_BUFFER)
            return None
        if self._small_since is None and self._big_buffer:
            self._set_buffer(FLOOD_RECEIVE_BUFFER)
        self._small_since = now
        return until


class SocketPoseSource(LiveSource):
    """Listens for native-protocol poses on a background thread.

    >>> src = SocketPoseSource(SocketConfig("tcp://127.0.0.1:0")).start()
    >>> src.address          # ('127.0.0.1', port)
    >>> src.latest()         # newest PoseFrame or None, never blocks
    """

    def __init__(self, cfg: SocketConfig = SocketConfig()) -> None:
        self.cfg = cfg
        self.proto, host, port = parse_url(cfg.url)
        self.box = PoseMailbox(capacity=cfg.queue)
        kind = socket.SOCK_STREAM if self.proto == "tcp" else socket.SOCK_DGRAM
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, kind)
        self._paused: dict[socket.socket, float] = {}  # sockets not read until then (over their rate)
        self._udp = None
        if self.proto == "tcp":  # a TCP port in TIME_WAIT rebinds; on UDP it would let two listeners share a port
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        else:  # the socket's budget (each TCP peer has its own)
            self._udp = DatagramReader(self.sock, self.box, cfg.url, RateBudget(cfg.max_rate, cfg.burst),
                                       f"{cfg.max_rate:g} a second")
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            raise PoseSourceError(f"{cfg.url}: cannot listen ({e.strerror})") from None
        if self.proto == "tcp":
            self.sock.listen(cfg.max_peers)
        self.sock.setblocking(False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ngif-socket-source", daemon=True)
        self._peers: dict[socket.socket, TcpStream] = {}

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def start(self) -> "SocketPoseSource":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        for s in list(self._peers):
            s.close()
        self.sock.close()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.sock, selectors.EVENT_READ)
        read_size = max(65536, self.cfg.max_message + 1)
        while not self._stop.is_set():
            timeout = 0.05
            if self._paused:  # sockets over their rate: read again once their time is up
                now = monotonic()
                for s, until in list(self._paused.items()):
                    if until <= now:
                        del self._paused[s]
                        sel.register(s, selectors.EVENT_READ)
                    else:
                        timeout = min(timeout, until - now)
            if not sel.get_map():  # all paused (Windows' select refuses an empty set)
                self._stop.wait(timeout)
                continue
            for key, _ in sel.select(timeout=timeout):
                s = key.fileobj
                try:
                    if s is self.sock and self._udp is not None:
                        for data, peer in self._udp.read(read_size):
                            handle_datagram(data, peer, self.cfg, self.box)
                        self._pause(sel, s, self._udp.resume_at())
                    elif s is self.sock:
                        self._accept(sel)
                    else:
                        self._read_peer(sel, s)
                        if s in self._peers:
                            self._pause(sel, s, self._peers[s].resume_at(monotonic()))
                except Exception:  # a bug of ours, never the peer's input: shown once, and we go on
                    self.box.internal_error(self.cfg.url)
        sel.close()

    def _accept(self, sel) -> None:
        try:
            conn, addr = self.sock.accept()
        except BlockingIOError:
            return
        if len(self._peers) >= self.cfg.max_peers:
            idle = min(self._peers, key=lambda c: self._peers[c].last_pose)  # the longest without a pose
            stream = self._peers[idle]
            if monotonic() - stream.last_pose > self.cfg.idle_evict:
                self.box.reject("refused_peers", f"{stream.peer}: no pose for over {self.cfg.idle_evict:g} s; "
                                                 f"its place goes to {_peer_name(addr)}")
                if self._paused.pop(idle, None) is None:  # a paused peer is not registered
                    sel.unregister(idle)
                self._peers.pop(idle)
                idle.close()
            else:
                self.box.reject("refused_peers", f"{_peer_name(addr)}: too many peers")
                conn.close()
                return
        conn.setblocking(False)
        self._peers[conn] = TcpStream(self.cfg, self.box, _peer_name(addr))
        sel.register(conn, selectors.EVENT_READ)

    def _pause(self, sel, s, until: float | None) -> None:
        """Stop reading ``s`` until ``until`` (its budget spent: a flooding peer); None: go on."""
        if until is not None:
            sel.unregister(s)
            self._paused[s] = until

    def _read_peer(self, sel, conn) -> None:
        pieces, size = [], 0
        while size < MAX_TCP_READ:  # all it has sent (bounded): the newest poses are at the end
            try:
                piece = conn.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                piece = b""
            pieces.append(piece)
            size += len(piece)
            if not piece:
                break
        if not pieces:
            return
        data, gone = b"".join(pieces), pieces[-1] == b""
        stream = self._peers[conn]
        ok = stream.feed(data) if data else True
        if gone or not ok:
            if gone and ok:
                stream.close()
            sel.unregister(conn)
            self._peers.pop(conn, None)
            conn.close()
            self.box.forget_sender(stream.peer)  # gone: a sender that reconnects is one sender, not two


def _peer_name(addr) -> str:
    return f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) and len(addr) >= 2 else str(addr)


def encode_frame(frame: PoseFrame, fmt: str = "json") -> bytes:
    """One native-protocol message for ``frame`` (JSON line with trailing newline, or msgpack)."""
    msg = {"pose": [float(x) for x in frame.pose], "trans": [float(x) for x in frame.trans], "t": float(frame.t)}
    if frame.betas is not None:
        msg["betas"] = [float(x) for x in frame.betas]
    if fmt == "json":
        return (json.dumps(msg, separators=(",", ":")) + "\n").encode()
    if fmt == "msgpack":
        import msgpack
        return msgpack.packb(msg)
    raise ValueError(f"unknown format {fmt!r} (json or msgpack)")
