"""Setpoint kinds (issue 15) in the sans-I/O core: attitude quaternions and position/velocity/acceleration targets
become the nominal of one safe SET_ATTITUDE_TARGET (thrust + body rates); the target itself never reaches the
vehicle; a target that cannot be flown is refused with its reason.  Expected values come from the definitions
(the attitude P loop, the nominal cascade on the resolved reference, the frames' geometry), computed here."""
from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.law.nominal import nominal_command
from companion.law.state import Model
from mavlink_msgs.attitude import attitude_error_rates, euler_to_quat
from mavlink_msgs.dialect import mavlink as M
from mavlink_msgs.dialect import new_encoder
from mavlink_msgs.position_target import (BODY_NED, GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT, LOCAL_NED, LOCAL_OFFSET_NED,
                                          GlobalOrigin, PositionTarget, global_to_local, resolve)
from test_trust_policy import PROFILE, core_with_vehicle, forwarded, parsed, send

VEL_ONLY = 0b110111000111        # velocity valid; position, acceleration, yaw, yaw rate ignored
POS_ONLY = 0b110111111000
POS_VEL_YAW = 0b100111000000     # MAVROS setpoint_raw: position + velocity + yaw
ALL_IGNORED = 0b110111111111


def safe_out(out):
    """The SET_ATTITUDE_TARGETs the core sends the vehicle (its own, not forwarded bytes)."""
    return [o.msg for o in out if o.to == "vehicle" and o.msg is not None and o.msg.get_type() == "SET_ATTITUDE_TARGET"]


def local_target(mask, frame=LOCAL_NED, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.0,
                 yaw_rate=0.0, tms=1012):
    return M.MAVLink_set_position_target_local_ned_message(tms, 1, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate)


def test_a_velocity_target_becomes_a_safe_rate_command_from_the_cascade():
    core = core_with_vehicle()
    out = send(core, local_target(VEL_ONLY, vel=(1.0, -0.5, 0.0)))
    assert not forwarded(out)                      # the target's bytes never reach the vehicle
    sats = safe_out(out)
    assert len(sats) == 1 and sats[0].type_mask == 128
    assert core.counters.targets == 1 and core.counters.refused_setpoint == 0
    # The nominal the filter saw: the cascade with r_d = r (no position term), v_d = the target, yaw held.
    rec = core.last_record
    s = core.filter.state
    want = nominal_command(s, s.pos, (1.0, -0.5, 0.0), (0.0, 0.0, 0.0), 0.0, PROFILE.control,
                           Model.from_profile(PROFILE), PROFILE.actuator.thrust_max)
    assert rec.nominal[0] == pytest.approx(want.F, rel=1e-12)
    # It asks to accelerate toward +x, −y: the cascade tilts nose down (q < 0 pitches toward +x in FRD)
    assert want.q < 0 and want.p < 0


def test_the_nominal_is_remade_from_each_estimate():
    """A held target is a reference: the next tick's nominal comes from the new state, not the first one's."""
    core = core_with_vehicle()
    send(core, local_target(POS_ONLY, pos=(2.0, 0.0, -3.0)))
    first = core.last_record.nominal
    veh = new_encoder(1, 1)
    for msg in (M.MAVLink_local_position_ned_message(1016, 1.5, 0.0, -3.0, 0.8, 0.0, 0.0),
                M.MAVLink_attitude_message(1016, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)):
        m, raw = parsed(msg, veh)
        core.from_vehicle(m, raw, 0.02)
    core.decide(0.02)
    second = core.last_record.nominal
    assert second != first
    # Closer and already moving toward it: less pitch torque asked than at rest 2 m away.
    assert abs(second[2]) < abs(first[2])


@pytest.mark.parametrize("frame, pos, vel, yaw_now, want_pos, want_vel", [
    (LOCAL_OFFSET_NED, (1.0, 2.0, -1.0), None, 0.0, (1.0, 2.0, -4.0), None),
    (BODY_NED, None, (1.0, 0.0, 0.0), math.pi / 2, None, (0.0, 1.0, 0.0)),
    (BODY_NED, (2.0, 0.0, 0.0), None, math.pi, (-2.0, 0.0, -3.0), None),
])
def test_frames_resolve_to_local_ned(frame, pos, vel, yaw_now, want_pos, want_vel):
    mask = (0 if pos else 0b111) | (0 if vel else 0b111000) | 0b110111000000
    msg = local_target(mask, frame, pos or (0.0, 0.0, 0.0), vel or (0.0, 0.0, 0.0))
    ref = resolve(PositionTarget.from_msg(parsed(msg, new_encoder(245, 190))[0]), (0.0, 0.0, -3.0), yaw_now)
    if want_pos:
        assert ref.pos == pytest.approx(want_pos, abs=1e-6)
    if want_vel:
        assert ref.vel == pytest.approx(want_vel, abs=1e-6)


def test_a_global_target_is_placed_from_the_vehicles_origin():
    origin = GlobalOrigin(473977420, 85455940, 488.0)
    # 0.001 deg north is 111.32 m on the WGS-84 sphere used; 10 m above home (home = origin here).
    n, e, d = global_to_local(473977420 + 10000, 85455940, 10.0, origin, relative_alt=True)
    assert n == pytest.approx(math.radians(0.001) * 6378137.0, rel=1e-12) and abs(e) < 1e-9 and d == pytest.approx(-10.0)
    msg = M.MAVLink_set_position_target_global_int_message(1012, 1, 1, GLOBAL_RELATIVE_ALT_INT, POS_ONLY,
                                                           473977420 + 90, 85455940, 3.0, 0, 0, 0, 0, 0, 0, 0, 0)
    core = core_with_vehicle()
    out = send(core, msg)
    assert not safe_out(out) and core.counters.refused_setpoint == 1   # no origin known yet: refused, said why
    assert any("origin" in o.msg.text for o in out if o.msg is not None and o.msg.get_type() == "STATUSTEXT")
    veh = new_encoder(1, 1)
    m, raw = parsed(M.MAVLink_gps_global_origin_message(473977420, 85455940, 488000, 0), veh)
    core.from_vehicle(m, raw, 0.05)
    out = send(core, msg)
    assert len(safe_out(out)) == 1 and core.counters.targets == 1
    ref = core.filter._nominal.ref
    assert ref.pos[0] == pytest.approx(math.radians(90e-7) * 6378137.0, rel=1e-9) and ref.pos[2] == pytest.approx(-3.0)


@pytest.mark.parametrize("msg, why", [
    (local_target(VEL_ONLY, vel=(math.nan, 0.0, 0.0)), "not finite"),
    (local_target(VEL_ONLY, vel=(500.0, 0.0, 0.0)), "beyond"),
    (local_target(POS_ONLY, pos=(1e6, 0.0, -3.0)), "beyond"),
    (local_target(ALL_IGNORED), "nothing to fly"),
    (local_target(VEL_ONLY | 512), "FORCE_SET"),
    (local_target(VEL_ONLY, frame=3), "coordinate_frame"),
    (local_target(VEL_ONLY, frame=GLOBAL_INT), "coordinate_frame 5 in"),
    (local_target(VEL_ONLY | 16, frame=BODY_NED, vel=(1.0, 0.0, 0.0)), "both given or both ignored"),
    (M.MAVLink_set_position_target_global_int_message(0, 1, 1, 11, POS_ONLY, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
     "coordinate_frame"),
    (M.MAVLink_set_attitude_target_message(1012, 1, 1, 64, list(euler_to_quat(0.1, 0, 0)), 0, 0, 0, 0.5), "thrust"),
    (M.MAVLink_set_attitude_target_message(1012, 1, 1, 7, [0.5, 0.5, 0.5, 0.6], 0, 0, 0, 0.5), "norm"),
])
def test_a_target_that_cannot_be_flown_is_refused_with_its_reason(msg, why):
    core = core_with_vehicle()
    before = core.filter._nominal
    out = send(core, msg)
    assert not forwarded(out) and not safe_out(out)
    assert core.counters.refused_setpoint == 1
    texts = [o.msg.text for o in out if o.msg is not None and o.msg.get_type() == "STATUSTEXT"]
    assert any(why in t for t in texts), texts
    assert core.filter._nominal is before          # the old nominal stays


def test_a_target_for_another_system_is_refused():
    core = core_with_vehicle()
    msg = M.MAVLink_set_position_target_local_ned_message(1012, 7, 1, LOCAL_NED, VEL_ONLY, 0, 0, 0, 1, 0, 0, 0, 0, 0,
                                                          0, 0)
    out = send(core, msg)
    assert not safe_out(out) and core.counters.wrong_target == 1


def test_an_attitude_quaternion_goes_through_the_vehicles_attitude_loop():
    core = core_with_vehicle()
    msg = M.MAVLink_set_attitude_target_message(1012, 1, 1, 7, list(euler_to_quat(0.2, -0.1, 0.3)), 0, 0, 0, 0.4)
    q_t = tuple(parsed(msg, new_encoder(245, 190))[0].q)    # as it arrives: float32 on the wire
    out = send(core, msg)
    sats = safe_out(out)
    assert len(sats) == 1 and sats[0].type_mask == 128 and core.counters.refused_setpoint == 0
    s = core.filter.state
    from mavlink_msgs.attitude import rotmat_to_quat
    want = attitude_error_rates(rotmat_to_quat(s.R), q_t, PROFILE.attitude_gain)
    nom = core.filter._nominal.command(s)
    assert (nom.p, nom.q, nom.r) == pytest.approx(want, rel=1e-12)
    # With body rates valid they are feed-forward on top.
    send(core, M.MAVLink_set_attitude_target_message(1016, 1, 1, 0, list(q_t), 0.1, 0.0, -0.2, 0.4))
    nom2 = core.filter._nominal.command(s)
    ff = (M.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0.1, 0.0, -0.2, 0.4), )
    ff = tuple(getattr(parsed(ff[0], new_encoder(245, 190))[0], k) for k in ("body_roll_rate", "body_pitch_rate",
                                                                          "body_yaw_rate"))
    assert (nom2.p, nom2.q, nom2.r) == pytest.approx((want[0] + ff[0], want[1] + ff[1], want[2] + ff[2]), rel=1e-12)


def test_partial_rates_are_zero_on_the_ignored_axes_for_px4():
    core = core_with_vehicle()
    out = send(core, M.MAVLink_set_attitude_target_message(1012, 1, 1, 128 | 4, [0, 0, 0, 0], 0.3, -0.2, 9.0, 0.4))
    assert len(safe_out(out)) == 1
    nom = core.filter._nominal
    assert (nom.p, nom.q, nom.r) == (pytest.approx(0.3), pytest.approx(-0.2), 0.0)


@pytest.mark.parametrize("kind", ["attitude", "velocity", "position", "body-velocity"])
def test_every_kind_leaving_the_set_is_held_inside_in_closed_loop(kind):
    """fly's nominal cascade as each setpoint kind (the paper's lateral-position flight: a 3 m reference against a
    ±2 m box), through the companion's core to the plant (netsim: the processes' code in virtual time, every
    message as MAVLink bytes): on the plant's truth the box holds, and the vehicle did fly out to its edge."""
    from companion.tools import netsim
    from mavlink_msgs.scenario import load_scenario
    r = netsim.fly(load_scenario("lateral-position"), setpoint=kind, timeout=8.0)
    assert r.figures and all(f.excess <= 0.005 for f in r.figures), [(f.kind, f.excess) for f in r.figures]
    xs = r.truth["x"]
    assert max(abs(x) for x in xs) > 1.8, max(abs(x) for x in xs)   # pushed against the limit (2 m)
    assert r.safe_sent > 1500


def test_the_cli_offers_the_pilots_setpoint_kinds():
    from companion.cli import SETPOINT_CHOICES
    from companion.tools.pilot import SETPOINT_KINDS
    assert SETPOINT_CHOICES == SETPOINT_KINDS


@pytest.fixture(scope="module")
def raw_position_stream(tmp_path_factory):
    """``fly --setpoint position``: a pymavlink client streaming SET_POSITION_TARGET_LOCAL_NED (position, velocity,
    acceleration and yaw, as MAVROS setpoint_raw sends them) each telemetry tick; the paper's lateral-position
    reference (3 m against ±2 m), 10 s of it, noisy, lockstep; through the companion and straight to the plant."""
    from companion.tools import demo, report
    out = tmp_path_factory.mktemp("position-stream")
    guarded = demo.fly_experiment("lateral-position", out / "guarded", noise=True, duration=10.0, setpoint="position")
    bare = demo.fly_experiment("lateral-position", out / "bare", noise=True, duration=6.0, companion=False,
                               setpoint="position")
    return report.summarize_run(guarded), report.summarize_run(bare)


def test_a_raw_position_target_stream_is_made_safe(raw_position_stream):
    s, _ = raw_position_stream
    assert s["source"] == "truth"
    lat = next(b for b in s["barriers"] if b["kind"] == "lateral_position")
    assert lat["rows_after_entry"] > 1000
    for b in s["barriers"]:
        assert b["excess"] <= (0.0 if b["kind"] == "tilt" else 0.005), (b["kind"], b["excess"])
    assert s["infeasible_steps"] == 0


def test_the_same_position_stream_straight_to_the_plant_leaves(raw_position_stream):
    _, bare = raw_position_stream
    lat = next(b for b in bare["barriers"] if b["kind"] == "lateral_position")
    assert lat["excess"] > 0.3, lat["excess"]


@pytest.mark.parametrize("autopilot, custom_mode, persists", [(M.MAV_AUTOPILOT_ARDUPILOTMEGA, 4, True),
                                                                (M.MAV_AUTOPILOT_PX4, 6 << 16, False)])
def test_a_position_target_sent_once_persists_only_for_ardupilot(autopilot, custom_mode, persists):
    """ArduCopter flies a position-only GUIDED target to the end (DroneKit's simple_goto sends one): the companion
    keeps flying it after the commander falls silent.  PX4 needs the stream: after the commander timeout, the
    braking hold."""
    core = core_with_vehicle(autopilot=autopilot, custom_mode=custom_mode)   # its ticks: ms 1000 + 4k at 0.004k s
    veh = new_encoder(1, 1)
    if autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA:           # GUID_OPTIONS bit 3 confirmed: thrust is thrust
        m, raw = parsed(M.MAVLink_param_value_message(b"GUID_OPTIONS", 8.0, M.MAV_PARAM_TYPE_INT32, 1, 0), veh)
        core.from_vehicle(m, raw, 0.009)
    m, raw = parsed(local_target(POS_ONLY, pos=(1.0, 0.0, -3.0)), new_encoder(245, 190))
    assert len(safe_out(core.from_ground(m, raw, 0.01, "commander"))) == 1
    for k in range(3, 300):                                   # 1.2 s of telemetry on time, the commander silent
        ms, wall = 1000 + 4 * k, 0.004 * k
        for msg in (M.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -3.0, 0.0, 0.0, 0.0),
                    M.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)):
            m, raw = parsed(msg, veh)
            core.from_vehicle(m, raw, wall)
        core.decide(wall)
    assert (core.hold is None) == persists, core.hold
    assert core.hold in (None, "commander")
    if persists:   # still flying toward x = 1 m: the nominal pitches nose down (torque about y negative)
        assert core.last_record.nominal[2] < 0.0


def ardupilot_core_with_origin():
    core = core_with_vehicle(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode=4)
    veh = new_encoder(1, 1)
    for msg in (M.MAVLink_param_value_message(b"GUID_OPTIONS", 8.0, M.MAV_PARAM_TYPE_INT32, 1, 0),
                M.MAVLink_gps_global_origin_message(473977420, 85455940, 488000, 0)):
        m, raw = parsed(msg, veh)
        core.from_vehicle(m, raw, 0.009)
    return core


@pytest.mark.parametrize("role", ["commander", "gcs"])
def test_an_ardupilot_guided_goto_is_flown_through_the_filter_not_forwarded(role):
    """MAVProxy's ``guided`` / a GCS's "fly here" to ArduCopter is MISSION_ITEM_INT current = 2: forwarded, the vehicle
    would fly it outside the filter.  The companion flies it as a held position target and acks it as ArduCopter."""
    core = ardupilot_core_with_origin()
    goto = M.MAVLink_mission_item_int_message(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 2, 1, 0, 0, 0, 0,
                                              473977420 + 90, 85455940, 3.0, 0)
    m, raw = parsed(goto, new_encoder(245, 190) if role == "commander" else new_encoder(255, 190))
    out = core.from_ground(m, raw, 0.01, role)
    assert not forwarded(out) and len(safe_out(out)) == 1
    acks = [o.msg.type for o in out if o.msg is not None and o.msg.get_type() == "MISSION_ACK"]
    assert acks == [M.MAV_MISSION_ACCEPTED]
    nom = core.filter._nominal
    assert nom.persist and nom.ref.pos == pytest.approx((math.radians(90e-7) * 6378137.0, 0.0, -3.0), abs=1e-6)


def test_a_guided_goto_before_the_origin_is_denied_and_other_mission_items_keep_their_verdict():
    core = core_with_vehicle(autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode=4)
    goto = M.MAVLink_mission_item_int_message(1, 1, 0, 6, 16, 2, 1, 0, 0, 0, 0, 473977420, 85455940, 3.0, 0)
    out = send(core, goto)
    assert not forwarded(out) and not safe_out(out)
    assert [o.msg.type for o in out if o.msg is not None and o.msg.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_DENIED]
    item = M.MAVLink_mission_item_int_message(1, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, 473977420, 85455940, 3.0, 0)
    assert not forwarded(send(core, item))                            # a mission item from the commander: refused
    assert forwarded(send(core, item, role="gcs", src=(255, 190)))    # the operator's mission: as before


def test_arduPilots_float_frame_numbers_mean_the_int_frames_in_a_global_target():
    msg = M.MAVLink_set_position_target_global_int_message(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, POS_ONLY,
                                                           473977420, 85455940, 3.0, 0, 0, 0, 0, 0, 0, 0, 0)
    tg = PositionTarget.from_msg(parsed(msg, new_encoder(245, 190))[0])
    assert tg.frame == GLOBAL_RELATIVE_ALT_INT and tg.validate() is None


# Mostly values a real setpoint has (so that many are flown and their safe commands checked), some hostile ones.
_REAL = st.floats(-20.0, 20.0, width=32)
F32 = st.one_of(*[_REAL] * 12, st.floats(width=32, allow_nan=True, allow_infinity=True),
                st.sampled_from([0.0, 1.0, -1.0, 1e4, -1e4, 3.0e38, float("nan"), float("inf")]))
MASKS = st.one_of(st.sampled_from([VEL_ONLY, POS_ONLY, POS_VEL_YAW, 0b100111111000, 0b110000111111, 0b011111111111,
                                   0b110111000000, 0b010111000111, 7, 128, 0, 64]), st.integers(0, 0xFFFF))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["local", "global", "goto", "attitude"]), mask=MASKS,
       frame=st.sampled_from([1, 1, 6, 6, 7, 8, 9, 12, 0, 3, 5, 10, 11, 21, 255]),
       vals=st.lists(F32, min_size=11, max_size=11),
       ints=st.one_of(st.tuples(st.integers(473977420 - 3000, 473977420 + 3000),
                                st.integers(85455940 - 3000, 85455940 + 3000)),
                      st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(-2**31, 2**31 - 1))),
       dialect=st.sampled_from(["px4", "ardupilot"]))
def test_hostile_setpoints_never_crash_never_pass_and_every_safe_command_is_finite(kind, mask, frame, vals, ints,
                                                                                   dialect):
    """Any field value of any setpoint kind, in any frame, from the commander: the core neither raises nor forwards
    the setpoint's bytes, and whatever it sends the vehicle is a thrust + body-rates command with finite values in
    range (the companion's whole promise for input it does not trust)."""
    core = ardupilot_core_with_origin() if dialect == "ardupilot" else core_with_vehicle()
    if kind == "local":
        msg = M.MAVLink_set_position_target_local_ned_message(1012, 1, 1, frame, mask, *vals)
    elif kind == "global":
        msg = M.MAVLink_set_position_target_global_int_message(1012, 1, 1, frame, mask, *ints, *vals[2:])
    elif kind == "goto":
        msg = M.MAVLink_mission_item_int_message(1, 1, 0, frame, 16, 2, 1, *vals[:4], *ints, vals[4], 0)
    else:
        q = vals[:4] if mask & 1 else list(euler_to_quat(*(v if math.isfinite(v) else 0.0 for v in vals[:3])))
        thrust = abs(vals[7]) % 1.0 if math.isfinite(vals[7]) else vals[7]
        msg = M.MAVLink_set_attitude_target_message(1012, 1, 1, mask & 0xFF, q, *vals[4:7], thrust)
    m, raw = parsed(msg, new_encoder(245, 190))
    out = core.from_ground(m, raw, 0.01, "commander")
    assert not forwarded(out)
    for sp in safe_out(out):
        assert sp.type_mask == 128 and 0.0 <= sp.thrust <= 1.0
        assert all(math.isfinite(v) and abs(v) <= 35.0 for v in (sp.body_roll_rate, sp.body_pitch_rate,
                                                                 sp.body_yaw_rate))


def test_condition_yaw_turns_the_held_ardupilot_target_and_is_refused_without_one():
    """DroneKit's condition_yaw (MAV_CMD_CONDITION_YAW) in GUIDED: with a velocity target held, it sets that
    reference's yaw (absolute, or relative to the heading) and is acked; not forwarded; without a held reference the
    commander's CONDITION_YAW keeps its verdict (refused)."""
    core = ardupilot_core_with_origin()
    cy = lambda *p: M.MAVLink_command_long_message(1, 1, M.MAV_CMD_CONDITION_YAW, 0, *p, 0, 0, 0)   # noqa: E731
    assert not forwarded(send(core, cy(90.0, 20.0, 1.0, 0.0))) and core.counters.refusals() == 1
    send(core, local_target(VEL_ONLY, vel=(1.0, 0.0, 0.0)))
    out = send(core, cy(90.0, 20.0, 1.0, 0.0))
    assert not forwarded(out)
    assert [o.msg.result for o in out if o.msg is not None and o.msg.get_type() == "COMMAND_ACK"] == \
        [M.MAV_RESULT_ACCEPTED]
    assert core.filter.nominal.ref.yaw == pytest.approx(math.pi / 2) and core.filter.nominal.ref.vel[0] == 1.0
    send(core, cy(30.0, 20.0, -1.0, 1.0))           # 30° counter-clockwise of the heading (0 here)
    assert core.filter.nominal.ref.yaw == pytest.approx(-math.radians(30.0))
    nom = core.filter.nominal.command(core.filter.state)
    assert nom.r < 0.0                              # the cascade turns toward it
    out = send(core, cy(float("nan"), 0.0, 1.0, 0.0))
    assert [o.msg.result for o in out if o.msg is not None and o.msg.get_type() == "COMMAND_ACK"] == \
        [M.MAV_RESULT_DENIED] and core.filter.nominal.ref.yaw == pytest.approx(-math.radians(30.0))
