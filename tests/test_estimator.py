"""The Kalman estimate (companion/law/estimator.py, design §4, issue 4 item 4 and its last "Done means").

Closed-loop checks fly the paper's unified experiment in-process (companion/tools/sim.py) with the
profile's noise (σ 0.02 m, 0.05 m/s, 0.005 rad, 0.02 rad/s) and compare, on the plant's TRUTH and
with the same seed, the estimate against the raw telemetry.  Unit checks feed the estimator
directly: out-of-order and NaN telemetry, a yaw crossing ±π, a long gap, the noise-free case.
"""
import math

import pytest

from companion.tools import sim
from companion.law.estimator import OOSM_HORIZON, REINIT_GAP, StateEstimator
from mavlink_msgs.attitude import rotmat_to_euler, wrap_pi
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

PROFILE = load_profile("paper")
DT = 0.004
# Per-channel factor by which the estimate's RMS error must beat the raw telemetry's (measured:
# position ×14, velocity ×20, attitude ×20, rates ×34 on unified seed 1; asserted with margin).
RMS_FACTOR = {"position": 4.0, "velocity": 5.0, "attitude": 5.0, "rates": 5.0}
# Issue 4: raw noisy telemetry gave up to 6 mm and 22 mm/s overshoot on the truth; the filter
# must give at most half of that.
VEL_HALF = 0.011


@pytest.fixture(scope="module")
def unified():
    scn = load_scenario("unified")
    out = {}
    for est in ("raw", "kalman"):
        res = sim.run(scn, profile=PROFILE, noise=1.0, estimator=est, seed=1)
        out[est] = (res, {b["kind"]: b["excess"] for b in sim.summarize(scn, PROFILE, res)["barriers"]})
    return out


def test_estimate_beats_raw_noise_on_every_channel(unified):
    res, _ = unified["kalman"]
    assert res.diverged is None
    for ch, factor in RMS_FACTOR.items():
        est, raw = res.est_sq_err[ch], res.raw_sq_err[ch]
        assert est * factor < raw, f"{ch}: estimate RMS {est:.4f} not {factor}x below raw {raw:.4f}"


def test_velocity_overshoot_at_most_half_of_raw(unified):
    _, raw = unified["raw"]
    _, kal = unified["kalman"]
    for kind in ("altitude_velocity", "lateral_velocity"):
        assert kal[kind] <= VEL_HALF, f"{kind}: {kal[kind] * 1000:.1f} mm/s over the limit (raw {raw[kind] * 1000:.1f})"
        assert kal[kind] <= 0.5 * max(raw[kind], VEL_HALF * 2), kind


def test_position_overshoot_with_filter_is_no_worse_than_raw(unified):
    _, raw = unified["raw"]
    _, kal = unified["kalman"]
    for kind in ("altitude_position", "lateral_position"):
        assert kal[kind] <= max(raw[kind], 0.006) + 0.001, kind


def test_position_overshoot_at_most_half_of_raw(unified):
    """Tuning alone left 3.4 mm (the slow ~1–1.4 mm/axis estimate error passes the loop); the filter
    enforcing each barrier 2σ of the estimate inside its limits (QS_EST_K) brings it under 3 mm."""
    _, kal = unified["kalman"]
    assert kal["altitude_position"] <= 0.003 and kal["lateral_position"] <= 0.003


# -- unit checks ------------------------------------------------------------------------------
def hover(est: StateEstimator, n: int, t0: float = 0.0, yaw: float = 0.0, yaw_rate: float = 0.0):
    """Feed n exact ticks of a hover (optionally turning at yaw_rate with that command sent)."""
    mg = PROFILE.frame.mass * PROFILE.frame.gravity
    t = t0
    for i in range(n):
        t = t0 + i * DT
        psi = wrap_pi(yaw + yaw_rate * (t - t0))
        est.update_position(t, (1.0, 2.0, -3.0), (0.0, 0.0, 0.0))
        est.update_attitude(t, (0.0, 0.0, psi), (0.0, 0.0, yaw_rate))
        est.command_sent(mg, (0.0, 0.0, yaw_rate))
    return t


def test_out_of_order_and_duplicates_are_counted_and_ignored():
    """Beyond the re-filtering horizon a late sample is dropped; a duplicate always is."""
    est = StateEstimator(PROFILE, 1.0)
    t = hover(est, 50)
    before = est.state()
    assert not est.update_position(t - 2 * OOSM_HORIZON, (9.0, 9.0, 9.0), (9.0, 9.0, 9.0))
    assert not est.update_attitude(t - 2 * OOSM_HORIZON, (1.0, 1.0, 1.0), (9.0, 9.0, 9.0))
    assert not est.update_position(t, (9.0, 9.0, 9.0), (9.0, 9.0, 9.0))      # duplicate timestamp
    assert est.counters.out_of_order == 3
    after = est.state()
    assert after.t == before.t and after.pos == before.pos and after.vel == before.vel


def _noisy_ticks(n: int, seed: int = 3):
    """n ticks of a vehicle rolling and climbing under changing commands, telemetry with noise: per tick the
    two samples and the command sent after it (acting 1 ms later, as in real time)."""
    import random
    rnd = random.Random(seed)
    mg = PROFILE.frame.mass * PROFILE.frame.gravity
    out = []
    for i in range(n):
        t = 1.0 + i * DT
        p = 0.3 * math.sin(3.0 * t)
        pos = (0.2 * t + rnd.gauss(0, 0.02), -0.1 * t + rnd.gauss(0, 0.02), -3.0 - 0.05 * t + rnd.gauss(0, 0.02))
        vel = (0.2 + rnd.gauss(0, 0.05), -0.1 + rnd.gauss(0, 0.05), -0.05 + rnd.gauss(0, 0.05))
        att = ((0.1 * math.sin(3.0 * t) + rnd.gauss(0, 0.005), rnd.gauss(0, 0.005), 0.2 + rnd.gauss(0, 0.005)),
               (p + rnd.gauss(0, 0.02), rnd.gauss(0, 0.02), rnd.gauss(0, 0.02)))
        out.append((t, ("pos", (pos, vel)), ("att", att), (mg * (1.0 + 0.05 * math.sin(t)), (p, 0.05, 0.0), t + 0.001)))
    return out


def _feed(est: StateEstimator, samples) -> None:
    for _t, kind, (a, b) in samples:
        (est.update_position if kind == "pos" else est.update_attitude)(_t, a, b)


def test_a_late_sample_is_fused_as_if_it_had_come_in_order():
    """Out-of-sequence fusion (OOSM_HORIZON): samples arriving up to ~20 ms late and out of order — a jittered
    link — leave the filter exactly where the same samples in order leave it (state and covariance), with the
    same commands sent at the same moments of arrival."""
    ticks = _noisy_ticks(120)
    ref = StateEstimator(PROFILE, 1.0, act_sigma=5e-4)
    late = StateEstimator(PROFILE, 1.0, act_sigma=5e-4)
    held = []                            # (release tick, sample) for the late link
    for i, (t, pos, att, (F, rates, t_act)) in enumerate(ticks):
        _feed(ref, [(t, *pos), (t, *att)])
        ref.command_sent(F, rates, t_act)
        due = [(t, *pos), (t, *att)]
        if i % 3 == 1:                   # every third tick's position, 5 ticks (20 ms) late
            held.append((i + 5, due.pop(0)))
        if i % 7 == 2:                   # and some attitude samples 2 ticks late
            held.append((i + 2, due.pop()))
        _feed(late, due + [s for k, s in held if k == i])
        held = [(k, s) for k, s in held if k != i]
        late.command_sent(F, rates, t_act)
    _feed(late, [s for _k, s in held])
    _feed(ref, [])
    a, b = ref.state(), late.state()
    assert late.counters.late_fused > 40 and late.counters.out_of_order == 0
    assert a.t == b.t
    for u, v in ((a.pos, b.pos), (a.vel, b.vel), (a.omega, b.omega)):
        assert max(abs(x - y) for x, y in zip(u, v)) < 1e-9, (u, v)
    assert abs(ref.kf.P - late.kf.P).max() < 1e-9
    # Dropping the late samples instead (the filter before) leaves it measurably elsewhere.
    drop = StateEstimator(PROFILE, 1.0, act_sigma=5e-4)
    for i, (t, pos, att, (F, rates, t_act)) in enumerate(ticks):
        _feed(drop, [s for j, s in enumerate([(t, *pos), (t, *att)]) if not (j == 0 and i % 3 == 1)
                     and not (j == 1 and i % 7 == 2)])
        drop.command_sent(F, rates, t_act)
    assert max(abs(x - y) for x, y in zip(a.vel, drop.state().vel)) > 1e-4


def test_nan_and_inf_measurements_are_rejected():
    est = StateEstimator(PROFILE, 1.0)
    t = hover(est, 50)
    assert not est.update_position(t + DT, (math.nan, 0.0, -3.0), (0.0, 0.0, 0.0))
    assert not est.update_attitude(t + DT, (0.0, math.inf, 0.0), (0.0, 0.0, 0.0))
    assert not est.update_attitude(math.nan, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert est.counters.rejected == 3
    s = est.state()
    assert all(math.isfinite(v) for v in (*s.pos, *s.vel, *s.omega))
    assert abs(s.pos[2] + 3.0) < 0.01
    # A later good message is still accepted.
    assert est.update_position(t + 2 * DT, (1.0, 2.0, -3.0), (0.0, 0.0, 0.0))


def test_yaw_crossing_pi_does_not_jump():
    est = StateEstimator(PROFILE, 1.0)
    rate = 1.0                     # rad/s, turning through +π at t ≈ 0.14 s
    yaw0 = math.pi - 0.3
    hover(est, 1, yaw=yaw0, yaw_rate=rate)
    prev = None
    for i in range(1, 200):
        t = i * DT
        psi_true = wrap_pi(yaw0 + rate * t)
        est.update_position(t, (1.0, 2.0, -3.0), (0.0, 0.0, 0.0))
        est.update_attitude(t, (0.0, 0.0, psi_true), (0.0, 0.0, rate))
        est.command_sent(PROFILE.frame.mass * PROFILE.frame.gravity, (0.0, 0.0, rate))
        psi = rotmat_to_euler(est.state().R)[2]
        assert abs(wrap_pi(psi - psi_true)) < 0.01, (t, psi, psi_true)
        if prev is not None:
            assert abs(wrap_pi(psi - prev)) < 0.02       # continuous modulo 2π: no jump at the cut
        prev = psi
    assert wrap_pi(yaw0 + rate * 199 * DT) < 0          # the truth did cross +π → −π


def test_gap_is_predicted_over_and_long_gap_reinitialises():
    est = StateEstimator(PROFILE, 1.0)
    t = hover(est, 50)
    # A short gap (0.2 s) is predicted over with the last command held.
    t2 = t + 0.2
    est.update_position(t2, (1.0, 2.0, -3.0), (0.0, 0.0, 0.0))
    est.update_attitude(t2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert est.counters.reinitialised == 0 and abs(est.state().pos[2] + 3.0) < 0.01
    # A long gap re-initialises from the next measurements: the vehicle moved meanwhile.
    t3 = t2 + REINIT_GAP + 0.5
    est.update_position(t3, (5.0, -1.0, -7.0), (0.5, 0.0, -1.0))
    est.update_attitude(t3, (0.1, -0.1, 1.0), (0.0, 0.2, 0.0))
    assert est.counters.reinitialised == 1
    assert est.ready
    s = est.state()
    assert s.t == t3
    assert max(abs(a - b) for a, b in zip(s.pos, (5.0, -1.0, -7.0))) < 1e-9
    assert max(abs(a - b) for a, b in zip(rotmat_to_euler(s.R), (0.1, -0.1, 1.0))) < 1e-9
    # Until both kinds arrive after a re-initialisation, the estimate is not ready.
    est.update_position(t3 + 2.0, (5.0, -1.0, -7.0), (0.0, 0.0, 0.0))
    assert not est.ready and est.counters.reinitialised == 2


def test_noise_free_estimate_tracks_the_truth():
    scn = load_scenario("unified")
    res = sim.run(scn, profile=PROFILE, noise=0.0, estimator="kalman", duration=5.0)
    assert res.diverged is None
    lim = {"position": 1e-3, "velocity": 5e-3, "attitude": 1e-3, "rates": 5e-3}
    for ch, v in res.est_sq_err.items():
        assert v < lim[ch], f"{ch}: {v:.2e}"


def test_selection_update_equals_filterpys_update():
    """The update on the selected blocks of P (H only selects states) is filterpy's
    KalmanFilter.update term for term: same x and P on a random prior, for each message kind."""
    import numpy as np
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(7)
    for kind in ("pos", "att", "both"):
        est = StateEstimator(PROFILE, 1.0)
        rows, _, r, R = est._sel[kind]
        M = rng.standard_normal((18, 18)) * 0.05
        P0, x0 = M @ M.T + np.eye(18) * 1e-4, rng.standard_normal(18) * 0.1
        z = rng.standard_normal(len(rows)) * 0.1
        est.kf.P = P0.copy()
        est._xv[:] = x0
        est._update(z.copy(), *est._sel[kind])
        ref = KalmanFilter(dim_x=18, dim_z=len(rows))
        ref.x, ref.P = x0.reshape(-1, 1).copy(), P0.copy()
        H = np.zeros((len(rows), 18))
        H[np.arange(len(rows)), rows] = 1.0
        ref.update(z.reshape(-1, 1), R=R, H=H)
        assert np.abs(est.kf.x - ref.x).max() < 1e-12, kind
        assert np.abs(est.kf.P - ref.P).max() < 1e-12, kind


def _hover_estimator():
    est = StateEstimator(PROFILE, noise_scale=1.0)
    m, g = PROFILE.frame.mass, PROFILE.frame.gravity
    est.update_position(0.0, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0))
    est.update_attitude(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert est.ready
    return est, m * g


@pytest.mark.parametrize("t_act, ms_under_new", [(None, 4), (0.0, 4), (0.002, 2), (0.0035, 0.5), (0.01, 0)])
def test_a_command_acts_from_the_vehicle_time_it_takes_effect(t_act, ms_under_new):
    """Real time: a command reaches the autopilot a few ms after its tick; the model's input switches
    then, not at the tick.  The rate loop is the autopilot's discrete one (1 kHz, Kω = 20/s):
    p = 1 − (1 − Kω/1000)ⁿ after n ms of a 1 rad/s request from rest."""
    est, hover = _hover_estimator()
    est.command_sent(hover, (1.0, 0.0, 0.0), t_act)
    before = est.state()
    p = est.state_at(0.004).omega[0]
    kw = PROFILE.rate_gain[0]
    assert p == pytest.approx(1.0 - (1.0 - kw / 1000.0) ** ms_under_new, abs=1e-12)
    assert est.state() == before                 # a prediction for the QPs changes nothing
    est.update_attitude(0.004, (0.0, 0.0, 0.0), (p, 0.0, 0.0))   # the filter itself switches there too
    est.update_position(0.004, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0))
    assert est.state().omega[0] == pytest.approx(p, abs=2e-3)


def test_a_later_command_supersedes_one_still_in_flight():
    est, hover = _hover_estimator()
    est.command_sent(hover, (1.0, 0.0, 0.0), 0.003)
    est.command_sent(hover, (-1.0, 0.0, 0.0), 0.002)   # sent later, acts earlier: the first never acts
    kw = PROFILE.rate_gain[0]
    assert est.state_at(0.004).omega[0] == pytest.approx(-(1.0 - (1.0 - kw / 1000.0) ** 2), abs=1e-12)


def test_the_flight_path_imports_filterpys_kalman_filter_alone():
    """A restarted companion must command within a second (issue 11): its imports must not pull in the rest of
    filterpy (``import filterpy`` imports every subpackage and, through filterpy.stats, scipy.stats: 0.6 s).
    The class is filterpy's own, and a later full ``import filterpy`` still works and reuses it."""
    import subprocess
    import sys
    code = ("import sys, companion.runtime.process as p, companion.law.estimator as e; "
            "bad = [m for m in ('scipy.stats', 'scipy.ndimage', 'filterpy', 'filterpy.stats') if m in sys.modules]; "
            "import filterpy, filterpy.kalman; "
            "print(bad, e.KalmanFilter is filterpy.kalman.KalmanFilter, e.KalmanFilter.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[]", "True", "filterpy.kalman.kalman_filter"], out.stdout
