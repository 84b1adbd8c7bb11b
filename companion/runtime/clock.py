"""The vehicle's clock as seen from the companion: when will a command sent now act?

Decisions use the vehicle's timestamps (design.md §2), but a command acts on the vehicle some time
after the telemetry it answers was stamped: the telemetry's trip up, the companion's work, the
command's trip down.  Certifying on the estimate at the telemetry's stamp, as if the command acted
there, is what lockstep does; in real time it left the truth outside a lateral set by 18–60 mm
while the estimate said inside (README, "Real time").  So the companion predicts its estimate to
the vehicle time its command will act at, and this class says what that time is.

Each telemetry message gives a pair (vehicle stamp s, wall time of receipt w) with
w = offset + s / rate + delay, delay ≥ 0 (transport, the vehicle's own scheduling).  The smallest
w − s/rate over a window is the offset plus the smallest delay: the best estimate of the link's
clock offset with the one-way delay folded in (as NTP's minimum filter; Mills, RFC 5905 §10).
The rate is the vehicle clock's speed against the wall clock (1 for a vehicle or a bundled plant
in real time, ≈ ×N for a SITL run with --speedup N), from the window's first and last minima.

The window is short (0.5 s) because the offset does not stay put: a plant waiting for its first
setpoint, a lockstep plant, a SITL whose clock stands still for 0.2–0.3 s (peers.md) all move it
for good.  A 2 s window kept such an old minimum and predicted 36–99 ms ahead for two seconds
(measured: the vehicle left the set and crashed).  A stall lowers the rate estimate for a while,
so the prediction falls short (toward lockstep's "acts at the stamp"), never far ahead; only
stamps newer than the newest count (a re-sent tick is no news of the clock).  Every sample's delay
beyond the smallest is kept for a second (``delay_p95``), reordered ones too (they are the late ones:
with 50 ms of jitter 80 % of the telemetry arrived out of order, and counting only the newest stamps
saw no delay at all); an exact re-send of the newest is not counted.

The minimum filter folds the uplink's smallest delay into the offset, so ``vehicle_time(now)`` is the
vehicle's time now *less* that delay, and a command sent now acts one downlink delay after now.  Neither
is visible in the telemetry alone: with a constant 5 ms each way (the fault proxy) the predicted act time
was 10 ms early, and with 20 ms of jitter about 20 ms early.  The round trip is measured with MAVLink's
TIMESYNC (the companion asks at 20 Hz, PX4, ArduPilot and the plant answer; ``round_trip``), and

    act lead = E[round trip] − E[uplink delay beyond its smallest]     (= uplink smallest + E[downlink])

(medians, as the loop's delays are skewed), with the downlink's jitter as its spread: the larger of the
uplink's (a symmetric link) and what the round trips' variance leaves after the uplink's.  Without TIMESYNC
answers the lead is 0, as before (loopback: a fraction of a ms).

Pure: fed (stamp, wall) pairs; no clock of its own.  Block minima keep the cost O(1) per sample.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

BLOCK = 0.05          # s of wall time per block minimum
WINDOW = 0.5          # s of wall time the minima are kept
RATE_SPAN = 0.2       # s: the window must span this much before the rate is estimated from it
DELAY_WINDOW = 1.0    # s of wall time the delays are kept for delay_p95
DELAY_EVERY = 0.05    # s of arrivals between recomputations of delay_p95
RTT_WINDOW = 3.0      # s of wall time the TIMESYNC round trips are kept
RT_LOSS_WINDOW = 5.0  # s of wall time over which the TIMESYNC requests lost are counted (100 at 20 Hz)
LOSS_WINDOW = 2.0     # s of wall time over which the vehicle's frames lost are counted
LOSS_MIN_FRAMES = 50  # frames the window must span before it says a share


@dataclass
class VehicleClock:
    rate: float = 1.0                                   # vehicle seconds per wall second
    _blocks: list = field(default_factory=list)         # [(w, s)] of each block's minimum, oldest first
    _offset: float | None = None
    newest: float | None = None                         # the newest vehicle stamp seen (s)
    _delays: list = field(default_factory=list)         # [(wall, delay beyond the smallest)] over DELAY_WINDOW
    _p95: tuple | None = None                           # (wall of the newest delay it saw, p95, median, var)
    _rtts: list = field(default_factory=list)           # [(wall, round trip s)] over RTT_WINDOW
    _rtt_stats: tuple | None = None                     # (count, median, variance): a cache
    _rt_outcomes: deque = field(default_factory=deque)  # (wall, answered) of each TIMESYNC request resolved
    _rt_lost: int = 0                                   # how many of those went unanswered (a running count)

    def reset(self) -> None:
        """The vehicle's clock restarted (a reboot): forget everything."""
        self._blocks.clear()
        self._delays.clear()
        self._rtts.clear()
        self._rt_outcomes.clear()
        self._rt_lost = 0
        self._p95 = self._rtt_stats = None
        self._offset = self.newest = None
        self.rate = 1.0

    def observe(self, stamp: float, wall: float) -> None:
        """A telemetry message stamped ``stamp`` (vehicle s) received at ``wall`` (monotonic s)."""
        if self.newest is not None and stamp <= self.newest:
            if stamp < self.newest and self._offset is not None:
                self._note_delay(wall, stamp)    # reordered or late: no news of the clock, but of the link
            return
        self.newest = stamp
        b = self._blocks
        if b and wall - b[-1][2] < BLOCK:
            w, s, start = b[-1]
            if wall - stamp / self.rate < w - s / self.rate:
                b[-1] = (wall, stamp, start)
        else:
            b.append((wall, stamp, wall))
        while wall - b[0][0] > WINDOW:
            b.pop(0)
        if len(b) >= 2 and b[-1][0] - b[0][0] > RATE_SPAN:
            r = (b[-1][1] - b[0][1]) / (b[-1][0] - b[0][0])
            if r > 0.0:
                self.rate = r
        rate = self.rate
        self._offset = min(w - s / rate for w, s, _ in b)
        self._note_delay(wall, stamp)

    def _note_delay(self, wall: float, stamp: float) -> None:
        dl = self._delays
        dl.append((wall, max(0.0, wall - stamp / self.rate - self._offset)))
        while wall - dl[0][0] > DELAY_WINDOW:
            dl.pop(0)

    def delay_p95(self) -> float:
        """The 95th percentile, over the last DELAY_WINDOW s, of each sample's delay beyond the smallest one
        (jitter and added delay: what the prediction has to cover); 0 before there are 20 samples."""
        return self._delay_stats()[0]

    def _delay_stats(self) -> tuple[float, float, float]:
        """(p95, median, variance) of the uplink's delays beyond the smallest; zeros before 20 samples."""
        dl = self._delays
        if len(dl) < 20:
            return 0.0, 0.0, 0.0
        # Sorting a second of samples costs ~30 µs: once per DELAY_EVERY of arrivals, not per decision.
        if self._p95 is None or dl[-1][0] - self._p95[0] >= DELAY_EVERY:
            d = sorted(x for _, x in dl)
            mean = sum(d) / len(d)
            self._p95 = (dl[-1][0], d[int(0.95 * (len(d) - 1))], d[len(d) // 2],
                         sum((x - mean) ** 2 for x in d) / len(d))
        return self._p95[1:]

    def round_trip(self, wall: float, rtt: float) -> None:
        """A TIMESYNC answered: ``rtt`` wall seconds from our request to the vehicle's answer, received at ``wall``."""
        if not rtt >= 0.0:
            return
        r = self._rtts
        r.append((wall, rtt))
        while wall - r[0][0] > RTT_WINDOW:
            r.pop(0)
        self._rtt_stats = None
        self._resolved(wall, True)

    def round_trip_lost(self, wall: float) -> None:
        """A TIMESYNC request went unanswered (the caller's deadline)."""
        self._resolved(wall, False)

    def _resolved(self, wall: float, answered: bool) -> None:
        o = self._rt_outcomes
        o.append((wall, answered))
        self._rt_lost += not answered
        while wall - o[0][0] > RT_LOSS_WINDOW:
            self._rt_lost -= not o.popleft()[1]

    def round_trip_loss(self) -> float | None:
        """The share of TIMESYNC requests unanswered over RT_LOSS_WINDOW (lost either way); None before 20, or
        with none answered (a vehicle that does not answer TIMESYNC: unknown, not lost)."""
        n, lost = len(self._rt_outcomes), self._rt_lost     # (read every decision: O(1), not a sum)
        if n < 20 or lost == n:
            return None
        return lost / n

    def _round_trip_stats(self) -> tuple[int, float, float]:
        if self._rtt_stats is None:
            d = sorted(x for _, x in self._rtts)
            n = len(d)
            mean = sum(d) / n if n else 0.0
            self._rtt_stats = (n, d[n // 2] if n else 0.0, sum((x - mean) ** 2 for x in d) / n if n else 0.0)
        return self._rtt_stats

    def act_lead(self) -> float:
        """Vehicle seconds from ``vehicle_time(now)`` to when a command sent now acts (module docstring); 0
        until three TIMESYNC round trips are in."""
        n, rtt, _ = self._round_trip_stats()
        if n < 3:
            return 0.0
        return max(0.0, rtt - self._delay_stats()[1]) * self.rate

    def act_jitter(self) -> float:
        """1-σ (vehicle s) of when a command sent now acts: the downlink's jitter (module docstring)."""
        _, _, var_up = self._delay_stats()
        n, _, var_rtt = self._round_trip_stats()
        var_down = max(var_up, var_rtt - var_up) if n >= 3 else var_up
        return var_down ** 0.5 * self.rate

    def vehicle_time(self, wall: float) -> float | None:
        """The vehicle's time at wall time ``wall`` (None before the first sample)."""
        if self._offset is None:
            return None
        return (wall - self._offset) * self.rate


__all__ = ["VehicleClock"]


@dataclass
class SequenceLoss:
    """The share of the vehicle's frames lost on the way, from MAVLink's sequence numbers (one 8-bit counter
    per sender and link, advanced by every frame it sends): over the last LOSS_WINDOW s, 1 − received / sent,
    with sent = how far the newest sequence number advanced.  A frame behind the newest (reordered) counts as
    received; a repeat of the newest (a duplicate) does not count.  Delay and jitter are the clock's to measure;
    loss is invisible to it, as a lost sample simply never comes."""
    _head: int | None = None                               # newest sequence number, unwrapped
    _events: deque = field(default_factory=deque)          # (wall, advance, received)
    _sent: int = 0
    _got: int = 0

    def reset(self) -> None:
        self._head = None
        self._events.clear()
        self._sent = self._got = 0

    def observe(self, seq: int, wall: float) -> None:
        if self._head is None:
            self._head, adv = seq, 1
        else:
            d = (seq - self._head) % 256
            if d == 0:
                return
            adv = d if d < 128 else 0
            self._head += adv
        ev = self._events
        ev.append((wall, adv, 1))
        self._sent += adv
        self._got += 1
        while wall - ev[0][0] > LOSS_WINDOW:
            _, a, g = ev.popleft()
            self._sent -= a
            self._got -= g

    def share(self) -> float:
        """Lost share of the frames over the window (0 before LOSS_MIN_FRAMES)."""
        if self._sent < LOSS_MIN_FRAMES:
            return 0.0
        return max(0.0, 1.0 - self._got / self._sent)
