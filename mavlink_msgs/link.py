"""MAVLink links over UDP/TCP that never block, named by pymavlink connection strings.

``udpin:HOST:PORT`` (or ``udp:``) binds and answers every peer that has sent to it;
``udpout:HOST:PORT`` sends to a fixed address (and hears its replies); ``tcp:HOST:PORT``
connects as a client (ArduPilot SITL's serial 0 on 5760); ``tcpin:HOST:PORT`` accepts one.

:meth:`Link.recv` drains *every* pending datagram at once and hands back decoded messages with
their raw bytes, so a router can forward bytes unchanged.  Each UDP datagram is parsed on its
own: a truncated frame is dropped and counted instead of poisoning the next datagram.
pymavlink does the framing and CRC checks — except on the hot path: a datagram whose every frame is one of the
four hot messages (ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, SET_ATTITUDE_TARGET) with a good CRC is cut
and decoded by the compiled codec (mavlink_msgs._native, issue 14) into the same pymavlink message objects
(tests/test_native_mavlink.py holds them equal); anything else in a datagram sends all of it through pymavlink.
"""
from __future__ import annotations

import errno
import os
import select
import socket
from dataclasses import dataclass, field

from .dialect import mavlink, new_encoder
from .signing import BAD_SIGNATURE, REPLAY, SIGNED, UNSIGNED, SignatureCheck, enable_outgoing

try:
    from . import _native as _codec
    if os.environ.get("QS_CORE") == "python":
        _codec = None                   # the reference everywhere: pymavlink parses
except ImportError:                     # not built: pymavlink parses everything
    _codec = None
_HOT_CLASSES = {mid: mavlink.mavlink_map[mid] for mid in (30, 31, 32, 82)}
_ARRAY_FIELDS = {31: (8,), 82: (4,)}    # repr_offset_q, q: pymavlink hands arrays back as lists
_HOT_ENCODERS = {30: "encode_attitude", 31: "encode_attitude_quaternion", 32: "encode_local_position_ned",
                 82: "encode_set_attitude_target"}

MAX_UDP_PEERS = 16   # udpin answers at most this many distinct senders (newest kept)
# Frames sent together go out in datagrams of at most this many bytes, whole frames each (as PX4's mavlink module
# and ArduPilot's UDP ports pack them; every MAVLink receiver parses several frames per datagram).  Below a
# 1,500-byte Ethernet MTU less the IP and UDP headers, so a datagram is never fragmented on a real network.
DATAGRAM_MAX = 1400


@dataclass(slots=True)
class Received:
    msg: object          # a pymavlink message
    raw: bytes           # the exact bytes received (msg.get_msgbuf())
    addr: tuple | None   # the sender's address
    signed: bool = False  # carries a good signature under the link's key (mavlink_msgs/signing.py)


@dataclass
class LinkStats:
    datagrams: int = 0
    messages: int = 0
    bad_data: int = 0        # CRC errors, garbage, undecodable frames
    unknown: int = 0         # well-framed messages of ids outside the dialect (PX4 sends EVENT, CURRENT_MODE, ...)
    truncated: int = 0       # a datagram that ended inside a frame
    send_errors: int = 0
    foreign: int = 0         # datagrams from an address this link does not talk to (udpout, or locked udpin)
    bad_signature: int = 0   # signed with another key, or altered
    replayed: int = 0        # a good signature with an old timestamp
    unsigned: int = 0        # unsigned frames dropped because the link requires signing
    rejections: list[str] = field(default_factory=list)   # newest reasons, for reporting

    def reject(self, reason: str) -> None:
        self.rejections.append(reason)
        if len(self.rejections) > 64:
            del self.rejections[:32]


def parse_connection(conn: str) -> tuple[str, str, int]:
    """'udpin:127.0.0.1:14540' -> ('udpin', '127.0.0.1', 14540); clear error otherwise."""
    parts = conn.split(":")
    if len(parts) != 3 or parts[0] not in ("udp", "udpin", "udpout", "tcp", "tcpin"):
        raise ValueError(f"connection {conn!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, "
                         f"tcp:HOST:PORT or tcpin:HOST:PORT")
    kind, host, port_s = parts
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"connection {conn!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"connection {conn!r}: port {port} out of range")
    return ("udpin" if kind == "udp" else kind), host, port


def _hot_messages(data: bytes) -> list | None:
    """The datagram's messages decoded by the compiled codec when every frame in it is a hot one with a good CRC
    (the telemetry and setpoint traffic), as pymavlink's parser would build them; None otherwise (pymavlink then
    parses the whole datagram, with all its error accounting)."""
    items = _codec.parse(data)
    if not items:
        return None
    msgs = []
    for off, length, _kind, msgid, sysid, compid, seq, _signed, _crc_ok, fields in items:
        if fields is None:
            return None
        raw = bytearray(data[off:off + length])
        fields = list(fields)
        for i in _ARRAY_FIELDS.get(msgid, ()):
            fields[i] = list(fields[i])
        m = _HOT_CLASSES[msgid](*fields)
        v2 = raw[0] == 0xFD
        siglen = 13 if v2 and raw[2] & 0x01 else 0
        m._signed = False                  # (pymavlink's own check: no key in our parsers; ours is signing.py)
        m._msgbuf = raw
        m._payload = raw[6:-(2 + siglen)]
        m._crc = raw[-(2 + siglen)] | raw[-(1 + siglen)] << 8
        m._header = mavlink.MAVLink_header(msgid, raw[2] if v2 else 0, raw[3] if v2 else 0, raw[1], seq, sysid,
                                           compid)
        msgs.append(m)
    return msgs


def routable_frames(data: bytes, system_id: int, keep: frozenset = frozenset(),
                    unsigned_only: bool = False) -> list[bytes] | None:
    """The frames of a datagram a router may forward on a header peek, before decoding anything: whole frames
    from ``system_id`` with a good CRC, of a message id in the dialect and not in ``keep`` (ids the router must
    read first); ``unsigned_only``: not signed ones either (a link that checks signatures checks those first).
    None when the compiled codec is not built (everything is then decoded first)."""
    if _codec is None:
        return None
    return [data[off:off + length] for off, length, kind, msgid, sysid, _c, _s, signed, crc_ok in _codec.peek(data)
            if kind == 0 and crc_ok and sysid == system_id and msgid not in keep and not (signed and unsigned_only)]


def pack_datagrams(frames: list[bytes], limit: int = DATAGRAM_MAX) -> list[bytes]:
    """Whole frames concatenated, in order, into datagrams of at most ``limit`` bytes (a frame longer than that
    alone in its own)."""
    out: list[bytes] = []
    cur: list[bytes] = []
    size = 0
    for f in frames:
        if cur and size + len(f) > limit:
            out.append(b"".join(cur))
            cur, size = [], 0
        cur.append(f)
        size += len(f)
    if cur:
        out.append(b"".join(cur))
    return out


def _reset_parser(p: mavlink.MAVLink) -> bool:
    """Forget a partial frame; True if there was one."""
    partial = p.buf_len() > 0
    p.buf = bytearray()
    p.buf_index = 0
    p.expected_length = mavlink.HEADER_LEN_V1 + 2
    p.have_prefix_error = False
    return partial


def frame(encoder: mavlink.MAVLink, msg) -> bytes:
    """``msg`` framed by ``encoder`` (its ids, sequence number and signing), the sequence advanced.  The four hot
    messages are packed by the compiled codec, byte for byte as pymavlink's pack (signing included: the
    encoder's signing timestamp advances the same way); anything it will not pack goes through pymavlink."""
    data = _hot_frame(encoder, msg) if _codec is not None else None
    if data is None:
        data = msg.pack(encoder)
    # pack() stamps encoder.seq but only MAVLink.send() advances it; we never call send().
    encoder.seq = (encoder.seq + 1) % 256
    return data


def _hot_frame(encoder: mavlink.MAVLink, msg) -> bytes | None:
    enc = _HOT_ENCODERS.get(msg.get_msgId())
    if enc is None:
        return None
    sig = encoder.signing
    signer = _codec.Signer(sig.secret_key, sig.link_id, sig.timestamp) if sig.sign_outgoing else None
    fields = [tuple(v) if isinstance(v, list) else v for v in (getattr(msg, n) for n in msg.fieldnames)]
    try:
        data = getattr(_codec, enc)(encoder.seq, encoder.srcSystem, encoder.srcComponent, *fields, signer=signer)
    except (TypeError, ValueError, OverflowError):
        return None                      # pymavlink packs it, or says why it cannot
    if signer is not None:
        sig.timestamp += 1               # as pymavlink's sign_packet
    return data


class Link:
    """One MAVLink endpoint.  ``recv()`` returns everything pending; ``send()`` never blocks."""

    def __init__(self, conn: str, system_id: int = 1, component_id: int = 1, *, signing_key: bytes | None = None,
                 require_signed: bool = False, link_id: int = 0):
        """``signing_key``: frames we encode are signed, received signed frames are checked (bad and replayed
        ones dropped and counted); ``require_signed``: unsigned frames are dropped too."""
        self.conn = conn
        self.kind, host, port = parse_connection(conn)
        self.encoder = new_encoder(system_id, component_id)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.stats = LinkStats()
        self.last_send_error = ""
        self.peers: list[tuple] = []          # where udpin replies go
        self.locked: tuple | None = None      # the one address accepted (udpout: its peer; udpin: lock())
        self.signatures = SignatureCheck(signing_key) if signing_key is not None else None
        self.require_signed = require_signed and signing_key is not None
        if signing_key is not None:
            enable_outgoing(self.encoder, signing_key, link_id)
        self._listen: socket.socket | None = None
        self.sock: socket.socket | None = None
        if self.kind == "udpin":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
        elif self.kind == "udpout":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
            # A udpout link talks to one address and hears only it: anyone else on the machine can send to
            # our port (measured: a stranger's QS_LP_EN = 0 reached the companion that way).
            self.peers = [(socket.gethostbyname(host), port)]
            self.locked = self.peers[0]
        elif self.kind == "tcp":
            self.sock = socket.create_connection((host, port), timeout=5.0)
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        else:  # tcpin
            self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listen.bind((host, port))
            self._listen.listen(1)
            self._listen.setblocking(False)
        if self.sock is not None:
            self.sock.setblocking(False)
            if self.kind.startswith("udp"):
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)

    @property
    def local_address(self) -> tuple:
        return (self.sock or self._listen).getsockname()

    def fileno(self) -> int:
        return (self.sock or self._listen).fileno()

    # -- receiving ---------------------------------------------------------------------
    def recv(self, max_datagrams: int = 10_000) -> list[Received]:
        """Every message pending on the socket now (never blocks)."""
        out: list[Received] = []
        for data, addr in self.recv_datagrams(max_datagrams):
            self.decode(data, addr, out)
        return out

    def recv_datagrams(self, max_datagrams: int = 10_000) -> list[tuple[bytes, tuple | None]]:
        """The datagrams (TCP: chunks) pending now, from the addresses this link accepts, not yet decoded
        (:meth:`decode`): a router can forward on a header peek first (:func:`routable_frames`)."""
        out: list[tuple[bytes, tuple | None]] = []
        if self.kind == "tcpin" and self.sock is None:
            self._accept()
            if self.sock is None:
                return out
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:   # e.g. ECONNREFUSED from a udpout peer not yet up
                if e.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                    if self.kind.startswith("tcp"):
                        self._closed()
                    continue
                raise
            if self.kind.startswith("tcp"):
                if not data:
                    self._closed()
                    break
                addr = None
            self.stats.datagrams += 1
            if self.locked is not None and addr != self.locked and not self.kind.startswith("tcp"):
                self.stats.foreign += 1
                self.stats.reject(f"datagram from {addr}: this link talks only to {self.locked}")
                continue
            if self.kind == "udpin":
                self._remember(addr)
            out.append((data, addr))
        return out

    def decode(self, data: bytes, addr, out: list[Received]) -> list[Received]:
        """A datagram from :meth:`recv_datagrams` decoded, its messages appended to ``out``."""
        self._parse(data, addr, out, stream=self.kind.startswith("tcp"))
        return out

    def _parse(self, data: bytes, addr, out: list[Received], stream: bool) -> None:
        msgs = _hot_messages(data) if _codec is not None and not stream else None
        if msgs is not None:
            self._accept_messages(msgs, addr, out)
            return
        try:
            msgs = self.parser.parse_buffer(data) or []
        except Exception as e:   # pymavlink raises on some malformed payloads
            msgs = []
            self.stats.bad_data += 1
            self.stats.reject(f"undecodable frame from {addr}: {e}")
            _reset_parser(self.parser)
        self._accept_messages(msgs, addr, out)
        if not stream and _reset_parser(self.parser):
            self.stats.truncated += 1
            self.stats.reject(f"truncated frame from {addr}")

    def _accept_messages(self, msgs, addr, out: list[Received]) -> None:
        for m in msgs:
            if m.get_type().startswith("UNKNOWN_"):
                # pymavlink hands unknown ids back as UNKNOWN_<id> *without* a CRC check: not forwarded (they
                # cannot be checked), but counted apart from corruption (PX4 SITL: ~3.6/s of EVENT (410),
                # LINK_NODE_STATUS (8), TIME_ESTIMATE_TO_TARGET (380), CURRENT_MODE (436), ...).
                self.stats.unknown += 1
                self.stats.reject(f"unknown message id {m.get_type()[8:]} from {addr} (not in the dialect)")
                continue
            if m.get_type() == "BAD_DATA":
                self.stats.bad_data += 1
                self.stats.reject(f"bad data from {addr}: {getattr(m, 'reason', None) or 'bad frame'}")
                continue
            raw = bytes(m.get_msgbuf())
            signed = False
            if self.signatures is not None:
                verdict = self.signatures.check(raw)
                if verdict in (BAD_SIGNATURE, REPLAY):
                    if verdict == REPLAY:
                        self.stats.replayed += 1
                    else:
                        self.stats.bad_signature += 1
                    self.stats.reject(f"{m.get_type()} from {addr} ({m.get_srcSystem()}/{m.get_srcComponent()}): "
                                      f"{verdict}")
                    continue
                if verdict == UNSIGNED and self.require_signed:
                    self.stats.unsigned += 1
                    self.stats.reject(f"unsigned {m.get_type()} from {addr}: this link requires signing")
                    continue
                signed = verdict == SIGNED
            self.stats.messages += 1
            out.append(Received(m, raw, addr, signed))

    def lock(self, addr: tuple) -> None:
        """From now on accept datagrams only from ``addr`` and send only to it (a udpin link that has learnt
        its one peer, e.g. the vehicle from its first HEARTBEAT)."""
        self.locked = addr
        self.peers = [addr]

    def _remember(self, addr) -> None:
        if addr in self.peers:
            return
        self.peers.append(addr)
        if len(self.peers) > MAX_UDP_PEERS:
            del self.peers[0]

    def _accept(self) -> None:
        try:
            s, _ = self._listen.accept()
        except (BlockingIOError, InterruptedError):
            return
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = s

    def _closed(self) -> None:
        if self.kind == "tcpin" and self.sock is not None:
            self.sock.close()
            self.sock = None
            _reset_parser(self.parser)

    def wait(self, timeout: float) -> bool:
        """Block until something is readable or ``timeout`` s passed."""
        r, _, _ = select.select([self], [], [], max(0.0, timeout))
        return bool(r)

    # -- sending -----------------------------------------------------------------------
    def encode(self, msg) -> bytes:
        """Frame ``msg`` with this link's system/component id and sequence number."""
        return frame(self.encoder, msg)

    def send(self, msg) -> bytes:
        data = self.encode(msg)
        self.send_bytes(data)
        return data

    def send_frames(self, frames: list[bytes]) -> bool:
        """Framed messages sent together: as few datagrams as hold them (:func:`pack_datagrams`).  One datagram
        is one wake-up of the receiver: on this machine a sendto that wakes a waiting process costs ~60 µs
        against ~6 µs when it does not (measured), so a tick's three telemetry frames in one datagram save
        two of them at each hop.  False if any datagram was refused."""
        ok = True
        for data in pack_datagrams(frames):
            ok = self.send_bytes(data) and ok
        return ok

    def send_bytes(self, data: bytes) -> bool:
        """Send raw, already framed bytes (routing keeps them unchanged); False if the socket refused them (counted,
        and the reason kept in ``last_send_error`` for the caller to say)."""
        if self.sock is None:
            return False
        try:
            if self.kind.startswith("tcp"):
                self.sock.send(data)
            else:
                for peer in self.peers:
                    self.sock.sendto(data, peer)
        except OSError as e:          # full buffer (BlockingIOError), refused, unreachable, interrupted, ...
            self.stats.send_errors += 1
            self.last_send_error = f"{type(e).__name__}: {e}"
            return False
        return True

    def close(self) -> None:
        for s in (self.sock, self._listen):
            if s is not None:
                s.close()
        self.sock = self._listen = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def wait_any(links: list[Link], timeout: float) -> list[Link]:
    """Links with something to read, waiting at most ``timeout`` s."""
    r, _, _ = select.select(links, [], [], max(0.0, timeout))
    return r
