"""The compiled core (companion._native, issue 14) against its reference, the Python law.

Differential: every step of recorded flights (the paper's four, a rotor-mixer profile, campaign draws with wind,
gusts, tight limits, every r, relaxed stretches) and random states are certified by both cores; the safe
command, both inputs, statuses, every barrier's h, margin, active/relaxed flags, ECBF chain and the predicted
overshoot must agree to 1e-9 (relative to 1 + |value|).  A whole flight flown by either core must leave the
same truth.  Without a Rust toolchain the native core cannot be built and these tests skip, saying so; with one,
a core that failed to build fails them.
"""
from __future__ import annotations

import math
import random
import shutil
import tomllib

import pytest

from companion.law import native
from companion.law.config import BarrierSet
from companion.law.nominal import RateCommand
from companion.law.safety_filter import certify as certify_py
from companion.law.state import Model, VehicleState
from companion.tools import sim
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario, parse_scenario

if not native.available():
    if shutil.which("cargo") is None:
        pytest.skip("no Rust toolchain (cargo) here: the native core is not built", allow_module_level=True)
    pytest.fail(f"cargo is on PATH but the native core is not importable: {native.WHY_NOT}", pytrace=False)

TOL = 1e-9


def _close(a, b, what):
    if isinstance(a, (tuple, list)):
        assert len(a) == len(b), f"{what}: {a!r} vs {b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{what}[{i}]")
        return
    if isinstance(a, str) or isinstance(a, bool) or a is None:
        assert a == b, f"{what}: {a!r} vs {b!r}"
        return
    assert abs(a - b) <= TOL * (1.0 + abs(a)), f"{what}: python {a!r} vs native {b!r}"


def _same(args, kwargs):
    """The QPs' port (``backup`` off: the backup check's port is tests/test_backup.py's, the whole pipeline
    test_a_whole_flight_leaves_the_same_truth_with_either_core's)."""
    kwargs = {**kwargs, "backup": False}
    safe_p, rec_p = certify_py(*args, **kwargs)
    safe_n, rec_n = native.certify(*args, **kwargs)
    _close((safe_p.F, safe_p.p, safe_p.q, safe_p.r), (safe_n.F, safe_n.p, safe_n.q, safe_n.r), "safe")
    _close(rec_p.nominal, rec_n.nominal, "nominal")
    _close(rec_p.safe, rec_n.safe, "inputs")
    assert (rec_p.thrust_status, rec_p.torque_status) == (rec_n.thrust_status, rec_n.torque_status)
    assert rec_p.intervened == rec_n.intervened
    assert [b.kind for b in rec_p.barriers] == [b.kind for b in rec_n.barriers]
    for bp, bn in zip(rec_p.barriers, rec_n.barriers):
        _close((bp.h, bp.margin, bp.active, bp.relaxed, bp.chain), (bn.h, bn.margin, bn.active, bn.relaxed, bn.chain),
               bp.kind)
    _close(rec_p.overshoot, rec_n.overshoot, "overshoot")
    return rec_p


def _recorded(scn, duration, **kw):
    """Every certify call of a flight (python core): (args, kwargs) — state, nominal, barriers, profile, model."""
    calls = []

    def spy(*args, **kwargs):
        calls.append((args, kwargs))
        return certify_py(*args, **kwargs)
    orig = sim.select_core
    sim.select_core = lambda core=None: spy
    try:
        sim.run(scn, duration=duration, backup=False, **kw)    # the QPs' port; the backup's: test_backup.py
    finally:
        sim.select_core = orig
    return calls


# Campaign draws that exercise what the paper's four do not: wind and gusts, rotor mixers, r = 2..8, tight
# velocity limits, lateral position + velocity + tilt together, long relaxed stretches (flights 0, 16, 863 of
# the default envelope, seed 1), written out so that the test does not depend on the envelope's draws.
_DRAWN = {
    "px4-wind-lv": ("px4-sih-quadx", "[wind]\nforce = [-0.9, -0.9, 0.0]\ngust = 0.06\ngust_tau = 2.4\n",
                    [("lateral_velocity", [0.0, 0.0], [0.66, 1.39], 4, [8.6, 8.6, 8.6]),
                     ("altitude_velocity", [0.0], [1.25], 2, [4.25])]),
    "paper-r6-tight": ("paper", "[wind]\nforce = [0.6, -0.7, 0.0]\ngust = 0.02\ngust_tau = 1.5\n",
                       [("lateral_velocity", [0.0, 0.0], [0.73, 0.31], 6, [11.06, 11.06, 11.06])]),
    "ardu-lp-lv-tilt": ("arducopter-sitl", "[wind]\nforce = [0.3, 0.2, 0.0]\ngust = 0.04\ngust_tau = 2.0\n",
                        [("lateral_position", [0.4, -0.3], [1.2, 1.6], 8, [3.0, 3.0, 3.0, 3.0]),
                         ("lateral_velocity", [0.0, 0.0], [0.9, 0.7], 2, [9.0, 9.0, 9.0]),
                         ("tilt", [0.0], [0.45], 4, [10.0, 10.0]),
                         ("altitude_combined", [-3.0, 0.0], [1.5, 0.8], 4, [5.0])]),
}


def _drawn(name):
    profile, wind, bars = _DRAWN[name]
    text = [f'name = "{name}"', 'description = "a drawn flight for the differential test"', f'profile = "{profile}"', "duration = 10.0", "seed = 7", "noise = 0.5",
            "[initial]", "position = [0.0, 0.0, -3.0]", "velocity = [0.3, -0.1, 0.2]", "attitude = [0.0, 0.0, 0.0]",
            "rates = [0.0, 0.0, 0.0]", "[reference]", "amplitude = [3.0, 2.5, 1.0]", "omega = [0.9, 1.1, 0.7]",
            "offset = [0.0, 0.0, -3.0]", 'yaw = "atan2"', wind]
    for kind, c, lim, r, poles in bars:
        text += ["[[barrier]]", f'kind = "{kind}"', f"center = {c}", f"limit = {lim}", f"r = {r}", "enabled = true",
                 f"poles = {poles}"]
    return parse_scenario(tomllib.loads("\n".join(text)), name)


@pytest.mark.parametrize("name", ["lateral-position", "lateral-velocity", "altitude", "unified"])
def test_the_paper_flights_certify_alike_at_every_step(name):
    calls = _recorded(load_scenario(name), 3.0)
    assert len(calls) > 700
    for args, kwargs in calls:
        _same(args, kwargs)


@pytest.mark.parametrize("name", sorted(_DRAWN))
def test_drawn_flights_with_wind_mixers_and_relaxed_steps_certify_alike(name):
    calls = _recorded(_drawn(name), 4.0)
    relaxed = 0
    for args, kwargs in calls:
        rec = _same(args, kwargs)
        relaxed += rec.infeasible
    assert len(calls) > 900
    if name != "px4-wind-lv":
        assert relaxed > 0          # the policy's path is compared too, not only feasible steps


def test_the_unified_flight_on_rotors_certifies_alike():
    calls = _recorded(load_scenario("unified"), 3.0, profile=load_profile("px4-sih-quadx"))
    for args, kwargs in calls:
        _same(args, kwargs)


def _random_state(rng, t):
    phi, th, psi = (rng.uniform(-0.9, 0.9), rng.uniform(-0.9, 0.9), rng.uniform(-math.pi, math.pi))
    from mavlink_msgs.attitude import euler_to_rotmat
    R = euler_to_rotmat(phi, th, psi)
    pos = (rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-6, 0))
    vel = tuple(rng.uniform(-3, 3) for _ in range(3))
    om = tuple(rng.uniform(-6, 6) for _ in range(3))
    dist = tuple(rng.uniform(-2, 2) for _ in range(3))
    return VehicleState(t, pos, vel, R, om, dist, (0.1, 0.1, 0.1))


@pytest.mark.parametrize("profile_name", ["paper", "px4-sih-quadx"])
def test_random_states_and_nominals_certify_alike(profile_name):
    rng = random.Random(14)
    profile = load_profile(profile_name)
    model = Model.from_profile(profile)
    scn = _drawn("ardu-lp-lv-tilt")
    for i in range(1500):
        barriers = BarrierSet(profile, scn.barriers) if i % 2 else BarrierSet(profile, load_scenario("unified").barriers)
        st = _random_state(rng, 0.004 * i)
        nom = RateCommand(rng.uniform(-5, 1.2 * profile.actuator.thrust_max), *(rng.uniform(-8, 8) for _ in range(3)))
        k = rng.choice([0.0, 2.0])
        margins = {} if not k else {
            "lateral_velocity": (0.02, 0.03), "lateral_position": (0.01, 0.01), "altitude_velocity": (0.02,),
            "altitude_combined": (0.01, 0.02), "disturbance": (0.3, 0.4, 0.2), "omega": (0.02, 0.02, 0.02),
            "disturbance_walk": (rng.choice([0.0, 0.6]),)}
        _same((st, nom, barriers, profile, model), dict(margins=margins, hold=rng.choice([0.0, 0.004, 0.01])))


def test_a_whole_flight_leaves_the_same_truth_with_either_core():
    scn = _drawn("ardu-lp-lv-tilt")
    a = sim.run(scn, duration=0.7, core="python", keep_records=True)     # the backup check included
    b = sim.run(scn, duration=0.7, core="native", keep_records=True)
    assert [r.braked for r in a.records] == [r.braked for r in b.records] and a.braked > 0, (a.braked, b.braked)
    for col in ("x", "y", "z", "vx", "vy", "vz"):
        worst = max(abs(u - v) for u, v in zip(a.columns[col], b.columns[col]))
        assert worst < 1e-7, (col, worst)


def test_the_core_is_chosen_by_name_and_an_unknown_one_is_refused():
    assert native.select("python") is certify_py
    assert native.select("native") is native.certify
    assert native.select("auto") is native.certify
    assert native.name_of(native.select("native")) == "native"
    with pytest.raises(ValueError, match="core must be one of"):
        native.select("fortran")


def test_a_parameter_the_compiled_types_cannot_hold_is_answered_alike():
    """The tilt barrier's r is a parameter the law never reads; a fuzzed one (beyond any integer type) once made
    the compiled plan fail and took a live companion down (test_param_fuzz)."""
    scn = load_scenario("unified")
    profile = load_profile(scn.profile)
    barriers = BarrierSet(profile, scn.barriers)
    for name, value in (("QS_TL_EN", 1.0), ("QS_TL_R", 1e12)):
        assert barriers.set_param(name, value) is None, name
    st = VehicleState(0.0, (0.0, 0.0, -3.0), (0.5, 0.2, 0.0), ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
                      (0.1, 0.0, 0.0), (0.0, 0.0, 0.0), (0.1,) * 3)
    _same((st, RateCommand(5.0, 0.3, -0.2, 0.1), barriers, profile, Model.from_profile(profile)), {})


def _estimator_calls(scn, duration):
    """Every call a flight makes on its estimator (python core): (method, args), in order."""
    from companion.law.estimator import StateEstimator
    calls = []
    names = ("command_sent", "update_position", "update_attitude", "state", "std", "omega_std", "input_unknown",
             "state_at", "disturbance")
    real = {n: getattr(StateEstimator, n) for n in names if callable(getattr(StateEstimator, n, None))}

    def spy(name):
        def f(self, *args, **kw):
            calls.append((name, args, kw))
            return real[name](self, *args, **kw)
        return f
    for n in real:
        setattr(StateEstimator, n, spy(n))
    try:
        sim.run(scn, duration=duration, core="python", backup=False)
    finally:
        for n, f in real.items():
            setattr(StateEstimator, n, f)
    return calls


@pytest.mark.parametrize("name", ["unified", "px4-wind-lv"])
def test_the_compiled_estimator_agrees_over_a_flight_with_gaps_and_late_samples(name):
    """The compiled estimator (estimator.rs, whole): the same calls into a python-core and a native-core estimator
    leave the same x and P (1e-9), also through a dropped stretch, a late and an out-of-order sample and an
    unknown input."""
    import numpy as np
    from companion.law.estimator import StateEstimator
    scn = load_scenario(name) if name == "unified" else _drawn(name)
    calls = _estimator_calls(scn, 3.0)
    profile = load_profile(scn.profile)
    ests = [StateEstimator(profile, scn.noise, act_sigma=5e-4, core=c) for c in ("python", "native")]
    assert ests[0]._predict_step.__func__ is not ests[1]._predict_step.__func__
    rng = random.Random(5)
    held = None
    for i, (meth, args, kw) in enumerate(calls):
        if 300 <= i < 380 and meth.startswith("update"):
            continue                                     # 80 samples lost
        if meth == "update_position" and rng.random() < 0.02:
            held = (meth, args, kw)                      # arrives after the next one: out of order
            continue
        if i == 500:
            for e in ests:
                e.input_unknown()
        outs = [getattr(e, meth)(*args, **kw) for e in ests]
        if held is not None and meth == "update_attitude":
            outs += [getattr(e, held[0])(*held[1], **held[2]) for e in ests]
            held = None
        for e_py, e_nat in [ests]:
            assert np.allclose(e_py.kf.x, e_nat.kf.x, rtol=TOL, atol=TOL), (i, meth)
            assert np.allclose(e_py.kf.P, e_nat.kf.P, rtol=TOL, atol=TOL), (i, meth)
    c_py, c_nat = (vars(e.counters) for e in ests)
    assert c_py == c_nat and sum(c_py.values()) > 0
