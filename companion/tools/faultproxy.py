"""``safety-companion faultproxy``: a UDP relay that loses, delays, jitters, reorders and duplicates datagrams.

A test tool for the real-time claims (design §5): put it on any link of a flight, e.g. between the
companion and the plant::

    quad-plant --connect udpin:127.0.0.1:14560
    safety-companion faultproxy --a udpout:127.0.0.1:14560 --b udpin:127.0.0.1:14561 --loss 0.05 --delay 5
    safety-companion run --vehicle udpout:127.0.0.1:14561 ...

Each side is a pymavlink-style UDP spec: ``udpin:HOST:PORT`` binds and answers the newest sender
(learned from the first datagram), ``udpout:HOST:PORT`` sends to that address.  Datagrams are forwarded
whole; MAVLink is never parsed, so any bytes pass.

:class:`FaultModel` is the sans-I/O part: fed each datagram with its arrival time, it decides drop,
copies and due time, and hands back what is due at a given time.  :class:`FaultProxy` is the socket
loop around it (select with ~1 ms resolution, sleeping until the next datagram or due time).
"""
from __future__ import annotations

import heapq
import random
import select
import signal
import socket
import time
from dataclasses import dataclass

from ..runtime.signals import stop_on_signals

AB, BA = "a->b", "b->a"          # a datagram received on side a goes out on side b, and back
DIRECTIONS = (AB, BA)
FAULTS = ("loss", "delay", "jitter", "reorder", "duplicate")
REORDER_MAX_HOLD = 0.05          # s a held-back datagram waits for a next one: a 1 Hz HEARTBEAT is not stalled
MAX_WAIT = 0.1                   # s the loop sleeps at most: a stop request is seen within it
DRAIN_MAX = 256                  # datagrams read per socket per wake, so releases stay on time under a flood


def check_fault(name: str, x: float) -> None:
    """ValueError unless ``x`` is a valid value of fault ``name`` (delays in s)."""
    if name in ("delay", "jitter"):
        if not 0.0 <= x < float("inf"):
            raise ValueError(f"expected a delay >= 0 ms, got {x * 1e3:g} ms")
    elif not 0.0 <= x <= 1.0:
        raise ValueError(f"expected a share 0..1, got {x:g}")


@dataclass(frozen=True)
class Faults:
    """One direction's faults.  ``delay`` and ``jitter`` in seconds; the others are shares 0..1."""
    loss: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    reorder: float = 0.0
    duplicate: float = 0.0

    def __post_init__(self):
        for name in FAULTS:
            check_fault(name, getattr(self, name))

    def describe(self) -> str:
        return (f"loss {self.loss:g}, delay {self.delay * 1e3:g} ms, jitter {self.jitter * 1e3:g} ms, "
                f"reorder {self.reorder:g}, duplicate {self.duplicate:g}")


@dataclass
class Counters:
    """One direction's counters.  ``forwarded`` counts copies sent (a duplicate counts twice);
    ``reordered``: datagrams released after one that arrived later (held back or overtaken by jitter);
    ``delayed``: datagrams the model scheduled later than their arrival; ``unsent``: released but not
    sent (no peer learned yet on a udpin side, or a socket error)."""
    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0
    unsent: int = 0
    added_sum: float = 0.0       # s of added delay over the forwarded copies
    added_max: float = 0.0

    def line(self) -> str:
        mean = self.added_sum / self.forwarded if self.forwarded else 0.0
        return (f"received {self.received} forwarded {self.forwarded} dropped {self.dropped} "
                f"duplicated {self.duplicated} reordered {self.reordered} delayed {self.delayed} "
                f"unsent {self.unsent} added delay mean {mean * 1e3:.2f} ms max {self.added_max * 1e3:.2f} ms")


@dataclass(slots=True)
class _Datagram:
    index: int          # arrival order within its direction
    arrival: float
    due: float
    copies: int
    data: bytes


class FaultModel:
    """The fault model, sans I/O: :meth:`push` each datagram with its arrival time, :meth:`release`
    what is due.

    Per datagram, in this order: lost with ``loss``; else due at arrival + ``delay`` + U(0, ``jitter``)
    (jitter reorders by itself); sent twice with ``duplicate``; held back with ``reorder`` until the next
    datagram of its direction that is not held passes, and released right behind it (or alone after
    :data:`REORDER_MAX_HOLD`).  Each direction has its own generator, seeded from ``seed`` through one
    ``random.Random``, and every datagram draws the same four numbers whatever happens to it, so the
    n-th datagram of a direction meets the same fate in every run with that seed, however the two
    directions interleave."""

    def __init__(self, faults: dict[str, Faults], seed: int):
        self.faults = {d: faults.get(d, Faults()) for d in DIRECTIONS}
        root = random.Random(seed)
        self._rng = {d: random.Random(root.getrandbits(64)) for d in DIRECTIONS}
        self.counters = {d: Counters() for d in DIRECTIONS}
        self._held: dict[str, list[_Datagram]] = {d: [] for d in DIRECTIONS}
        self._queue: list[tuple] = []      # heap of (due, order, direction, _Datagram)
        self._order = 0                    # ties at one due time leave in the order scheduled
        self._newest_released = {d: -1 for d in DIRECTIONS}

    def push(self, direction: str, data: bytes, now: float) -> None:
        f, c, rng = self.faults[direction], self.counters[direction], self._rng[direction]
        u_loss, u_jitter, u_dup, u_reorder = rng.random(), rng.random(), rng.random(), rng.random()
        index = c.received
        c.received += 1
        if u_loss < f.loss:
            c.dropped += 1
            return
        copies = 2 if u_dup < f.duplicate else 1
        if copies == 2:
            c.duplicated += 1
        item = _Datagram(index, now, now + f.delay + u_jitter * f.jitter, copies, data)
        if u_reorder < f.reorder:
            self._held[direction].append(item)
            return
        self._schedule(direction, item, item.due)
        for h in self._held[direction]:           # behind this one, in their own order
            self._schedule(direction, h, max(h.due, item.due))
        self._held[direction].clear()

    def release(self, now: float) -> list[tuple[str, bytes]]:
        """Every (direction, datagram) due by ``now``, in order; counts added delay and reordering."""
        for d in DIRECTIONS:
            held = self._held[d]
            while held and held[0].arrival + REORDER_MAX_HOLD <= now:
                h = held.pop(0)
                self._schedule(d, h, max(h.due, h.arrival + REORDER_MAX_HOLD))
        out = []
        while self._queue and self._queue[0][0] <= now:
            due, _, d, h = heapq.heappop(self._queue)
            c = self.counters[d]
            if h.index < self._newest_released[d]:
                c.reordered += 1
            self._newest_released[d] = max(self._newest_released[d], h.index)
            if due > h.arrival:          # by delay, jitter or being held
                c.delayed += 1
            added = now - h.arrival
            for _ in range(h.copies):
                c.forwarded += 1
                c.added_sum += added
                c.added_max = max(c.added_max, added)
                out.append((d, h.data))
        return out

    def unsent(self, direction: str) -> None:
        """The shell could not send a released copy: count it unsent, not forwarded."""
        c = self.counters[direction]
        c.forwarded -= 1
        c.unsent += 1

    def next_due(self) -> float | None:
        """When :meth:`release` next has something to do (None: nothing queued or held)."""
        times = [h[0].arrival + REORDER_MAX_HOLD for h in self._held.values() if h]
        if self._queue:
            times.append(self._queue[0][0])
        return min(times, default=None)

    def queued(self, direction: str) -> int:
        """Datagrams of ``direction`` accepted but not yet released (lost if the proxy stops now)."""
        return sum(1 for e in self._queue if e[2] == direction) + len(self._held[direction])

    def counters_line(self) -> str:
        return " | ".join(f"{d} {self.counters[d].line()} queued {self.queued(d)}" for d in DIRECTIONS)

    def _schedule(self, direction: str, h: _Datagram, due: float) -> None:
        heapq.heappush(self._queue, (due, self._order, direction, h))
        self._order += 1


# -- the socket shell ---------------------------------------------------------------------------------

class Side:
    """One UDP side: a bound socket and the peer it sends to (fixed for udpout, learned for udpin)."""

    def __init__(self, name: str, spec: str):
        # Imported here, not at the top: the CLI's parser is built without pymavlink (cli.py's start-up).
        from mavlink_msgs.link import parse_connection

        if spec.split(":")[0] not in ("udp", "udpin", "udpout"):
            raise ValueError(f"--{name} {spec!r}: expected udpin:HOST:PORT or udpout:HOST:PORT (UDP only)")
        try:
            kind, host, port = parse_connection(spec)
        except ValueError as e:
            raise ValueError(f"--{name} {e}") from None
        self.name, self.spec, self.kind = name, spec, kind
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if kind == "udpin":
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.sock.bind((host, port))
                self.peer = None
            else:
                self.sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
                self.peer = (host, port)
        except OSError as e:
            self.sock.close()
            raise ValueError(f"--{name} {spec}: {e.strerror or e}") from None
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)

    def recv_all(self) -> list[bytes]:
        out = []
        for _ in range(DRAIN_MAX):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except (ConnectionRefusedError, ConnectionResetError):   # ICMP from a peer not up yet
                continue
            if self.kind == "udpin":
                self.peer = addr         # the newest sender: a restarted peer on a new port is followed
            out.append(data)
        return out

    def send(self, data: bytes) -> bool:
        if self.peer is None:
            return False
        try:
            self.sock.sendto(data, self.peer)
            return True
        except OSError:                  # refused, unreachable, buffer full: counted as unsent
            return False

    def close(self) -> None:
        self.sock.close()


class FaultProxy:
    def __init__(self, a: str, b: str, model: FaultModel, *, stats_every: float | None = None, log=print):
        self.a = Side("a", a)
        try:
            self.b = Side("b", b)
        except ValueError:
            self.a.close()
            raise
        self.model, self.stats_every, self.log = model, stats_every, log
        self.out = {AB: self.b, BA: self.a}
        self.running = True

    def banner(self, seed: int) -> str:
        def where(s: Side) -> str:
            host, port = s.sock.getsockname()
            return f"{s.spec} (local {host}:{port})"
        faults = "; ".join(f"{d}: {self.model.faults[d].describe()}" for d in DIRECTIONS)
        return f"faultproxy: a {where(self.a)} <-> b {where(self.b)}; {faults}; seed {seed}"

    def run(self) -> None:
        socks = {self.a.sock: (self.a, AB), self.b.sock: (self.b, BA)}
        next_stats = time.monotonic() + self.stats_every if self.stats_every else None
        try:
            while self.running:
                now = time.monotonic()
                self._send_due(now)
                if next_stats is not None and now >= next_stats:
                    self.log(f"faultproxy: {self.model.counters_line()}", flush=True)
                    next_stats += self.stats_every
                due = [t for t in (self.model.next_due(), next_stats) if t is not None]
                timeout = min([MAX_WAIT] + [t - now for t in due])
                readable, _, _ = select.select(list(socks), [], [], max(0.0, timeout))
                for s in readable:
                    side, d = socks[s]
                    for data in side.recv_all():
                        self.model.push(d, data, time.monotonic())
            self._send_due(time.monotonic())      # what the last wake read and is due already
        finally:
            self.a.close()
            self.b.close()
        self.log(f"faultproxy: final {self.model.counters_line()}", flush=True)

    def _send_due(self, now: float) -> None:
        for d, data in self.model.release(now):
            if not self.out[d].send(data):
                self.model.unsent(d)


# -- the command ----------------------------------------------------------------------------------------

def _number(option: str, text: str, kind: type, ok, what: str):
    try:
        x = kind(text)
    except ValueError:
        raise ValueError(f"{option} {text!r}: expected {what}") from None
    if not ok(x):
        raise ValueError(f"{option} {text}: expected {what}")
    return x


def _value(option: str, name: str, text: str) -> float:
    """A fault option's value (delays given in ms, returned in s)."""
    x = _number(option, text, float, lambda _x: True, "a number")
    x = x / 1e3 if name in ("delay", "jitter") else x
    try:
        check_fault(name, x)
    except ValueError as e:
        raise ValueError(f"{option} {text}: {e}") from None
    return x


def faults_from_args(args) -> dict[str, Faults]:
    """Per-direction faults from ``--NAME`` (both directions) and ``--NAME-ab`` / ``--NAME-ba`` (one, wins)."""
    out = {}
    for d, suffix in ((AB, "ab"), (BA, "ba")):
        values = {}
        for name in FAULTS:
            both, one = getattr(args, name), getattr(args, f"{name}_{suffix}")
            for opt, text in ((f"--{name}", both), (f"--{name}-{suffix}", one)):     # the second wins
                if text is not None:
                    values[name] = _value(opt, name, text)
        out[d] = Faults(**values)
    return out


def run(args) -> int:
    """``safety-companion faultproxy``: bad options raise ValueError (the CLI says one line, exit 2)."""
    try:
        faults = faults_from_args(args)
        stats_every = None if args.stats_every is None else _number(
            "--stats-every", args.stats_every, float, lambda x: 0.0 < x < float("inf"), "seconds > 0")
        seed = (random.SystemRandom().randrange(1 << 31) if args.seed is None else   # in the banner: replayable
                _number("--seed", args.seed, int, lambda x: x >= 0, "an integer >= 0"))
        proxy = FaultProxy(args.a, args.b, FaultModel(faults, seed), stats_every=stats_every)
    except ValueError as e:
        raise ValueError(f"faultproxy {e}") from None
    # SIGTERM and SIGINT end the loop (the final counters line follows), installed before the banner:
    # whoever waits for it may signal at once.
    stopped_by = stop_on_signals(proxy)
    print(proxy.banner(seed), flush=True)
    proxy.run()
    return 130 if signal.SIGINT in stopped_by else 0
