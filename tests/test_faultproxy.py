"""``safety-companion faultproxy`` (companion/tools/faultproxy.py): the sans-I/O fault model driven
directly, then the proxy process over real loopback UDP between plain sockets in the test, then a
flight (plant + companion + fly) through it.

Over UDP each test socket sends 2,000 datagrams at 500 Hz carrying ``(sequence, time.monotonic())``;
the receiver timestamps each one with the same clock as it arrives (a select loop that waits exactly
until the next send), so one-way latency is measured to tens of µs.  Loss and reordering are
also checked against the proxy's own final counters and against the fault model fed the same seed.
"""
import math
import re
import select
import signal
import socket
import statistics
import struct
import sys
import time

import pytest
from procs import ProcGroup, free_udp_port

from companion.cli import build_parser
from companion.tools.faultproxy import AB, BA, REORDER_MAX_HOLD, FaultModel, Faults, faults_from_args

N, RATE = 2000, 500.0
PAYLOAD = struct.Struct("<Id")          # sequence, send time (monotonic s)
BANNER = r"faultproxy: a \S+ \(local [\d.]+:(\d+)\) <-> b \S+ \(local [\d.]+:(\d+)\)"
COUNTERS = (r"{d} received (\d+) forwarded (\d+) dropped (\d+) duplicated (\d+) reordered (\d+) delayed (\d+) "
            r"unsent (\d+) added delay mean [\d.]+ ms max [\d.]+ ms queued (\d+)")


def counters(final_line: str, direction: str) -> dict:
    m = re.search(COUNTERS.format(d=re.escape(direction)), final_line)
    assert m, final_line
    keys = ("received", "forwarded", "dropped", "duplicated", "reordered", "delayed", "unsent", "queued")
    return dict(zip(keys, map(int, m.groups())))


def out_of_order(seqs: list[int]) -> int:
    """Datagrams that arrived after one sent later than them."""
    newest, n = -1, 0
    for s in seqs:
        if s < newest:
            n += 1
        newest = max(newest, s)
    return n


def binomial_ok(k: int, n: int, p: float, sigmas: float = 4.0) -> bool:
    return abs(k - n * p) <= sigmas * math.sqrt(n * p * (1 - p))


# -- the fault model, sans I/O ---------------------------------------------------------------------

def dropped_indices(model: FaultModel, direction: str, n: int, other_every: int = 0) -> list[int]:
    """Push n datagrams in ``direction`` (and one in the other direction every ``other_every``);
    the indices the model dropped."""
    out = []
    for i in range(n):
        before = model.counters[direction].dropped
        model.push(direction, b"x", i * 1e-3)
        if model.counters[direction].dropped > before:
            out.append(i)
        if other_every and i % other_every == 0:
            model.push(BA if direction == AB else AB, b"y", i * 1e-3)
    return out


def test_same_seed_same_drop_pattern_whatever_the_other_direction_does():
    faults = {AB: Faults(loss=0.1), BA: Faults(loss=0.3, jitter=0.01)}
    first = dropped_indices(FaultModel(faults, seed=7), AB, 2000)
    assert first == dropped_indices(FaultModel(faults, seed=7), AB, 2000)
    # Each direction draws from its own generator: traffic the other way does not shift the pattern.
    assert first == dropped_indices(FaultModel(faults, seed=7), AB, 2000, other_every=3)
    # Every datagram draws the same numbers whatever its fate: other faults do not shift it either.
    assert first == dropped_indices(FaultModel({AB: Faults(loss=0.1, delay=0.005, jitter=0.02, reorder=0.2,
                                                            duplicate=0.1)}, seed=7), AB, 2000)
    other = dropped_indices(FaultModel(faults, seed=8), AB, 2000)
    assert other != first
    assert binomial_ok(len(first), 2000, 0.1) and binomial_ok(len(other), 2000, 0.1)


def test_delay_releases_exactly_when_due_and_counts_it():
    m = FaultModel({AB: Faults(delay=0.005)}, seed=1)
    m.push(AB, b"one", 10.0)
    m.push(BA, b"back", 10.001)                      # b->a has no delay
    assert m.next_due() == pytest.approx(10.001)
    assert m.release(10.001) == [(BA, b"back")]
    assert m.release(10.0049) == []
    assert m.next_due() == pytest.approx(10.005)
    assert m.release(10.006) == [(AB, b"one")]
    c = m.counters[AB]
    assert (c.forwarded, c.delayed, c.reordered) == (1, 1, 0)
    assert c.added_max == pytest.approx(0.006)       # measured at release, not promised at push
    assert m.counters[BA].delayed == 0 and m.next_due() is None and m.queued(AB) == m.queued(BA) == 0


def test_reorder_holds_back_behind_the_next_datagram():
    m = FaultModel({AB: Faults(reorder=0.3)}, seed=3)
    released = []
    for i in range(1000):                            # 1 kHz, released every ms
        m.push(AB, i.to_bytes(2, "big"), i * 1e-3)
        released += [int.from_bytes(d, "big") for _, d in m.release(i * 1e-3)]
    released += [int.from_bytes(d, "big") for _, d in m.release(1.0 + REORDER_MAX_HOLD)]
    assert sorted(released) == list(range(1000))     # nothing lost, nothing doubled
    late = out_of_order(released)
    assert late == m.counters[AB].reordered
    assert binomial_ok(late, 1000, 0.3)
    # Each datagram that passes is followed by the ones held since the previous one passed, in their
    # own order: cut the output at every new newest, each piece is a run of consecutive indices.
    pieces, newest = [], -1
    for s in released:
        if s > newest:
            pieces.append([s])
            newest = s
        else:
            pieces[-1].append(s)
    lo = 0
    for p in pieces:
        assert p[1:] == sorted(p[1:]) and sorted(p) == list(range(lo, p[0] + 1)), p
        lo = p[0] + 1


def test_a_held_datagram_with_no_successor_leaves_after_the_hold_bound():
    m = FaultModel({BA: Faults(reorder=1.0)}, seed=1)
    m.push(BA, b"heartbeat", 5.0)
    assert m.release(5.0 + REORDER_MAX_HOLD * 0.99) == []
    assert m.next_due() == pytest.approx(5.0 + REORDER_MAX_HOLD)
    assert m.release(5.0 + REORDER_MAX_HOLD) == [(BA, b"heartbeat")]
    assert m.counters[BA].reordered == 0 and m.counters[BA].delayed == 1


def test_duplicate_sends_twice_and_loss_first():
    m = FaultModel({AB: Faults(duplicate=1.0), BA: Faults(loss=1.0, duplicate=1.0)}, seed=1)
    m.push(AB, b"a", 0.0)
    m.push(BA, b"b", 0.0)
    assert m.release(0.0) == [(AB, b"a"), (AB, b"a")]
    assert (m.counters[AB].forwarded, m.counters[AB].duplicated) == (2, 1)
    assert (m.counters[BA].dropped, m.counters[BA].duplicated, m.counters[BA].forwarded) == (1, 0, 0)


@pytest.mark.parametrize("kw", [{"loss": 1.5}, {"loss": -0.1}, {"delay": -0.001}, {"jitter": math.inf},
                                {"reorder": math.nan}, {"duplicate": 2.0}])
def test_bad_faults_are_refused(kw):
    with pytest.raises(ValueError, match="expected"):
        Faults(**kw)


def test_options_per_direction_win_over_both_and_delays_are_ms():
    args = build_parser().parse_args(["faultproxy", "--a", "udpout:127.0.0.1:9", "--b", "udpin:127.0.0.1:0",
                                      "--loss", "0.1", "--loss-ab", "0.3", "--delay", "5", "--jitter-ba", "20"])
    f = faults_from_args(args)
    assert f[AB] == Faults(loss=0.3, delay=0.005) and f[BA] == Faults(loss=0.1, delay=0.005, jitter=0.02)


# -- the proxy process over loopback UDP ----------------------------------------------------------

def proxy_argv(a: str, b: str, *faults: str) -> list[str]:
    return [sys.executable, "-m", "companion", "faultproxy", "--a", a, "--b", b, *faults]


def exchange(procs, *faults: str, stop=signal.SIGTERM):
    """A proxy between a 'vehicle' socket (side a: the proxy sends to it) and a 'companion' socket
    (side b: it sends to the proxy's udpin); both send N datagrams at RATE at once.  Returns
    ({direction: [(seq, latency s)] in arrival order}, the proxy's final line, its exit status)."""
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    comp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        vehicle.bind(("127.0.0.1", 0))
        comp.bind(("127.0.0.1", 0))
        proxy = procs.start("proxy", proxy_argv(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", "udpin:127.0.0.1:0",
                                                *faults), unbuffered=True)
        port_a, port_b = map(int, proxy.wait_for(BANNER, 15).groups())
        got = {AB: [], BA: []}                       # a->b arrives at the companion, b->a at the vehicle
        where = {comp: AB, vehicle: BA}
        t0 = time.monotonic() + 0.05
        for i in range(N + int(0.3 * RATE)):         # 0.3 s of listening after the last send
            due = t0 + i / RATE
            while True:                              # receive, timestamped, until this send is due
                wait = due - time.monotonic()
                readable, _, _ = select.select([comp, vehicle], [], [], max(0.0, wait))
                for s in readable:
                    data = s.recv(64)
                    now = time.monotonic()
                    seq, sent = PAYLOAD.unpack(data)
                    got[where[s]].append((seq, now - sent))
                if wait <= 0:
                    break
            if i < N:
                comp.sendto(PAYLOAD.pack(i, time.monotonic()), ("127.0.0.1", port_b))     # b->a first: b learns us
                vehicle.sendto(PAYLOAD.pack(i, time.monotonic()), ("127.0.0.1", port_a))
        rc = proxy.stop(stop, check=True)
        final = next(line for line in proxy.stdout().splitlines() if line.startswith("faultproxy: final"))
        assert proxy.stderr() == ""
        return got, final, rc
    finally:
        vehicle.close()
        comp.close()


@pytest.fixture
def procs(tmp_path):
    with ProcGroup(tmp_path, kill=True) as group:
        yield group


def test_loss_delay_and_duplicates_per_direction(procs):
    seed = 11
    got, final, rc = exchange(procs, "--loss-ba", "0.1", "--delay-ab", "5", "--duplicate-ab", "0.1",
                              "--seed", str(seed))
    assert rc == 0                                   # SIGTERM: a clean stop, the final counters said
    # b->a: 10 % lost (binomial: sd 13 of 2000; ±2.5 % is 3.7 sd), none delayed.
    seqs = [s for s, _ in got[BA]]
    lost = N - len(seqs)
    assert abs(lost / N - 0.1) <= 0.025, lost
    # The very datagrams the fault model drops with this seed (each direction's n-th draw is fixed).
    expect = dropped_indices(FaultModel({BA: Faults(loss=0.1)}, seed), BA, N)
    assert sorted(set(range(N)) - set(seqs)) == expect
    assert statistics.median(lat for _, lat in got[BA]) < 0.0025
    c = counters(final, BA)
    assert (c["received"], c["dropped"], c["forwarded"], c["unsent"]) == (N, lost, len(seqs), 0)
    # a->b: nothing lost, 5 ms ± 1.5 ms median one-way latency, ~10 % sent twice.
    ab = got[AB]
    assert sorted(set(s for s, _ in ab)) == list(range(N))
    assert abs(statistics.median(lat for _, lat in ab) - 0.005) <= 0.0015
    assert min(lat for _, lat in ab) >= 0.005       # never early
    twice = len(ab) - N
    assert binomial_ok(twice, N, 0.1)
    c = counters(final, AB)
    assert (c["received"], c["forwarded"], c["duplicated"], c["dropped"], c["delayed"]) == (N, len(ab), twice, 0, N)


def test_jitter_spreads_and_reorder_holds_back(procs):
    got, final, rc = exchange(procs, "--jitter-ab", "20", "--reorder-ba", "0.2", "--seed", "5", stop=signal.SIGINT)
    assert rc == 130                                 # Ctrl-C: a clean stop too, as a shell expects
    # a->b: added delay uniform in 0..20 ms: its quantiles (2000 samples: each within ~0.5 ms).
    lat = sorted(1e3 * x for _, x in got[AB])
    assert len(lat) == N
    q = {p: lat[int(p / 100 * (N - 1))] for p in (1, 10, 50, 90, 95)}
    assert q[1] < 1.0 and 1.0 <= q[10] <= 4.0 and 8.5 <= q[50] <= 12.0 and 16.5 <= q[90] <= 20.5, q
    assert q[95] <= 21.5, q
    # 2 ms apart, spread over 20 ms: most overtake or are overtaken.
    late = out_of_order([s for s, _ in got[AB]])
    assert late > 0.2 * N and late == counters(final, AB)["reordered"]
    # b->a: ~20 % held back behind the next one (±2.5 %: 2.8 sd), all delivered.
    seqs = [s for s, _ in got[BA]]
    assert sorted(seqs) == list(range(N))
    late = out_of_order(seqs)
    assert abs(late / N - 0.2) <= 0.025, late
    assert late == counters(final, BA)["reordered"]
    # held one datagram period (2 ms): the median one-way latency is not moved
    assert statistics.median(x for _, x in got[BA]) < 0.0025


@pytest.mark.parametrize("bad, says", [
    (["--loss", "1.5"], "--loss 1.5: expected a share 0..1"),
    (["--delay-ba", "-3"], "--delay-ba -3: expected a delay >= 0 ms"),
    (["--a", "udpout:127.0.0.1"], "--a connection 'udpout:127.0.0.1': expected"),
    (["--b", "tcp:127.0.0.1:5760"], "--b 'tcp:127.0.0.1:5760': expected udpin:HOST:PORT or udpout:HOST:PORT"),
])
def test_bad_arguments_exit_2_with_one_line(procs, bad, says):
    argv = proxy_argv("udpout:127.0.0.1:9", "udpin:127.0.0.1:0") + bad     # argparse: the last --a/--b wins
    p = procs.start("proxy", argv)
    assert p.wait(20) == 2
    err = p.stderr().splitlines()
    assert len(err) == 1 and err[0].startswith("safety-companion: faultproxy ") and says in err[0], err
    assert p.stdout() == ""


# -- a flight through it ----------------------------------------------------------------------------

def test_plant_companion_and_fly_through_a_lossy_link(procs):
    """plant (udpin) <- proxy a | proxy b (udpin) <- companion -> fly; 5 % lost both ways, real time."""
    py = sys.executable
    plant = procs.start("plant", [py, "-m", "plant", "--scenario", "hover", "--connect", "udpin:127.0.0.1:0",
                                  "--duration", "60"])
    pv = plant.local_port()
    proxy = procs.start("proxy", proxy_argv(f"udpout:127.0.0.1:{pv}", "udpin:127.0.0.1:0", "--loss", "0.05",
                                            "--seed", "2"), unbuffered=True)
    pw = int(proxy.wait_for(BANNER, 15).group(2))
    pc = free_udp_port()
    procs.start("companion", [py, "-m", "companion", "run", "--vehicle", f"udpout:127.0.0.1:{pw}",
                              "--commander", f"udpout:127.0.0.1:{pc}", "--gcs", "none", "--scenario", "hover",
                              "--no-barriers", "--quiet"])
    time.sleep(0.3)                                  # the companion bound before the pilot's first packet
    fly = procs.start("fly", [py, "-m", "companion", "fly", "--connect", f"udpin:127.0.0.1:{pc}",
                              "--scenario", "hover", "--duration", "3", "--quiet"])
    rc = fly.wait(60)
    assert rc == 0, (fly.stdout(), fly.stderr())
    assert re.search(r"hover done: t=3\.00/3 s", fly.stdout()), fly.stdout()
    assert proxy.stop(check=True) == 0
    final = next(line for line in proxy.stdout().splitlines() if line.startswith("faultproxy: final"))
    for d in (AB, BA):                               # telemetry a->b, commands b->a (≈ 250 Hz each)
        c = counters(final, d)
        assert c["received"] > 500 and c["dropped"] > 0, final
        assert binomial_ok(c["dropped"], c["received"], 0.05), final
        assert c["forwarded"] == c["received"] - c["dropped"] - c["unsent"] - c["queued"], final
