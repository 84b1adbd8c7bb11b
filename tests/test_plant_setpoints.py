"""The plant flies position targets (issue 15): SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT as PX4's offboard mode and
ArduCopter's GUIDED take them (plant/autopilot.py: position_control, accept_position_target; plant/node.py).

The first part drives the real node and autopilot in-process (no sockets; messages packed and parsed by pymavlink as
on the wire, sim time, the plant's own physics; noise off); then a plain pymavlink client streams MAVROS-style targets
to the plant over loopback UDP, and MAVSDK 4.x runs its canonical offboard start straight to the plant.  Both judge
on the plant's truth log.
"""
import asyncio
import io
import math
import sys
import time

import pytest

from mavlink_msgs.attitude import euler_to_quat, wrap_pi
from mavlink_msgs.dialect import mavlink
from mavlink_msgs.messages import AttitudeTarget, stop_target
from mavlink_msgs.position_target import (BODY_FRD, BODY_NED, BODY_OFFSET_NED, GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT,
                                          LOCAL_NED, LOCAL_OFFSET_NED, PositionTarget, resolve)
from mavlink_msgs.profile import load_profile
from plant import geo
from plant.autopilot import MPC_XY_VEL_MAX, ORIGIN, yaw_of
from plant.dynamics import State
from plant.node import Node
from plant.vehicle import Vehicle

PAPER = load_profile("paper")
HOVER = PAPER.hover_thrust
OFFBOARD, GUIDED = 6 << 16, 4
# type_mask (POSITION_TARGET_TYPEMASK): what each kind ignores.
IGN_POS, IGN_VEL, IGN_ACC, FORCE, IGN_YAW, IGN_RATE = 7, 56, 448, 512, 1024, 2048
POSITION = IGN_VEL | IGN_ACC | IGN_RATE              # MAVSDK set_position_ned: position + yaw
VELOCITY = IGN_POS | IGN_ACC | IGN_RATE              # MAVSDK set_velocity_ned: velocity + yaw
BODY_VEL = IGN_POS | IGN_ACC | IGN_YAW               # MAVSDK set_velocity_body: velocity + yaw rate
MAVROS_PVY = IGN_ACC | IGN_RATE                      # MAVROS setpoint_raw: position + velocity + yaw
ACCEL = IGN_POS | IGN_VEL | IGN_YAW | IGN_RATE

_MAV = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)


def wire(msg):
    """``msg`` as the plant gets it: packed (float32 fields) and parsed back by pymavlink."""
    return _MAV.parse_buffer(msg.pack(_MAV))[0]


def local(mask, frame=LOCAL_NED, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.0,
          yaw_rate=0.0, ms=0):
    return wire(mavlink.MAVLink_set_position_target_local_ned_message(ms, 1, 1, frame, mask, *pos, *vel, *acc, yaw,
                                                                      yaw_rate))


def global_int(mask, frame, lat, lon, alt, yaw=0.0, ms=0):
    return wire(mavlink.MAVLink_set_position_target_global_int_message(ms, 1, 1, frame, mask, lat, lon, alt,
                                                                       0, 0, 0, 0, 0, 0, yaw, 0.0))


def tilt(s):
    return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (s.qx * s.qx + s.qy * s.qy)))))


class Sim:
    """The real node and vehicle without links: messages in through Node.receive/apply_setpoint, ticks stepped."""

    def __init__(self, dialect="px4", pos=(0.0, 0.0, -5.0), yaw=0.0, timeout=None):
        self.v = Vehicle(PAPER, State(*pos, 0.0, 0.0, 0.0, *euler_to_quat(0.0, 0.0, yaw)), noise_scale=0.0,
                         dialect=dialect, setpoint_timeout=timeout)
        self.ap = self.v.autopilot
        self.log = io.StringIO()
        self.node = Node(self.v, [], log=self.log)

    def send(self, msg):
        sp = self.node.receive(msg)
        if sp is not None:
            self.node.apply_setpoint(sp)
        return sp

    def run(self, seconds, msg=None, hz=50.0):
        """Step ``seconds`` of sim time, sending ``msg`` (a message, or a function of the sim time giving one) at
        ``hz`` meanwhile (None: nothing); the state after every tick."""
        every = max(1, round(self.v.rate_hz / hz))
        out = []
        for k in range(round(seconds * self.v.rate_hz)):
            if msg is not None and k % every == 0:
                self.send(msg(self.v.t) if callable(msg) else msg)
            said = self.v.advance_tick()
            if said:
                self.node._announce(said)
            out.append(self.v.state)
        return out

    @property
    def text(self):
        return self.log.getvalue()


def near(a, b, tol):
    return all(abs(x - y) <= tol for x, y in zip(a, b))


# -- the controller ------------------------------------------------------------------------------------------------

def test_a_position_target_is_reached_and_held_at_the_yaw_of_arrival():
    sim = Sim(yaw=0.4)
    states = sim.run(10.0, local(POSITION | IGN_YAW, pos=(4.0, -3.0, -7.0)))
    s = states[-1]
    assert sim.ap._law == "position" and sim.ap.tracking
    assert near(s.position, (4.0, -3.0, -7.0), 0.03), s.position
    assert near(s.velocity, (0.0, 0.0, 0.0), 0.02), s.velocity
    assert abs(yaw_of(s.quat) - 0.4) < 0.01                       # yaw ignored: held where it was
    assert all(abs(yaw_of(x.quat) - 0.4) < 0.02 for x in states)
    assert sim.node.counters.rejected_setpoints == 0


def test_a_velocity_target_is_tracked_and_the_target_yaw_flown():
    sim = Sim()
    states = sim.run(14.0, local(VELOCITY, vel=(2.0, -1.0, -0.5), yaw=-1.0))
    assert sim.ap.pc_output.vel_sp == pytest.approx((2.0, -1.0, -0.5))
    # PX4's velocity PI (P 1.8, I 0.4 /s²) overshoots a step by ~9 %, gone with a ~4 s time constant.
    assert max(s.vx for s in states) < 2.0 * 1.12
    for s in states[-250:]:                                      # the last second: steady state
        assert near(s.velocity, (2.0, -1.0, -0.5), 0.02), s.velocity
    assert abs(yaw_of(states[-1].quat) + 1.0) < 0.01


def test_an_acceleration_target_is_the_acceleration_and_an_axis_given_nothing_is_held():
    sim = Sim()
    states = sim.run(2.0, local(ACCEL | 4 | 32 | 256, acc=(2.0, 0.0, 0.0)))   # z: nothing given (held)
    a = (states[-1].vx - states[124].vx) / (1.5 - 0.5 / 250)      # from 0.5 s on (the lean took its time)
    assert a == pytest.approx(2.0, abs=0.05)
    assert all(abs(s.z + 5.0) < 0.03 and abs(s.vy) < 0.01 for s in states)


def test_body_frame_velocity_is_rotated_by_the_yaw():
    for frame in (BODY_NED, BODY_FRD):
        sim = Sim(yaw=math.pi / 2)                                  # facing east
        states = sim.run(12.0, local(BODY_VEL, frame=frame, vel=(1.5, 0.5, 0.0)))  # forward 1.5, right 0.5
        assert sim.ap.target.vel == pytest.approx((-0.5, 1.5, 0.0), abs=1e-6)
        assert near(states[-1].velocity, (-0.5, 1.5, 0.0), 0.03), (frame, states[-1].velocity)
        assert abs(yaw_of(states[-1].quat) - math.pi / 2) < 0.01


def test_local_offset_is_relative_to_the_arrival_position_and_body_offset_to_the_heading():
    sim = Sim(pos=(3.0, 2.0, -5.0), timeout=30.0)                 # one target, not a stream
    sim.send(local(POSITION | IGN_YAW, frame=LOCAL_OFFSET_NED, pos=(1.0, 1.0, -1.0)))
    assert sim.ap.target.pos == pytest.approx((4.0, 3.0, -6.0))
    assert near(sim.run(10.0)[-1].position, (4.0, 3.0, -6.0), 0.03)
    sim = Sim(pos=(3.0, 2.0, -5.0), yaw=math.pi / 2, timeout=30.0)
    sim.send(local(POSITION, frame=BODY_OFFSET_NED, pos=(2.0, 0.0, 0.0), yaw=0.3))   # 2 m ahead, turn 0.3 rad
    states = sim.run(10.0)
    assert near(states[-1].position, (3.0, 4.0, -5.0), 0.03), states[-1].position
    assert abs(yaw_of(states[-1].quat) - (math.pi / 2 + 0.3)) < 0.01


@pytest.mark.parametrize("frame", [GLOBAL_RELATIVE_ALT_INT, GLOBAL_INT])
def test_a_global_target_lands_where_resolve_says(frame):
    lat, lon = geo.HOME_LAT_E7 + 450, geo.HOME_LON_E7 - 300       # ≈ 5 m north, 2.7 m west of home
    alt = 6.0 if frame == GLOBAL_RELATIVE_ALT_INT else geo.HOME_ALT + 6.0
    msg = global_int(POSITION | IGN_YAW, frame, lat, lon, alt)
    sim = Sim()
    want = resolve(PositionTarget.from_msg(msg), (0.0, 0.0, -5.0), 0.0, ORIGIN, geo.HOME_ALT).pos
    assert want[2] == pytest.approx(-6.0)
    # The plant's own lat/lon (SIM_STATE, plant/geo.py) puts the point within a millimetre of it.
    assert near(geo.lla_to_ned(lat * 1e-7, lon * 1e-7, geo.HOME_ALT + 6.0), want, 1e-3)
    states = sim.run(10.0, msg)
    assert sim.ap.target.pos == pytest.approx(want)
    assert near(states[-1].position, want, 0.03), (states[-1].position, want)


def test_yaw_and_yaw_rate_targets_turn_the_vehicle_where_it_holds():
    sim = Sim()
    states = sim.run(4.0, local(POSITION, pos=(0.0, 0.0, -5.0), yaw=1.2))
    assert abs(yaw_of(states[-1].quat) - 1.2) < 0.01
    turn = sim.run(3.0, local((POSITION | IGN_YAW) & ~IGN_RATE, pos=(0.0, 0.0, -5.0), yaw_rate=0.5))
    a, b = yaw_of(turn[249].quat), yaw_of(turn[-1].quat)          # after 1 s (its start) to the end
    assert wrap_pi(b - a) / (2.0 - 1.0 / 250) == pytest.approx(0.5, abs=0.01)
    assert all(near(s.position, (0.0, 0.0, -5.0), 0.03) for s in turn)
    # Yaw and yaw rate both ignored afterwards: the yaw stays where the turn had it.
    held = sim.run(2.0, local(POSITION | IGN_YAW, pos=(0.0, 0.0, -5.0)))
    assert abs(wrap_pi(yaw_of(held[-1].quat) - yaw_of(held[0].quat))) < 0.02


def test_the_velocity_and_tilt_limits_hold():
    sim = Sim()
    states = sim.run(12.0, local(POSITION, pos=(100.0, 0.0, -5.0)), hz=250)
    sp = []
    for s in states:
        sp.append(math.hypot(s.vx, s.vy))
    assert max(sp) > 0.97 * MPC_XY_VEL_MAX                         # it got to the limit ...
    assert max(sp) < 1.05 * MPC_XY_VEL_MAX                         # ... and not beyond (PI overshoot only)
    assert max(tilt(s) for s in states) < 47.0                     # MPC_TILTMAX_AIR 45°, the attitude loop's lag
    # The setpoint itself never beyond the limit: a far target, seen through the controller's own output.
    assert math.hypot(*sim.ap.pc_output.vel_sp[:2]) <= MPC_XY_VEL_MAX + 1e-9
    # Vertically the setpoint is clamped; the speed overshoots it by the vertical PI's ~8 % (P 4, I 2 /s²).
    up = Sim()
    climb = up.run(6.0, local(POSITION, pos=(0.0, 0.0, -40.0)))
    assert up.ap.pc_output.vel_sp[2] == -3.0                                               # MPC_Z_VEL_MAX_UP 3
    assert -3.0 * 1.1 < min(s.vz for s in climb) < -2.9 and abs(climb[-1].vz + 3.0) < 0.05
    down = Sim(pos=(0.0, 0.0, -30.0))
    dive = down.run(6.0, local(POSITION, pos=(0.0, 0.0, -5.0)))
    assert down.ap.pc_output.vel_sp[2] == 1.5                                              # MPC_Z_VEL_MAX_DN 1.5
    assert 1.45 < max(s.vz for s in dive) < 1.5 * 1.1 and abs(dive[-1].vz - 1.5) < 0.05
    shove = Sim().run(1.5, local(ACCEL, acc=(40.0, 0.0, 0.0)))                            # 40 m/s²: beyond any tilt
    assert max(tilt(s) for s in shove) < 47.0 and tilt(shove[-1]) > 44.0


@pytest.mark.parametrize("msg, reason", [
    (local(POSITION, pos=(math.nan, 0.0, -5.0)), "x=nan is not finite"),
    (local(VELOCITY, vel=(0.0, math.inf, 0.0)), "vy=inf is not finite"),
    (local(POSITION, pos=(20_000.0, 0.0, -5.0)), "x=20000 m is beyond 10000 m"),
    (local(VELOCITY, vel=(150.0, 0.0, 0.0)), "velocity x=150 is beyond 100"),
    (local(POSITION, frame=11), "coordinate_frame 11 is not supported"),
    (local(POSITION, frame=GLOBAL_INT, pos=(1.0, 2.0, 3.0)), "coordinate_frame 5 in SET_POSITION_TARGET_LOCAL_NED"),
    (global_int(POSITION, LOCAL_NED, geo.HOME_LAT_E7, geo.HOME_LON_E7, 5.0), "in SET_POSITION_TARGET_GLOBAL_INT"),
    (local(VELOCITY & ~IGN_ACC | FORCE, acc=(1.0, 0.0, 0.0)), "FORCE_SET"),
    (local(POSITION | 4096), "unknown bits"),
    (local(IGN_POS | IGN_ACC | IGN_RATE | 16, frame=BODY_NED, vel=(1.0, 0.0, 0.0)), "vx, vy both given or both"),
    (global_int(POSITION, GLOBAL_INT, geo.HOME_LAT_E7 + 10_000_000, geo.HOME_LON_E7, 600.0), "beyond 10000 m"),
    (local(IGN_POS | IGN_VEL | IGN_ACC | IGN_YAW | IGN_RATE), "ignores everything"),
])
def test_bad_targets_are_refused_with_the_reason_and_never_flown(msg, reason):
    sim = Sim()
    sim.send(local(POSITION, pos=(1.0, 0.0, -5.0)))
    before = sim.ap.target
    assert sim.send(msg) is None
    assert sim.ap.position_target_problem(PositionTarget.from_msg(msg)) is not None
    assert sim.node.counters.rejected_setpoints == 1 and sim.ap.target is before
    assert f"rejected setpoint: {msg.get_type()} " in sim.text and reason in sim.text, sim.text


# -- PX4: offboard entry and loss ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["position", "velocity", "body velocity", "acceleration", "stop", "attitude"])
def test_px4_offboard_starts_on_one_setpoint_of_any_kind(kind):
    """MAVSDK's canonical start: armed on the ground, ONE setpoint, OFFBOARD at once."""
    sim = Sim(pos=(0.0, 0.0, 0.0))
    ap = sim.ap
    assert ap.arm(True, False, True)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert ap.set_mode(OFFBOARD, sim.v.t)[0] == mavlink.MAV_RESULT_TEMPORARILY_REJECTED   # nothing yet
    sim.run(1.0)
    msg = {"position": local(POSITION, pos=(0.0, 0.0, -2.0)), "velocity": local(VELOCITY, vel=(0.0, 0.0, -1.0)),
           "body velocity": local(BODY_VEL, frame=BODY_NED, vel=(0.0, 0.0, -1.0)),
           "acceleration": local(ACCEL, acc=(0.0, 0.0, -1.0)), "stop": wire(stop_target(0, 1, 1)),
           "attitude": wire(AttitudeTarget(0, 7, euler_to_quat(0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                           HOVER * 1.2).to_msg())}[kind]
    sim.send(msg)
    assert ap.set_mode(OFFBOARD, sim.v.t + 0.001) == (mavlink.MAV_RESULT_ACCEPTED, None)
    sim.run(0.4, msg)
    if kind != "stop":                                             # the stop target stays on the ground, braked
        assert sim.v.state.z < -0.02 and sim.v.state.vz < 0.0, kind        # the others took off at once
    assert sim.ap.failsafe is None and not sim.ap.timed_out


def test_px4_offboard_is_refused_after_an_old_target_and_its_loss_is_the_failsafe_cleared_by_the_next():
    sim = Sim(pos=(0.0, 0.0, 0.0))
    ap = sim.ap
    ap.arm(True, False, True)
    sim.send(local(POSITION, pos=(0.0, 0.0, -2.0)))
    sim.run(0.6)                                                   # COM_OF_LOSS_T 0.5 s: too old now
    assert ap.set_mode(OFFBOARD, sim.v.t)[0] == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    sim.run(3.0, local(POSITION, pos=(0.0, 0.0, -2.0)))
    assert ap.set_mode(OFFBOARD, sim.v.t)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert near(sim.run(6.0, local(POSITION, pos=(0.0, 0.0, -2.0)))[-1].position, (0.0, 0.0, -2.0), 0.03)
    sim.run(1.0)                                                   # silence
    assert "Failsafe activated: setpoint timeout (0.5 s, COM_OF_LOSS_T): Position mode" in sim.text
    assert ap.heartbeat_mode == 3 << 16 and ap._law == "brake"
    sim.run(0.1, local(VELOCITY, vel=(1.0, 0.0, 0.0)))
    assert "setpoints resumed: following a velocity target (OFFBOARD again, Position mode failsafe cleared)" in sim.text
    assert ap.heartbeat_mode == OFFBOARD and ap._law == "position"


def test_setpoint_kinds_replace_each_other_and_the_stop_target_still_brakes():
    sim = Sim()
    sim.run(1.0, local(VELOCITY, vel=(1.5, 0.0, 0.0)))
    sim.run(1.0, wire(stop_target(0, 1, 1)))
    assert sim.ap._law == "brake" and sim.ap.target is None and sim.ap.stopping
    sim.run(2.0, wire(stop_target(0, 1, 1)))
    assert math.hypot(sim.v.state.vx, sim.v.state.vy) < 0.05
    sim.send(wire(AttitudeTarget.rates_thrust(0.0, 0.0, 0.0, HOVER).to_msg()))
    assert sim.ap._law == "rates" and not sim.ap.stopping
    sim.send(local(POSITION, pos=(0.0, 0.0, -5.0)))
    assert sim.ap._law == "position" and sim.ap.setpoint is None
    assert math.isnan(sim.v.last_command()[0])                       # the truth log's command columns: nan


# -- ArduCopter GUIDED -----------------------------------------------------------------------------------------------

def test_ardupilot_position_targets_persist_and_velocity_targets_stop_at_guid_timeout():
    sim = Sim(dialect="ardupilot")                                 # airborne: armed, GUIDED, flying
    sim.send(local(POSITION, pos=(2.0, 1.0, -6.0)))                # once
    states = sim.run(8.0)                                          # GUID_TIMEOUT 3 s: a position target has none
    assert near(states[-1].position, (2.0, 1.0, -6.0), 0.03) and sim.ap._law == "position"
    assert "GUID_TIMEOUT" not in sim.text
    sim.send(local(VELOCITY, vel=(1.0, 0.0, 0.0), yaw=0.0))        # once
    moving = sim.run(2.9)
    assert abs(moving[-1].vx - 1.0) < 0.1                         # (the PI's overshoot, still decaying)
    stopped = sim.run(4.0)
    assert "GUID_TIMEOUT (3 s) on a velocity target: braking to a stop" in sim.text
    assert sim.ap._law == "brake" and math.hypot(stopped[-1].vx, stopped[-1].vy) < 0.05
    assert sim.ap.offboard and sim.ap.armed
    # Position + velocity: the velocity goes at the timeout, the position stays (flown on to, for good).
    sim.send(local(MAVROS_PVY, pos=(10.0, 1.0, -6.0), vel=(2.0, 0.0, 0.0)))
    sim.run(3.1)
    assert "velocity zeroed, flying on to its position" in sim.text
    assert near(sim.run(12.0)[-1].position, (10.0, 1.0, -6.0), 0.03) and sim.ap._law == "position"
    # ArduCopter says nothing on GUID_TIMEOUT: the plant's log only (a Quiet message, "not sent").
    assert all("not sent" in line for line in sim.text.splitlines() if "GUID_TIMEOUT" in line)


def test_ardupilot_takes_targets_only_flying_and_a_bad_one_is_a_position_hold():
    sim = Sim(dialect="ardupilot", pos=(0.0, 0.0, 0.0))
    ap = sim.ap
    ap.arm(True, False, True)
    ap.set_mode(GUIDED, 0.0)
    sim.send(local(POSITION, pos=(0.0, 0.0, -3.0)))
    assert "ignored setpoint: not flying" in sim.text and ap.target is None
    assert sim.node.counters.ignored_setpoints == 1
    flying = Sim(dialect="ardupilot", pos=(0.0, 0.0, -4.0))
    flying.run(1.0, local(VELOCITY, vel=(1.0, 0.0, 0.0)))
    flying.send(local(VELOCITY, vel=(1.0, math.nan, 0.0)))
    assert "vy=nan is not finite; GUIDED holds position" in flying.text
    assert flying.ap._law == "poshold" and flying.ap.target is None


def test_the_compiled_physics_flies_position_targets_as_the_python_step(monkeypatch):
    from plant import native_physics
    if native_physics._native is None:
        pytest.skip(f"the compiled physics is not built: {native_physics.WHY_NOT}")

    def fly():
        sim = Sim(yaw=0.3)
        states = sim.run(3.0, local(MAVROS_PVY, pos=(3.0, -1.0, -6.0), vel=(0.5, 0.0, 0.0), yaw=1.0))
        states += sim.run(1.0, local(BODY_VEL, frame=BODY_NED, vel=(1.0, 0.5, 0.0), yaw_rate=0.4))
        return [tuple(s) for s in states], sim.v.native_steps

    monkeypatch.setenv("QS_PLANT_CORE", "python")
    ref, n_ref = fly()
    monkeypatch.setenv("QS_PLANT_CORE", "auto")
    nat, n_nat = fly()
    assert n_ref == 0 and n_nat > 0.95 * 4000                     # the attitude step compiled, the outer loop not
    assert nat == ref                                              # bit for bit


# -- over loopback UDP -----------------------------------------------------------------------------------------------

def truth_rows(path):
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    return [dict(zip(head, map(float, line.split(",")))) for line in lines[1:]]


def row_yaw(r):
    return yaw_of((r["qw"], r["qx"], r["qy"], r["qz"]))


def test_a_mavros_style_position_velocity_yaw_stream_flies_the_plant_there(tmp_path):
    """MAVROS setpoint_raw/local (position + velocity + yaw, acceleration and yaw rate ignored) from a plain pymavlink
    client: the usual OFFBOARD recipe (stream first, arm, switch), a take-off to 4 m, then a 1 m/s ramp with its
    velocity feed-forward to 4 m north; the truth log shows the vehicle there."""
    from test_plant_mavlink import Client, apm, start_plant
    from test_plant_dialects import sim_ms
    client = Client()
    truth = tmp_path / "truth.csv"
    speed = 4.0
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--rate-hz", "50", "--speed",
                        str(speed), "--setpoint-timeout", "1", "--truth-log", str(truth), "--duration", "60")
    ramp = {"t0": None}

    def target():
        t = (sim_ms(client) or 0) / 1000.0
        if ramp["t0"] is None:
            x, vx = 0.0, 0.0
        else:
            x = min(4.0, t - ramp["t0"])
            vx = 1.0 if x < 4.0 else 0.0
        client.conn.mav.set_position_target_local_ned_send(0, 1, 1, apm.MAV_FRAME_LOCAL_NED, MAVROS_PVY,
                                                           x, 0.0, -4.0, vx, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0)

    def stream(sim_seconds):
        end = time.monotonic() + sim_seconds / speed
        while time.monotonic() < end:
            target()
            client.poll(0.025)                                     # 40 Hz wall, 10 Hz sim

    try:
        assert client.heartbeat() is not None, plant.stderr()
        stream(0.4)
        assert client.command(400, 1, pump=target) == apm.MAV_RESULT_ACCEPTED
        assert client.command(176, 1 | 128, 6, pump=target) == apm.MAV_RESULT_ACCEPTED     # OFFBOARD
        stream(5.0)
        ramp["t0"] = sim_ms(client) / 1000.0
        stream(10.0)
        assert plant.stop(check=True) == 0
    finally:
        plant.kill()
        client.close()
    rows = truth_rows(truth)
    t0 = ramp["t0"]
    lifted = [r for r in rows if t0 - 0.5 <= r["t"] <= t0]
    assert lifted and all(abs(r["z"] + 4.0) < 0.1 and abs(r["x"]) < 0.05 for r in lifted)
    # On the ramp it follows close behind the moving point (PX4's cascade: the velocity loop's lag at the start of
    # the ramp is made up by the position P, a ~35 % speed overshoot for a moment; the stream's own lag included).
    on_ramp = [r for r in rows if t0 + 1.0 <= r["t"] <= t0 + 3.8]
    bad = [(r["t"] - t0, r["x"], r["vx"]) for r in on_ramp
           if not (abs(r["x"] - (r["t"] - t0)) < 0.5 and 0.8 < r["vx"] < 1.45)]
    assert len(on_ramp) > 100 and not bad, bad[:5]
    end = rows[-1]
    assert abs(end["x"] - 4.0) < 0.05 and abs(end["y"]) < 0.05 and abs(end["z"] + 4.0) < 0.05, end
    assert abs(row_yaw(end) - 0.5) < 0.02
    assert "rejected setpoints 0," in plant.stderr() and "rejected setpoint:" not in plant.stderr()


MAVSDK_CASES = ["velocity_ned", "position_ned", "velocity_body", "attitude"]


# In the slow forms: the default suite flies MAVSDK's canonical start straight to the plant for every kind in
# tests/test_setpoint_kinds_mavsdk.py (each must enter OFFBOARD and leave the box); this one checks the motion itself.
@pytest.mark.slow
@pytest.mark.parametrize("kind", MAVSDK_CASES)
def test_mavsdk_offboard_starts_at_once_on_one_setpoint_and_flies_it(tmp_path, kind):
    """MAVSDK's canonical offboard sequence straight to the plant (PX4 dialect, on the ground): arm, ONE setpoint,
    offboard.start() at once — it must succeed (PX4 takes any recent setpoint), and the truth log shows the motion."""
    pytest.importorskip("mavsdk.asyncio", reason="mavsdk (4.x) not installed")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins import action, offboard
    from procs import Proc, free_udp_port

    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    speed, fly_wall = 2.0, 2.5
    plant = Proc(tmp_path, "plant", [sys.executable, "-m", "plant", "--connect", f"udpout:127.0.0.1:{port}",
                                     "--speed", str(speed), "--setpoint-timeout", "1", "--noise", "none",
                                     "--duration", "60", "--truth-log", str(truth)])
    setpoint = {
        "velocity_ned": lambda off: off.set_velocity_ned(offboard.VelocityNedYaw(1.0, 0.0, -1.0, 0.0)),
        "position_ned": lambda off: off.set_position_ned(offboard.PositionNedYaw(2.0, 1.0, -3.0, 90.0)),
        "velocity_body": lambda off: off.set_velocity_body(offboard.VelocityBodyYawspeed(1.0, 0.0, -0.5, 30.0)),
        "attitude": lambda off: off.set_attitude(offboard.Attitude(0.0, 0.0, 30.0, 0.16)),
    }[kind]

    async def fly():
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10)
        assert system is not None
        act, off = action.ActionAsync(system), offboard.OffboardAsync(system)
        await act.arm()
        await setpoint(off)
        await off.start()                           # at once: raises OffboardError if the plant refuses
        await asyncio.sleep(fly_wall)
        return await off.is_active()

    try:
        assert asyncio.run(asyncio.wait_for(fly(), 30))
        assert plant.stop(check=True) == 0
    finally:
        plant.kill()
    assert "offboard refused" not in plant.stderr() and "rejected setpoints 0," in plant.stderr()
    rows = truth_rows(truth)
    end = rows[-1]
    flown = [r for r in rows if r["z"] < 0.0]
    assert flown and end["t"] - flown[0]["t"] > 0.8 * fly_wall * speed   # took off at once, flew all along
    last = [r for r in rows if r["t"] >= end["t"] - 1.0]
    if kind == "velocity_ned":
        assert all(abs(r["vx"] - 1.0) < 0.1 and abs(r["vy"]) < 0.02 and abs(r["vz"] + 1.0) < 0.05 for r in last)
        assert abs(row_yaw(end)) < 0.02
    elif kind == "position_ned":
        assert abs(end["x"] - 2.0) < 0.1 and abs(end["y"] - 1.0) < 0.1 and abs(end["z"] + 3.0) < 0.1, end
        assert abs(row_yaw(end) - math.pi / 2) < 0.03
    elif kind == "velocity_body":
        # Forward at 1 m/s while turning at 30°/s: the velocity turns with the heading (behind it by the velocity
        # loop's lag, ~0.55 s × 30°/s).
        a, b = last[0], last[-1]
        rate = wrap_pi(row_yaw(b) - row_yaw(a)) / (b["t"] - a["t"])
        assert rate == pytest.approx(math.radians(30.0), abs=0.03)
        for r in last:
            assert abs(math.hypot(r["vx"], r["vy"]) - 1.0) < 0.15 and abs(r["vz"] + 0.5) < 0.05
            assert -math.radians(25.0) < wrap_pi(math.atan2(r["vy"], r["vx"]) - row_yaw(r)) < 0.0
    else:
        assert end["z"] < -0.5 and abs(row_yaw(end) - math.radians(30.0)) < 0.02
