"""The nominal cascade, the rate ⇄ torque bridge and the barrier parameters."""
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.law.bridge import gyroscopic, rates_to_torques, torques_to_rates
from companion.law.config import BarrierSet
from companion.law.nominal import nominal_command
from companion.law.state import Model, VehicleState
from mavlink_msgs.attitude import euler_to_rotmat
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

PROFILE = load_profile("paper")
MODEL = Model.from_profile(PROFILE)
small = st.floats(-0.5, 0.5)


def level_state(pos=(0.0, 0.0, -3.0), vel=(0.0, 0.0, 0.0), yaw=0.0, omega=(0.0, 0.0, 0.0)):
    return VehicleState(0.0, pos, vel, euler_to_rotmat(0.0, 0.0, yaw), omega)


def test_nominal_hover_thrust_is_mg_and_rates_zero_on_the_reference():
    cmd = nominal_command(level_state(), (0, 0, -3), (0, 0, 0), (0, 0, 0), 0.0, PROFILE.control, MODEL, 36.0)
    assert cmd.F == pytest.approx(MODEL.mass * MODEL.gravity, abs=1e-12)
    assert (cmd.p, cmd.q, cmd.r) == (0.0, 0.0, 0.0)


def test_nominal_sign_slip_fixed_vehicle_below_reference_climbs():
    # NED: reference 1 m above (z_d = -4 < z = -3) -> more thrust than hover.
    cmd = nominal_command(level_state(), (0, 0, -4), (0, 0, 0), (0, 0, 0), 0.0, PROFILE.control, MODEL, 36.0)
    assert cmd.F > MODEL.mass * MODEL.gravity


def test_nominal_sign_slip_fixed_reference_ahead_pitches_nose_down():
    # Reference 1 m north: accelerate north -> R13 must go negative (ẍ = -(F/m) R13) -> pitch
    # forward (nose down) is a negative pitch angle in FRD, reached by a negative q.
    cmd = nominal_command(level_state(), (1, 0, -3), (0, 0, 0), (0, 0, 0), 0.0, PROFILE.control, MODEL, 36.0)
    assert cmd.q < 0 and abs(cmd.p) < 1e-12
    # East: accelerate east -> R23 < 0 -> roll right (positive p).
    cmd = nominal_command(level_state(), (0, 1, -3), (0, 0, 0), (0, 0, 0), 0.0, PROFILE.control, MODEL, 36.0)
    assert cmd.p > 0 and abs(cmd.q) < 1e-12


@settings(deadline=None, max_examples=200)
@given(small, small, st.floats(-math.pi, math.pi), small, small, small)
def test_nominal_pq_realise_the_commanded_R13_R23_rates(roll, pitch, yaw, p0, q0, r0):
    """eq:pq_cmd is the inverse of Ṙ13 = R11 q − R12 p, Ṙ23 = R21 q − R22 p (Ṙ = R[Ω]×)."""
    R = euler_to_rotmat(roll, pitch, yaw)
    st_ = VehicleState(0.0, (0, 0, -3), (0, 0, 0), R, (p0, q0, r0))
    g = PROFILE.control
    cmd = nominal_command(st_, (0.7, -0.4, -3.2), (0.1, 0.2, 0), (0, 0, 0), yaw, g, MODEL, 36.0)
    acc = [g.kp[i] * (d - s) + g.kd[i] * (v - 0) for i, (d, s, v) in
           enumerate(zip((0.7, -0.4, -3.2), (0, 0, -3), (0.1, 0.2, 0)))]
    f_eff = max(cmd.F, 0.1 * MODEL.mass * MODEL.gravity)
    R13_d = max(-g.tilt_max, min(g.tilt_max, -MODEL.mass * acc[0] / f_eff))
    R23_d = max(-g.tilt_max, min(g.tilt_max, -MODEL.mass * acc[1] / f_eff))
    dR13 = R[0][0] * cmd.q - R[0][1] * cmd.p
    dR23 = R[1][0] * cmd.q - R[1][1] * cmd.p
    assert dR13 == pytest.approx(g.attitude_p * (R13_d - R[0][2]), abs=1e-9)
    assert dR23 == pytest.approx(g.attitude_p * (R23_d - R[1][2]), abs=1e-9)


def test_nominal_tilt_cap_holds_for_a_far_reference():
    g = PROFILE.control
    cmd = nominal_command(level_state(), (100, -100, -3), (0, 0, 0), (0, 0, 0), 0.0, g, MODEL, 36.0)
    # From level, Ṙ13 = q, Ṙ23 = -p: P law on the capped targets.
    assert cmd.q == pytest.approx(g.attitude_p * -g.tilt_max)
    assert -cmd.p == pytest.approx(g.attitude_p * g.tilt_max)


def test_nominal_yaw_turns_the_short_way():
    cmd = nominal_command(level_state(yaw=math.radians(170)), (0, 0, -3), (0, 0, 0), (0, 0, 0),
                          math.radians(-170), PROFILE.control, MODEL, 36.0)
    assert cmd.r > 0      # +20° the short way, not -340°
    assert cmd.r == pytest.approx(PROFILE.control.yaw_p * math.radians(20))


@settings(deadline=None, max_examples=300)
@given(st.tuples(small, small, small), st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5)))
def test_bridge_round_trip_is_exact(omega, rates):
    tau = rates_to_torques(rates, omega, MODEL.inertia, PROFILE.rate_gain)
    back = torques_to_rates(tau, omega, MODEL.inertia, PROFILE.rate_gain)
    assert back == pytest.approx(rates, abs=1e-12)


def test_gyroscopic_term_is_omega_cross_I_omega():
    w, I = (0.3, -0.2, 0.5), (0.091, 0.13, 0.182)
    Iw = tuple(i * x for i, x in zip(I, w))
    cross = (w[1] * Iw[2] - w[2] * Iw[1], w[2] * Iw[0] - w[0] * Iw[2], w[0] * Iw[1] - w[1] * Iw[0])
    assert gyroscopic(w, I) == pytest.approx(cross, abs=1e-15)


def test_barrier_parameters_round_trip_and_validate():
    bs = BarrierSet(PROFILE, load_scenario("lateral-velocity").barriers)
    assert bs.get_param("QS_LV_LIM1") == 4.0 and bs.get_param("QS_LV_EN") == 1.0
    assert bs.set_param("QS_LV_LIM1", 1.25) is None
    assert bs.get("lateral_velocity").limit == (1.25, 2.0)
    before = bs.get("lateral_velocity")
    for name, value in (("QS_LV_LIM1", -1.0), ("QS_LV_R", 3.0), ("QS_LV_POLE2", 0.0),
                        ("QS_LV_EN", 0.5), ("QS_LV_LIM1", float("nan")), ("QS_XX_EN", 1.0),
                        ("QS_LV_LIM3", 1.0), ("QS_TL_LIM1", 2.0)):
        assert bs.set_param(name, value), name          # refused with a reason
    assert bs.get("lateral_velocity") == before          # and nothing changed
    names = bs.param_names()
    assert len(names) == len(set(names)) and all(len(n) <= 16 for n in names)
    for n in names:
        bs.get_param(n)


@pytest.mark.parametrize("omega, nominal_p", [((30.0, 0.0, 0.0), 40.0), ((-30.0, 0.0, 0.0), -40.0),
                                              ((0.0, 31.0, 0.0), 0.0)])
def test_safe_rates_are_within_what_the_vehicle_accepts(omega, nominal_p):
    """A vehicle rejects a body rate beyond MAX_BODY_RATE (then it flies on its previous command): the
    torque QP keeps the rate requests its torques map to within it, as constraints (not a clip)."""
    from companion.law.nominal import RateCommand
    from companion.law.safety_filter import certify
    from mavlink_msgs.messages import MAX_BODY_RATE
    bs = BarrierSet(PROFILE, ())
    state = level_state(omega=omega)
    nominal = RateCommand(MODEL.mass * MODEL.gravity, nominal_p, 40.0 if omega[1] else 0.0, 0.0)
    # Without the limit the torques would be reachable (|τ| ≤ 20 N·m) and the rates beyond it.
    tau = rates_to_torques((nominal.p, nominal.q, nominal.r), omega, MODEL.inertia, PROFILE.rate_gain)
    assert max(abs(tau[0]), abs(tau[1])) <= 20.0 and max(abs(nominal.p), abs(nominal.q)) > MAX_BODY_RATE
    safe, rec = certify(state, nominal, bs, PROFILE, MODEL)
    assert abs(safe.p) <= MAX_BODY_RATE + 1e-9 and abs(safe.q) <= MAX_BODY_RATE + 1e-9
    assert rec.torque_status == "optimal" and rec.intervened
    # The closest acceptable request: on the limit, on the nominal's side.
    bound = math.copysign(MAX_BODY_RATE, nominal.p if abs(nominal.p) > MAX_BODY_RATE else nominal.q)
    assert (safe.p if abs(nominal.p) > MAX_BODY_RATE else safe.q) == pytest.approx(bound, abs=1e-9)
