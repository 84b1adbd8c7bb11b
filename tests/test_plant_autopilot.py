"""The emulated flight stack's logic (arming, modes, setpoints, timeout hold), sensors and wind,
driven directly — no sockets (plant/autopilot.py, plant/sensors.py, plant/wind.py)."""
import math
import statistics

import pytest

from mavlink_msgs.dialect import mavlink
from mavlink_msgs.messages import AttitudeTarget
from mavlink_msgs.profile import load_profile
from plant.autopilot import DIALECTS, Autopilot, offboard_loss_action
from plant.dynamics import State
from plant.sensors import Sensors
from plant.vehicle import Vehicle
from plant.wind import Wind

PAPER = load_profile("paper")
HOVER = PAPER.hover_thrust
OFFBOARD = 6 << 16


def rates_sp(thrust=HOVER, p=0.0, q=0.0, r=0.0):
    return AttitudeTarget.rates_thrust(p, q, r, thrust)


def test_ground_start_is_disarmed_in_a_hold_mode_and_motors_off():
    ap = Autopilot(PAPER)
    assert not ap.armed and not ap.offboard
    assert ap.base_mode == mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert ap.demand(State()) == (0.0, (0.0, 0.0, 0.0))


def test_airborne_start_is_armed_in_offboard_and_holds_until_the_first_setpoint():
    ap = Autopilot(PAPER, airborne=True)
    assert ap.armed and ap.offboard and not ap.following
    assert ap.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    F, tau = ap.demand(State(z=-3.0))
    assert F == pytest.approx(PAPER.frame.mass * PAPER.frame.gravity)     # level hover
    assert tau == pytest.approx((0.0, 0.0, 0.0))


def test_offboard_needs_a_recent_setpoint_like_px4():
    ap = Autopilot(PAPER)
    assert ap.arm(True, False, True)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert ap.set_mode(OFFBOARD, 1.0)[0] == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    ap.accept_setpoint(rates_sp(), 1.0)
    assert ap.set_mode(OFFBOARD, 1.2)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert ap.following


def test_setpoints_are_stored_but_not_followed_unless_armed_and_offboard():
    ap = Autopilot(PAPER)
    ap.accept_setpoint(rates_sp(thrust=0.9), 0.0)
    assert not ap.following and ap.demand(State())[0] == 0.0             # disarmed
    ap.arm(True, False, True)
    assert not ap.following                                               # armed, boot mode (hold)
    ap.set_mode(OFFBOARD, 0.1)
    assert ap.following and ap.demand(State())[0] == pytest.approx(0.9 * 36.0)


def test_disarm_in_flight_is_refused_unless_forced():
    ap = Autopilot(PAPER, airborne=True)
    assert ap.arm(False, False, on_ground=False)[0] == mavlink.MAV_RESULT_DENIED and ap.armed
    assert ap.arm(False, True, on_ground=False)[0] == mavlink.MAV_RESULT_ACCEPTED and not ap.armed


def test_setpoint_timeout_runs_the_px4_failsafe_and_the_next_setpoint_resumes_offboard():
    ap = Autopilot(PAPER, airborne=True, setpoint_timeout=0.5)
    ap.accept_setpoint(rates_sp(p=0.5), 0.0)
    assert ap.update(0.5) is None and ap.following
    msg = ap.update(0.504)
    assert msg and "timeout" in msg and "Position mode" in msg and not ap.following
    assert ap.heartbeat_mode == 3 << 16 and ap.custom_mode == OFFBOARD   # shows POSCTL, intends OFFBOARD
    assert ap.update(0.6) is None                                          # said once
    assert "failsafe cleared" in ap.accept_setpoint(rates_sp(p=0.5), 0.7)
    assert ap.following and ap.heartbeat_mode == OFFBOARD


def test_com_obl_rc_act_values_map_to_px4_modes_and_the_rest_to_hold():
    assert offboard_loss_action(0)[1:3] == ("brake", 3 << 16)
    assert offboard_loss_action(1)[1:3] == ("levelclimb", 2 << 16)
    assert offboard_loss_action(4)[1:3] == ("land", 4 << 16 | 6 << 24)
    assert offboard_loss_action(5)[1:] == ("brake", 4 << 16 | 3 << 24, "")
    for n, name in ((2, "Stabilized"), (3, "Return"), (6, "Terminate"), (7, "Disarm")):
        act = offboard_loss_action(n)
        assert act[:3] == ("Hold mode", "brake", 4 << 16 | 3 << 24) and name in act[3] and "not emulated" in act[3]


def test_ardupilot_before_ready_refuses_arming_and_ready_resets_the_mode_to_stabilize():
    ap = Autopilot(PAPER, dialect="ardupilot")
    ap.delay_ready(2.0)
    assert ap.arm(True, False, True) == (mavlink.MAV_RESULT_FAILED, "PreArm: System not initialised")
    assert ap.set_mode(4, 0.5)[0] == mavlink.MAV_RESULT_ACCEPTED and ap.offboard
    assert ap.update(1.996) is None and ap.custom_mode == 4
    assert ap.update(2.0) == "ArduPilot Ready" and ap.custom_mode == 0 and not ap.offboard
    assert ap.arm(True, False, True)[0] == mavlink.MAV_RESULT_ACCEPTED
    airborne = Autopilot(PAPER, dialect="ardupilot", airborne=True)
    airborne.delay_ready(2.0)                                              # booted long ago: no effect
    assert airborne.ready and airborne.update(2.0) is None and airborne.custom_mode == 4


def test_hold_levels_the_vehicle_and_damps_vertical_speed():
    v = Vehicle(PAPER, State(z=-10.0, vz=-2.0, qw=math.cos(0.15), qx=math.sin(0.15)), noise_scale=0.0)
    assert not v.autopilot.following
    for _ in range(750):                                                   # 3 s
        v.advance_tick()
    s = v.state
    assert abs(s.vz) < 0.01 and abs(s.qx) < 1e-3 and abs(s.qy) < 1e-3
    assert s.z < -10.0                                                     # it braked, not fell


def test_landed_hold_idles_the_motors_and_a_setpoint_takes_off():
    v = Vehicle(PAPER, State(), noise_scale=0.0)
    ap = v.autopilot
    ap.arm(True, False, True)
    for _ in range(50):
        v.advance_tick()
    assert v.state.z == 0.0 and v.applied[0] == 0.0
    ap.accept_setpoint(rates_sp(thrust=0.2), v.t)
    ap.set_mode(OFFBOARD, v.t)
    for _ in range(100):
        ap.accept_setpoint(rates_sp(thrust=0.2), v.t)
        v.advance_tick()
    a = 0.2 * 36.0 / PAPER.frame.mass - PAPER.frame.gravity              # eq:lin_accel, level
    assert v.state.z == pytest.approx(-0.5 * a * 0.4 ** 2, abs=1e-9)       # lifted off at once, 0.4 s ago


def test_thrust_ignore_keeps_the_last_thrust():
    ap = Autopilot(PAPER, airborne=True)
    ap.accept_setpoint(rates_sp(thrust=0.3), 0.0)
    ap.accept_setpoint(AttitudeTarget(0, 128 | 64, (0.0, 0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.0), 0.01)
    assert ap.demand(State(z=-1.0))[0] == pytest.approx(0.3 * 36.0)


def test_dialects_encode_modes_as_px4_and_arducopter_do():
    px4, apm = DIALECTS["px4"], DIALECTS["ardupilot"]
    assert px4.custom_mode_from_command(6, 0) == 6 << 16 and px4.is_offboard(6 << 16)
    assert px4.custom_mode_from_command(4, 3) == 4 << 16 | 3 << 24 and not px4.is_offboard(4 << 16 | 3 << 24)
    assert apm.custom_mode_from_command(4, 0) == 4 and apm.is_offboard(4) and not apm.is_offboard(5)
    assert apm.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and px4.autopilot == mavlink.MAV_AUTOPILOT_PX4


def test_sensor_noise_is_seeded_with_the_profile_sigma_per_channel():
    s = State(x=1.0, y=2.0, z=-3.0, vx=0.5)
    a, b = Sensors(PAPER.noise, 11), Sensors(PAPER.noise, 11)
    ma = [a.measure(s) for _ in range(4000)]
    assert ma[:50] == [b.measure(s) for _ in range(50)]                   # same seed, same draws
    assert statistics.pstdev(m.position[2] for m in ma) == pytest.approx(PAPER.noise.position, rel=0.05)
    assert statistics.pstdev(m.velocity[0] for m in ma) == pytest.approx(PAPER.noise.velocity, rel=0.05)
    assert statistics.pstdev(m.euler[0] for m in ma) == pytest.approx(PAPER.noise.attitude, rel=0.05)
    assert statistics.pstdev(m.rates[2] for m in ma) == pytest.approx(PAPER.noise.rates, rel=0.05)
    assert statistics.fmean(m.position[0] for m in ma) == pytest.approx(1.0, abs=0.002)


def test_noise_none_reports_the_truth():
    s = State(x=1.0, z=-3.0, qw=math.cos(0.1), qz=math.sin(0.1), p=0.2)
    m = Sensors(PAPER.noise.scaled(0.0), 1).measure(s)
    assert m.position == (1.0, 0.0, -3.0) and m.rates == (0.2, 0.0, 0.0) and m.quat == s.quat
    assert m.euler[2] == pytest.approx(0.2)


def test_constant_wind_accelerates_by_force_over_mass():
    v = Vehicle(PAPER, State(z=-10.0), noise_scale=0.0, wind=Wind(force=(0.45, 0.0, 0.0)))
    sp = rates_sp()
    for _ in range(250):                                                   # 1 s, level hover thrust
        v.autopilot.accept_setpoint(sp, v.t)
        v.advance_tick()
    assert v.state.vx == pytest.approx(1.0, abs=1e-9)                      # 0.45 N / 0.45 kg · 1 s
    assert v.state.x == pytest.approx(0.5, abs=1e-3)


def test_gust_has_the_stated_stationary_sigma():
    w = Wind(gust=0.3, gust_tau=0.5, seed=4)
    xs = []
    for _ in range(40000):
        w.update(0.05)
        xs.append(w.current()[1])
    assert statistics.pstdev(xs) == pytest.approx(0.3, rel=0.08)
    assert abs(statistics.fmean(xs)) < 0.03


def test_rotor_frame_saturated_by_a_yaw_demand_keeps_level_and_altitude():
    """px4-sih-quadx: 10 rad/s yaw at hover thrust saturates the rotors; the priority (roll/pitch,
    then thrust, then yaw) keeps the frame level and at altitude while yaw gets what is left."""
    prof = load_profile("px4-sih-quadx")
    v = Vehicle(prof, State(z=-10.0), noise_scale=0.0)
    sp = AttitudeTarget.rates_thrust(0.0, 0.0, 10.0, prof.hover_thrust)
    saturated = 0
    for _ in range(500):                                                   # 2 s
        v.autopilot.accept_setpoint(sp, v.t)
        v.advance_tick()
        F, tau = v.applied
        saturated += tau[2] < v.autopilot.demand(v.state)[1][2] - 1e-9
    s = v.state
    assert saturated > 100                                                 # yaw really was limited
    assert abs(s.qx) < 1e-9 and abs(s.qy) < 1e-9                           # level
    assert abs(s.z + 10.0) < 1e-6                                          # thrust kept: altitude held
    assert 0.5 < s.r < 10.0                                                # spinning up, slower than asked
    assert F == pytest.approx(prof.frame.mass * prof.frame.gravity, rel=1e-6)
