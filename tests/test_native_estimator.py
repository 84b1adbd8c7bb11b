"""The compiled estimator (companion._native.NativeEstimator, issue 14) against its reference, StateEstimator.

Differential: the calls a recorded flight makes on its estimator (python core, companion/tools/sim.py) are replayed
into a python-core and a native-core estimator, with faults added — a stretch lost for longer than REINIT_GAP, late
samples inside OOSM_HORIZON and beyond it, duplicates, NaN/inf/wrong-length/non-numeric values, time going
backwards, an unknown input, commands acting in the future, the past or now, act_sigma changing — and every
returned value (the bool of update_*, state(), std(), omega_std(), dist_walk(), disturbance, ready, state_at(t) at
several leads) and, after every call, x, P, t, the counters, gusty and input_known must agree to 1e-9 (relative to
1 + |value|); an exception must be the same.  Flights: the paper's unified (calm: the gust model switches off, and
on again after each re-initialisation) and a drawn px4 flight with wind and gusts.  Then seeded random
interleavings of all of it, and the prediction sub-step from random states.  Without a Rust toolchain the native
core cannot be built and these tests skip, saying so; with one, a core that failed to build fails them.
"""
from __future__ import annotations

import math
import random
import shutil

import numpy as np
import pytest

from companion.law import estimator as estimator_mod
from companion.law import native
from companion.law.estimator import (OOSM_HORIZON, REINIT_GAP, EstimatorCounters, NativeStateEstimator,
                                     StateEstimator)
from companion.law.state import VehicleState
from companion.tools import sim
from mavlink_msgs.attitude import wrap_pi
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

if not native.available():
    if shutil.which("cargo") is None:
        pytest.skip("no Rust toolchain (cargo) here: the native core is not built", allow_module_level=True)
    pytest.fail(f"cargo is on PATH but the native core is not importable: {native.WHY_NOT}", pytrace=False)

from test_native_core import _drawn  # noqa: E402 -- the campaign draws written out there (after the skip)

TOL = 1e-9
LEADS = (0.0005, 0.003, 0.0042, 0.012, 0.3)     # state_at(t + lead): within a sub-step, across commands, several


def _close(a, b, what):
    if isinstance(a, VehicleState):
        assert isinstance(b, VehicleState), f"{what}: {b!r}"
        _close((a.t, a.pos, a.vel, a.R, a.omega, a.dist, a.dist_std),
               (b.t, b.pos, b.vel, b.R, b.omega, b.dist, b.dist_std), what)
        return
    if isinstance(a, EstimatorCounters):
        assert vars(a) == vars(b), f"{what}: {vars(a)} vs {vars(b)}"
        return
    if isinstance(a, np.ndarray):
        assert a.shape == b.shape, f"{what}: shape {a.shape} vs {b.shape}"
        bad = np.abs(a - b) > TOL * (1.0 + np.abs(a))
        assert not bad.any(), f"{what}: worst {np.abs(a - b).max():.3e} at {np.argwhere(bad)[0]}"
        return
    if isinstance(a, (tuple, list)):
        assert isinstance(b, (tuple, list)) and len(a) == len(b), f"{what}: {a!r} vs {b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{what}[{i}]")
        return
    if a is None or isinstance(a, (bool, str, type)):
        assert a == b, f"{what}: python {a!r} vs native {b!r}"
        return
    if math.isnan(a):
        assert math.isnan(b), f"{what}: python nan vs native {b!r}"
        return
    assert abs(a - b) <= TOL * (1.0 + abs(a)), f"{what}: python {a!r} vs native {b!r}"


def _outcome(est, meth, args):
    """What a call returns, or the type of what it raises."""
    try:
        if meth == "set_act_sigma":
            est.act_sigma = args[0]
            return None
        attr = getattr(est, meth)
        return attr(*args) if callable(attr) else attr
    except Exception as exc:          # noqa: BLE001 -- the two must raise alike
        return type(exc)


class Pair:
    """A python-core and a native-core estimator driven by the same calls, compared after each."""

    def __init__(self, profile, noise, act_sigma=5e-4):
        self.py = StateEstimator(profile, noise, act_sigma=act_sigma, core="python")
        self.nat = StateEstimator(profile, noise, act_sigma=act_sigma, core="native")
        assert type(self.py) is StateEstimator and type(self.nat) is NativeStateEstimator
        self.n = 0
        self.gusty_seen: set[bool] = set()
        self.returned: list = []

    def call(self, meth, *args):
        a, b = _outcome(self.py, meth, args), _outcome(self.nat, meth, args)
        self.n += 1
        what = f"call {self.n}: {meth}{args!r}"
        _close(a, b, what)
        self.returned.append(a)
        self.same_filter(what)
        return a

    def same_filter(self, what):
        """Without flushing anything (reading kf.x / kf.P does not)."""
        p, n = self.py, self.nat
        _close(p.kf.x, n.kf.x, f"{what}: x")
        _close(p.kf.P, n.kf.P, f"{what}: P")
        _close((p.t, p.gusty, p.input_known, p.act_sigma, p.innovation),
               (n.t, n.gusty, n.input_known, n.act_sigma, n.innovation), what)
        _close(p.counters, n.counters, f"{what}: counters")
        self.gusty_seen.add(p.gusty)

    def read_all(self):
        """Every read-out (each flushes what is pending), state_at at several leads."""
        self.call("ready")
        self.call("state")
        self.call("std")
        self.call("omega_std")
        self.call("dist_walk")
        self.call("disturbance")
        t = self.py.t
        if t is not None:
            for lead in LEADS:
                self.call("state_at", t + lead)
            self.call("state_at", t - 0.01)          # behind the estimate: the estimate itself


def _record(scn, duration, **kw):
    """Every call a flight makes on its estimator (python core): (method, args), in order."""
    calls = []
    names = ("command_sent", "update_position", "update_attitude", "state", "std", "omega_std", "input_unknown",
             "state_at", "dist_walk")
    real = {n: getattr(StateEstimator, n) for n in names}

    def spy(name):
        def f(self, *args):
            calls.append((name, args))
            return real[name](self, *args)
        return f
    for n in real:
        setattr(StateEstimator, n, spy(n))
    try:
        sim.run(scn, duration=duration, core="python", backup=False, **kw)
    finally:
        for n, f in real.items():
            setattr(StateEstimator, n, f)
    return calls


def _replay_with_faults(pair: Pair, calls, seed: int):
    """The flight's calls with faults; returns what was exercised (for the test's own checks)."""
    rng = random.Random(seed)
    t_first = next(a[0] for m, a in calls if m.startswith("update"))
    gap = (t_first + 1.0, t_first + 1.0 + REINIT_GAP + 0.1)           # lost: longer than REINIT_GAP
    unknown_from, unknown_to = t_first + 2.1, t_first + 2.3          # the vehicle not following us
    held: list = []                                                  # (release at call index, call)
    last_t = t_first
    for i, (meth, args) in enumerate(calls):
        if meth.startswith("update"):
            t = args[0]
            last_t = t
            if gap[0] <= t < gap[1]:
                continue
            r = rng.random()
            if r < 0.04:                                             # late, inside the horizon (≤ 8 ticks)
                held.append((i + rng.randint(2, 16), (meth, args)))
                continue
            if r < 0.05:                                             # late beyond the horizon (≥ 0.12 s)
                held.append((i + rng.randint(60, 120), (meth, args)))
                continue
            pair.call(meth, *args)
            if r < 0.07:
                pair.call(meth, *args)                               # duplicated
            elif r < 0.08:                                           # bad values: rejected and counted
                bad = rng.choice([
                    (t + 0.001, (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0)),
                    (t + 0.001, (0.0, 0.0, 0.0), (0.0, math.inf, 0.0)),
                    (math.nan, args[1], args[2]),
                    (math.inf, args[1], args[2]),
                    (t + 0.001, (0.0, 0.0), args[2]),                # five values
                    (t + 0.001, ("a", "b", "c"), args[2]),
                    (t + 0.001, [args[1], args[1]], args[2]),        # nested
                ])
                pair.call(meth, *bad)
            elif r < 0.085:
                pair.call(meth, t - rng.choice([0.05, 0.5, 3.0]), *args[1:])    # time going backwards
            elif r < 0.09:                                           # four + two values: accepted as six
                v = (*args[1], *args[2])
                pair.call(meth, t + 1e-4, list(v[:4]), np.array(v[4:]))
        elif meth == "command_sent":
            F, rates, *rest = args
            t_act = rest[0] if rest else None
            if unknown_from <= last_t < unknown_to:
                pair.call("input_unknown")
                continue
            r = rng.random()
            if r < 0.1:
                t_act = None                                         # from now on
            elif r < 0.2:
                t_act = last_t - 0.01                                # in the past: now
            elif r < 0.3:
                t_act = last_t + rng.uniform(0.0, 0.006)             # in the future, anywhere
            pair.call("command_sent", F, rates, t_act)
            if rng.random() < 0.05:                                  # a second command within the tick
                pair.call("command_sent", F * 1.01, tuple(-v for v in rates), last_t + rng.uniform(0.0, 0.004))
            if rng.random() < 0.02:
                pair.call("set_act_sigma", rng.choice([0.0, 5e-4, 2e-3]))
        else:
            pair.call(meth, *args)
        if rng.random() < 0.02:
            pair.read_all()
        for k, c in [h for h in held if h[0] <= i]:
            pair.call(c[0], *c[1])
        held = [h for h in held if h[0] > i]
    for _k, c in held:
        pair.call(c[0], *c[1])
    pair.read_all()


@pytest.fixture(scope="module")
def flights():
    """Two recorded flights (python core): the paper's unified, calm, with 2 ms latency (commands acting in the
    future, predictions by state_at); a drawn px4 flight with wind and gusts, in lockstep."""
    uni = load_scenario("unified")
    wind = _drawn("px4-wind-lv")
    return {"unified": (uni, _record(uni, 4.5, latency=0.002)), "px4-wind-lv": (wind, _record(wind, 4.5))}


@pytest.mark.parametrize("name", ["unified", "px4-wind-lv"])
def test_a_recorded_flight_replayed_with_faults_runs_alike(flights, name, monkeypatch):
    """The calm flight starts gusty (unknown air) and shows itself calm; the gusty one is started calm here, so
    that its gusts switch the model on."""
    scn, calls = flights[name]
    if name == "px4-wind-lv":
        monkeypatch.setattr(estimator_mod, "START_GUSTY", False)
    assert {m for m, _ in calls} >= {"update_position", "update_attitude", "command_sent", "std", "omega_std"}
    pair = Pair(load_profile(scn.profile), scn.noise)
    _replay_with_faults(pair, calls, seed=11)
    c = pair.py.counters
    assert c.reinitialised >= 1 and c.late_fused > 20 and c.out_of_order > 10 and c.rejected > 5, vars(c)
    assert pair.gusty_seen == {True, False}, "the gust model never switched"
    assert any(isinstance(v, VehicleState) for v in pair.returned)
    assert True in pair.returned and False in pair.returned


def test_the_flights_calls_without_faults_give_the_same_estimates(flights):
    """The plain replay: every value the flight read is the reference's."""
    scn, calls = flights["unified"]
    pair = Pair(load_profile(scn.profile), scn.noise, act_sigma=0.0)
    for meth, args in calls:
        pair.call(meth, *args)
    assert pair.py.counters.updates == sum(m.startswith("update") for m, _ in calls)
    assert sum(isinstance(v, VehicleState) for v in pair.returned) > 1000


@pytest.mark.parametrize("seed", range(24))
def test_random_interleavings_run_alike(seed):
    """Seeded random sequences of every call, at random times around a hover (a sane one: a filter fed noise of
    any size predicts chaotically, and then 1e-12 in x is 1e-5 in state_at(t + 0.3)): pairs and lone messages, ms
    timestamps and arbitrary ones, gaps short and long, late/duplicate/backwards/bad samples, commands at random
    act times, unknown input, act_sigma changes and read-outs at random points."""
    rng = random.Random(seed)
    profile = load_profile(rng.choice(["paper", "px4-sih-quadx"]))
    pair = Pair(profile, rng.choice([0.0, 0.5, 1.0]), act_sigma=rng.choice([0.0, 5e-4]))
    hover = profile.frame.mass * profile.frame.gravity
    t = rng.uniform(0.0, 100.0)
    yaw, yaw_rate = rng.uniform(-math.pi, math.pi), rng.choice([0.0, 0.8, -1.5])    # turning through ±π
    sent = []                                        # (t, kind, pos, vel) of the samples sent, for late copies
    for _ in range(350):
        op = rng.random()
        if op < 0.55:                                # telemetry at the next tick (a pair, or one kind)
            t += rng.choice([0.004, 0.004, 0.004, 0.001 * rng.randint(1, 12), rng.uniform(0.0, 0.02)])
            if rng.random() < 0.03:
                t += rng.uniform(0.1, 1.2)           # a gap, predicted over or re-initialising
            pos = (rng.gauss(0.0, 0.02), rng.gauss(0.0, 0.02), -3.0 + rng.gauss(0.0, 0.02))
            vel = tuple(rng.gauss(0.0, 0.05) for _ in range(3))
            att = (rng.gauss(0.0, 0.05), rng.gauss(0.0, 0.05), wrap_pi(yaw + yaw_rate * t + rng.gauss(0.0, 0.005)))
            rates = tuple(rng.gauss(0.0, 0.05) for _ in range(3))
            kinds = rng.choice([("pos", "att"), ("att", "pos"), ("pos",), ("att",)])
            for k in kinds:
                a, b = (pos, vel) if k == "pos" else (att, rates)
                pair.call("update_position" if k == "pos" else "update_attitude", t, a, b)
                sent.append((t, k, a, b))
        elif op < 0.65 and sent:                     # late (in or beyond the horizon), duplicated or backwards
            tl, k, a, b = rng.choice(sent[-60:])
            tl = rng.choice([tl, tl + rng.uniform(0.0, 0.004), t - rng.uniform(0.0, 1.5 * OOSM_HORIZON)])
            pair.call("update_position" if k == "pos" else "update_attitude", tl, a, b)
        elif op < 0.82:
            rates = tuple(rng.gauss(0.0, 0.3) for _ in range(3))
            t_act = rng.choice([None, t - 0.002, t, t + rng.uniform(0.0, 0.008), t + 0.0005 * rng.randint(1, 10)])
            pair.call("command_sent", hover * rng.uniform(0.9, 1.1), rates, t_act)
        elif op < 0.84:
            pair.call("input_unknown")
        elif op < 0.86:
            pair.call("set_act_sigma", rng.choice([0.0, 1e-4, 5e-4, 3e-3]))
        elif op < 0.88:                              # bad values
            k = rng.choice(["update_position", "update_attitude"])
            pair.call(k, *rng.choice([(t + 0.001, (math.nan,) * 3, (0.0,) * 3), (math.inf, (0.0,) * 3, (0.0,) * 3),
                                      (t + 0.001, (0.0, 0.0), (0.0,) * 3), (t + 0.001, None, (0.0,) * 3),
                                      ("x", (0.0,) * 3, (0.0,) * 3), (t + 0.001, (0.0,) * 4, (0.0,) * 2)]))
        elif op < 0.94:
            lead = rng.choice([-0.01, 0.0, 1e-4, 0.003, 0.0037, 0.01, rng.uniform(0.0, 0.05)])
            pair.call("state_at", (pair.py.t if pair.py.t is not None else t) + lead)
        else:
            pair.read_all()
    pair.read_all()


def test_the_prediction_sub_step_agrees_from_random_states():
    """_predict_step (and with it the per-h constants, made afresh in Rust, cached in Python) for arbitrary h,
    tilted states, known and unknown input."""
    rng = np.random.default_rng(3)
    profile = load_profile("paper")
    for case in range(40):
        pair = Pair(profile, 1.0)
        x = rng.standard_normal(18) * 0.2
        M = rng.standard_normal((18, 18)) * 0.05
        P = M @ M.T + np.eye(18) * 1e-4
        if case % 3 == 0:
            pair.call("input_unknown")
        elif case % 3 == 1:
            pair.call("command_sent", 5.0, tuple(rng.standard_normal(3) * 0.5))
        for e in (pair.py, pair.nat):
            e._xv[:] = x
            e.kf.P = P.copy()
        pair.same_filter(f"case {case}: set")
        for h in (rng.uniform(1e-5, 0.01), 0.004, 0.001 * rng.integers(1, 10)):
            pair.py._predict_step(h)
            pair.nat._predict_step(h)
            pair.same_filter(f"case {case}: h = {h}")


def test_the_core_chooses_the_estimator_and_the_python_core_runs_no_rust(monkeypatch):
    profile = load_profile("paper")
    assert type(StateEstimator(profile, core="python")) is StateEstimator
    assert type(StateEstimator(profile, core="native")) is NativeStateEstimator
    assert type(StateEstimator(profile, core="auto")) is NativeStateEstimator
    monkeypatch.setenv("QS_CORE", "python")
    assert type(StateEstimator(profile)) is StateEstimator
    monkeypatch.setenv("QS_CORE", "native")
    est = StateEstimator(profile)
    assert isinstance(est, NativeStateEstimator) and isinstance(est, StateEstimator)

    class NoRust:
        def __getattr__(self, name):
            raise AssertionError(f"the python core used companion._native.{name}")
    monkeypatch.setattr(native, "_native", NoRust())
    py = StateEstimator(profile, 1.0, act_sigma=5e-4, core="python")
    for i in range(30):
        t = i * 0.004
        py.update_position(t, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0))
        py.update_attitude(t, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0))
        py.command_sent(4.4, (0.1, 0.0, 0.0), t + 0.002)
    py.update_position(0.05, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0))          # late: re-filtered
    assert py.counters.late_fused == 1 and py.state_at(0.2).t == 0.2 and py.ready


def test_module_constants_are_read_when_the_estimator_is_made(monkeypatch):
    """The numbers live in estimator.py: a patched constant reaches the compiled estimator made after it."""
    profile = load_profile("paper")
    monkeypatch.setattr(estimator_mod, "START_GUSTY", False)
    monkeypatch.setattr(estimator_mod, "REINIT_GAP", 0.05)
    pair = Pair(profile, 1.0)
    assert pair.nat.gusty is False
    for t in (0.0, 0.004, 0.1):                  # 0.096 s of silence: longer than the patched gap
        pair.call("update_position", t, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0))
        pair.call("update_attitude", t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert pair.nat.counters.reinitialised == 1
