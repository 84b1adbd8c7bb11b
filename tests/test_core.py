"""CompanionCore driven directly (sans I/O, design.md §7): messages in, messages out."""
from __future__ import annotations

from companion.law.config import BarrierSet
from companion.runtime.core import GROUND, CompanionCore, CoreConfig
from mavlink_msgs.dialect import mavlink, new_encoder
from mavlink_msgs.profile import load_profile

PROFILE = load_profile("paper")
VEH = new_encoder(1, 1)
PARSER = mavlink.MAVLink(None)


def feed(core, msg, now):
    raw = msg.pack(VEH)
    out = []
    for m in PARSER.parse_buffer(raw) or []:
        out += core.from_vehicle(m, raw, now)
    return out


def tick(core, ms, x, now):
    """One telemetry tick: LOCAL_POSITION_NED and ATTITUDE stamped ms, the vehicle at rest at (x, 0, -3)."""
    out = feed(core, mavlink.MAVLink_local_position_ned_message(ms, x, 0.0, -3.0, 0.0, 0.0, 0.0), now)
    return out + feed(core, mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), now)


def texts(outs):
    return [o.msg.text for o in outs if o.to == GROUND and o.msg is not None and o.msg.get_type() == "STATUSTEXT"]


def test_a_vehicle_reboot_restarts_the_estimator_within_one_telemetry_period():
    """Measured before: after a reboot (time_boot_ms back to 0) every sample was rejected as out of order,
    8.4 s blind.  Now the first sample of the new clock restarts the estimator, and the next tick (4 ms
    of vehicle time later) gives an estimate of the rebooted vehicle, where it now is."""
    core = CompanionCore(PROFILE, BarrierSet(PROFILE, ()), CoreConfig())
    feed(core, mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 129, 6 << 16,
                                                 4, 3), 0.0)
    now = 0.0
    for k in range(250):                         # 1 s of ticks at 250 Hz, the vehicle at x = 5
        now += 0.004
        tick(core, 60_000 + 4 * k, 5.0, now)
    assert abs(core.estimator.state().pos[0] - 5.0) < 0.05
    said = []
    for k in range(3):                           # rebooted: its clock starts again, it stands at x = 0
        now += 0.004
        said += texts(tick(core, 4 + 4 * k, 0.0, now))
        if k == 0:
            first_state = core.estimator.state()
    assert core.counters.time_resets == 1
    assert any("vehicle time went back 61.0 -> 0.0 s" in t for t in said), said
    assert core.estimator.counters.out_of_order == 0          # nothing of the new clock was thrown away
    assert first_state.t == 0.004 and abs(first_state.pos[0]) < 0.05
    assert core.estimator.state().t == 0.012


def test_telemetry_slightly_out_of_order_is_not_a_reboot():
    core = CompanionCore(PROFILE, BarrierSet(PROFILE, ()), CoreConfig(vehicle_system=1))
    now = 0.0
    for k in range(50):
        now += 0.004
        tick(core, 10_000 + 4 * k, 1.0, now)
    tick(core, 10_000, 1.0, now)                 # a duplicate / late datagram (0.2 s old)
    assert core.counters.time_resets == 0
    assert core.estimator.counters.out_of_order >= 1


def _engaged_core(defer: bool):
    core = CompanionCore(PROFILE, BarrierSet(PROFILE, ()), CoreConfig())
    core.defer = defer
    feed(core, mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 129, 6 << 16,
                                                 4, 3), 0.0)
    return core


def nominal(core, ms, now, q=0.0):
    enc = new_encoder(245, 190)
    raw = mavlink.MAVLink_set_attitude_target_message(ms, 1, 1, 128, [0, 0, 0, 0], 0.0, q, 0.0, 0.27).pack(enc)
    out = []
    for m in PARSER.parse_buffer(raw) or []:
        out += core.from_ground(m, raw, now)
    return out


def commanded(core, now, ms, n, period, q=0.0):
    """n telemetry ticks ``period`` apart (wall and vehicle), each followed by a nominal: (now, ms) after."""
    for _ in range(n):
        now += period
        ms += int(round(period * 1000))
        tick(core, ms, 0.0, now)
        nominal(core, ms, now + 0.0005, q=q)
    return now, ms


def safe_cmds(outs):
    return [o.msg for o in outs if o.to == "vehicle" and o.msg is not None and o.msg.get_type() == "SET_ATTITUDE_TARGET"]


def test_at_most_one_safe_command_per_telemetry_tick():
    """Real time (no lockstep): a tick is answered with the newest nominal; a nominal arriving after that
    answer waits for the next tick (measured: a second command within a tick put the truth +6.4 mm outside
    against +1.3 mm with one).  The first nominal, with no answer yet for the tick, is answered at once."""
    core = _engaged_core(defer=False)
    now = 0.0
    for k in range(3):
        now += 0.004
        tick(core, 1000 + 4 * k, 0.0, now)
    first = safe_cmds(nominal(core, 1008, now + 0.001))
    assert len(first) == 1                                   # engaged: answered at once
    now += 0.004
    assert len(safe_cmds(tick(core, 1012, 0.0, now))) == 1   # the tick, with the held nominal
    assert safe_cmds(nominal(core, 1012, now + 0.001, q=0.5)) == []   # same tick: waits
    now += 0.004
    cmds = safe_cmds(tick(core, 1016, 0.0, now))
    assert len(cmds) == 1 and cmds[0].body_pitch_rate > 0.1   # the next tick carries the new nominal


def test_one_decision_per_wake_up_when_deferred():
    """The shell drains every link, then asks for one decision: a tick and a nominal in one wake-up
    make one command, certified with the newest nominal."""
    core = _engaged_core(defer=True)
    now = 0.0
    for k in range(3):
        now += 0.004
        tick(core, 1000 + 4 * k, 0.0, now)
    assert safe_cmds(nominal(core, 1008, now)) == []
    assert len(safe_cmds(core.decide(now))) == 1
    now += 0.004
    outs = tick(core, 1012, 0.0, now) + nominal(core, 1012, now, q=0.5)
    assert safe_cmds(outs) == []
    cmds = safe_cmds(core.decide(now))
    assert len(cmds) == 1 and cmds[0].body_pitch_rate > 0.1
    assert core.decide(now) == []                            # nothing new: no second decision


def test_a_tick_waits_for_a_commanders_nominal_that_answers_the_telemetry_but_not_past_half_a_tick():
    """A commander that answers each tick's telemetry (as fly does, 0.4 ms later): the tick's one command carries
    that fresh nominal, sent as it arrives (before: the previous one, a tick old, and the fresh one waited for the
    next tick).  A commander that stops: the tick is answered by half a tick with what there is.  A commander
    slower than the telemetry: no wait at all."""
    core = _engaged_core(defer=False)
    now, ms = 0.0, 1000
    for k in range(20):                                      # a reactive commander at the telemetry's 250 Hz
        now += 0.004
        ms += 4
        assert safe_cmds(tick(core, ms, 0.0, now)) == [] or k < 10   # once its pace is known: the tick waits
        assert core.wake_by() is None or core.wake_by() <= now + 0.002 + 1e-12
        cmds = safe_cmds(nominal(core, ms, now + 0.0004, q=0.01 * k))
        if k >= 10:
            assert len(cmds) == 1 and abs(cmds[0].body_pitch_rate - 0.01 * k) < 0.05   # the fresh nominal
    now += 0.004
    ms += 4
    assert safe_cmds(tick(core, ms, 0.0, now)) == []         # waiting for a nominal that will not come ...
    due = core.wake_by()
    assert due is not None and now < due <= now + 0.002 + 1e-12
    assert safe_cmds(core.tick(due - 1e-4)) == []
    late = safe_cmds(core.tick(due))                          # ... answered by its deadline with the held one
    assert len(late) == 1 and core.wake_by() is None
    slow = _engaged_core(defer=False)
    now, ms = 0.0, 1000
    for k in range(40):                                      # 50 Hz nominals, 250 Hz telemetry
        now += 0.004
        ms += 4
        out = tick(slow, ms, 0.0, now)
        if k % 5 == 4:
            nominal(slow, ms, now + 0.0004)
        if k > 20:
            assert len(safe_cmds(out)) == 1 and slow.wake_by() is None   # every tick answered at once


def test_telemetry_the_model_cannot_explain_is_said_and_its_end_too():
    """The vehicle moves as the commands it follows cannot make it (here its velocity jumps 1.5 m/s, 30 σ of its
    telemetry, while it holds level at hover): the estimator's innovation leaves what it expects and the companion
    says so once (the gust model widens the margins); back in agreement for INNOVATION_QUIET s, it says that too."""
    from companion.runtime.core import INNOVATION_SAY
    core = _engaged_core(defer=False)
    now, ms = commanded(core, 0.0, 1000, 500, 0.004)        # 2 s flown on our commands: the model fits
    assert core.estimator.input_known and core.estimator.innovation < INNOVATION_SAY
    said = []
    for k in range(50):                                      # 0.2 s of a velocity the model cannot explain
        now += 0.004
        ms += 4
        said += texts(feed(core, mavlink.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -3.0, 1.5, 0.0, 0.0), now)
                      + feed(core, mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), now))
        nominal(core, ms, now + 0.0004)
    high = [t for t in said if "estimator innovation" in t]
    assert len(high) == 1 and "its expected" in high[0], said
    assert core.counters.innovation_episodes == 1 and core.estimator.gusty
    back = []
    for k in range(1500):                                    # then 6 s at rest again
        now += 0.004
        ms += 4
        back += texts(tick(core, ms, 0.0, now) + nominal(core, ms, now + 0.0004))
    assert any("estimator innovation back to" in t for t in back), back
    assert core.counters.innovation_episodes == 1


def test_commands_the_vehicle_is_not_following_are_not_the_estimators_input():
    """Beside PX4 SITL the companion streams safe setpoints before OFFBOARD (PX4 needs the stream), and PX4
    ignores them: taken as the known input they put the estimate 2–6 m above the vehicle sitting on the
    ground, and every flight flipped at the switch.  Until the HEARTBEAT says armed + OFFBOARD the input is
    unknown; after it, the commands are the input again."""
    def disturbance_after_full_thrust(custom_mode: int) -> float:
        core = CompanionCore(PROFILE, BarrierSet(PROFILE, ()), CoreConfig())
        feed(core, mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                     129, custom_mode, 4, 3), 0.0)
        now = 0.0
        for k in range(250):                       # 1 s: the vehicle at rest at z = -3, full thrust asked
            now += 0.004
            tick(core, 1000 + 4 * k, 0.0, now)
            enc = new_encoder(245, 190)
            raw = mavlink.MAVLink_set_attitude_target_message(1000 + 4 * k, 1, 1, 128, [0, 0, 0, 0], 0, 0, 0,
                                                              1.0).pack(enc)
            for m in PARSER.parse_buffer(raw) or []:
                core.from_ground(m, raw, now)
        return core.estimator.disturbance[0][2]     # the external vertical acceleration it believes in

    posctl = disturbance_after_full_thrust(3 << 16)
    offboard = disturbance_after_full_thrust(6 << 16)
    # Taken as the input, 36 N against the 9.8 N hover at rest is explained as a 26 m/s² disturbance, which
    # then stays when OFFBOARD engages; not taken, nothing is.
    assert abs(posctl) < 0.5, posctl
    assert offboard > 10.0, offboard


def test_telemetry_later_than_the_loop_covers_brakes_to_a_hold_and_resumes():
    """Jitter of 0–60 ms on the telemetry (a 50 ms-jitter link): the delay's 95th percentile passes DELAY_HOLD within
    the first second, the companion says so and answers with the braking hold through the barriers; back to
    clean timing, it resumes after 2 s of small delays.  5 ms of jitter never triggers it."""
    import random as _random
    rng = _random.Random(3)

    def fly(jitter: float, seconds: float, core, k0: int, w0: float):
        said, holds0 = [], core.counters.holds
        for k in range(int(seconds * 250)):
            ms = 1000 + 4 * (k0 + k)
            now = w0 + 0.004 * k + rng.uniform(0.0, jitter)
            said += texts(tick(core, ms, 0.0, now))
            said += texts(nominal(core, ms, now + 0.0005))
        return said, core.counters.holds - holds0, k0 + int(seconds * 250), w0 + seconds

    core = _engaged_core(defer=False)
    said, holds, k, w = fly(0.005, 2.0, core, 0, 0.0)
    assert holds == 0 and not any("late" in t for t in said), said
    said, holds, k, w = fly(0.060, 2.0, core, k, w)
    assert any("telemetry late: delay p95" in t for t in said), said
    assert holds > 200 and core.hold == "timing" and core.counters.timing_holds == 1
    said, holds, k, w = fly(0.002, 4.0, core, k, w)
    assert any("link back" in t for t in said), said
    assert core.hold is None


def test_a_parameter_that_makes_the_law_adjust_says_so():
    """Enabling lateral position alone (no velocity, no tilt barrier) by PARAM_SET: the law adds the implied
    barriers and lowers the pole; the GCS is told each adjustment by STATUSTEXT, not only the banner."""
    from mavlink_msgs.dialect import mavlink as m
    core = CompanionCore(PROFILE, BarrierSet(PROFILE), CoreConfig(param_writes="unsigned"))
    gcs = new_encoder(255, 190)
    msg = m.MAVLink_param_set_message(1, 191, b"QS_LP_EN", 1.0, m.MAV_PARAM_TYPE_REAL32)
    raw = msg.pack(gcs)
    out = []
    for parsed in PARSER.parse_buffer(raw) or []:
        out += core.from_ground(parsed, raw, 0.0, role="gcs")
    assert texts(out)                                   # STATUSTEXT went to the ground ...
    notes = core.notes                                  # ... whole texts, before 50-character chunking
    adj = core.barriers.adjustments()
    assert any(n.startswith("lateral_velocity") for n in adj) and any(n.startswith("tilt") for n in adj)
    assert all(f"adjusted: {n}" in notes for n in adj), (adj, notes)


def test_the_round_trip_is_measured_with_timesync_and_moves_the_act_time():
    """Once bound, the companion asks the vehicle for TIMESYNC every TIMESYNC_PERIOD (real time only); the
    vehicle's answers to it are the companion's (not forwarded), and the round trip moves the act time later by
    what a command spends on the way.  Another client's answers pass to the ground."""
    from companion.runtime.core import TIMESYNC_PERIOD, VEHICLE
    core = _engaged_core(defer=False)
    now = 0.0
    for k in range(100):
        now += 0.004
        tick(core, 1000 + 4 * k, 0.0, now)
    before = core.act_time(now) - core.estimator.t
    asked = []
    t_end = now + 1.0
    while now < t_end:
        now += 0.004
        for o in core.tick(now):
            if o.to == VEHICLE and o.msg is not None and o.msg.get_type() == "TIMESYNC":
                asked.append(o.msg)
    assert abs(len(asked) - 1.0 / TIMESYNC_PERIOD) <= 1 and all(m.tc1 == 0 for m in asked), len(asked)
    t = 1396
    for m in asked[-5:]:                     # answered 30 ms after it was asked, vehicle time in tc1
        t += 4
        tick(core, t, 0.0, now)
        out = feed(core, mavlink.MAVLink_timesync_message(t * 1_000_000, m.ts1), m.ts1 / 1e9 + 0.030)
        assert not any(o.to == GROUND for o in out), "our own TIMESYNC answer went to the ground"
    lead = core.clock.act_lead()
    assert 0.02 < lead < 0.031, lead
    assert core.act_time(now) - core.estimator.t > before
    other = feed(core, mavlink.MAVLink_timesync_message(5_000_000, 123), now)
    assert [o.raw for o in other if o.to == GROUND], "another client's TIMESYNC answer was not forwarded"


def test_unanswered_timesync_requests_are_the_uplink_loss_and_a_silent_vehicle_is_not_lossy():
    """Requests not answered within TIMESYNC_KEEP are lost round trips; less the vehicle's own frames lost
    (sequence gaps, none here) they are the share of our frames lost on the way to the vehicle.  A vehicle that
    answers none (no TIMESYNC support) says nothing about loss: uplink_loss stays 0, or every command would
    be taken as uncertain."""
    from companion.runtime.core import VEHICLE
    for answer_every in (None, 4):              # never / 3 of 4 answered
        core = _engaged_core(defer=False)
        now, t, n = 0.0, 1000, 0
        while now < 8.0:
            now += 0.004
            t += 4
            tick(core, t, 0.0, now)
            for o in core.tick(now):
                if o.to == VEHICLE and o.msg is not None and o.msg.get_type() == "TIMESYNC":
                    n += 1
                    if answer_every and n % answer_every:
                        feed(core, mavlink.MAVLink_timesync_message(t * 1_000_000, o.msg.ts1), now + 0.002)
        if answer_every is None:
            assert core.uplink_loss() == 0.0
        else:
            assert abs(core.uplink_loss() - 0.25) < 0.03, core.uplink_loss()


def test_an_ardupilot_rate_lowered_before_take_off_is_seen_against_what_was_asked_at_any_speed_up():
    """MAVProxy lowered ArduCopter's streams to 4 Hz before the companion had seen 100 Hz (measured beside SITL:
    the best rate seen was 4 Hz, nothing looked low, three crashes).  The reference is what the companion asked,
    100 Hz of vehicle time: at ×5 (stamps 5× faster than the wall) 4 ticks a second is low, the re-request is
    for 10,000 µs of vehicle time (the wall's 1,980 µs was refused by ArduCopter as too fast)."""
    from companion.runtime.core import VEHICLE
    core = CompanionCore(PROFILE, BarrierSet(PROFILE, ()), CoreConfig(set_guid_options=True))
    feed(core, mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 129, 4, 4, 3), 0.0)
    now, ms, out = 0.0, 1000, []
    for k in range(200):                          # 0.4 s wall at 500 Hz wall = 100 Hz vehicle at ×5 ...
        now += 0.002
        ms += 10
        out += tick(core, ms, 0.0, now) + core.tick(now)
    for k in range(12):                           # ... then 4 Hz wall
        now += 0.25
        ms += 1250
        out += tick(core, ms, 0.0, now) + core.tick(now)
    said = texts(out)
    assert abs(core.clock.rate - 5.0) < 0.5, core.clock.rate
    assert any("telemetry at" in t and "asked 500 Hz" in t for t in said), said
    asks = [o.msg for o in out if o.to == VEHICLE and o.msg is not None and o.msg.get_type() == "COMMAND_LONG"
            and o.msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and o.msg.param1 in (30, 32)]
    again = asks[-2:]                             # the re-requests (the first asks, at the HEARTBEAT, are 1e4 too)
    assert len(asks) >= 4 and all(abs(m.param2 - 1e4) < 1e3 for m in again), [m.param2 for m in asks]
    assert any("not commanding below 20 Hz" in t for t in said), said


def test_a_tick_after_a_long_gap_is_not_flown_on():
    """A command is sized for one telemetry period; after a 120 ms gap (a SITL stall, a stream someone lowered)
    the next tick's command would act until the next gap.  That tick is not answered (and said); the next tick
    at the usual period is."""
    core = _engaged_core(defer=False)
    now, ms = commanded(core, 0.0, 1000, 300, 0.004)
    assert safe_cmds(tick(core, ms + 4, 0.0, now + 0.004) + nominal(core, ms + 4, now + 0.0045)), \
        "the loop was not commanding before the gap"
    now, ms = now + 0.124, ms + 124
    out = tick(core, ms, 0.0, now) + nominal(core, ms, now + 0.0005)
    assert not safe_cmds(out) and any("telemetry gap 120 ms" in t for t in texts(out)), texts(out)
    out = tick(core, ms + 4, 0.0, now + 0.004) + nominal(core, ms + 4, now + 0.0045)
    assert safe_cmds(out) and core.counters.gap_skips >= 1


def test_when_nothing_of_ours_acts_for_the_vehicles_timeout_the_estimator_takes_the_input_as_unknown():
    """Once no command has gone out for longer than the offboard-loss timeout the companion set (0.2 s), the
    autopilot flies its own failsafe: the estimator must not go on predicting with our last rates (beside
    ArduCopter at ×5 that estimate, after 0.7 s of 4 Hz telemetry, crashed the flight when commanding resumed)."""
    core = _engaged_core(defer=False)
    now, ms = commanded(core, 0.0, 1000, 300, 0.004, q=0.5)
    assert core.estimator.input_known
    now, ms = commanded(core, now, ms, 3, 0.25, q=0.5)     # 4 Hz: ticks after a 250 ms gap are not flown on
    assert not core.estimator.input_known
    commanded(core, now, ms, 3, 0.004, q=0.5)               # the rate is back: commands act again
    assert core.estimator.input_known


def test_a_safe_command_the_socket_refuses_is_said_not_only_counted():
    """issue 14: the vehicle keeps flying its previous command when a safe one is not sent, so the operator is told
    (at most once a second, with the count) and the periodic report carries it."""
    from companion.runtime.core import VEHICLE, Out
    from companion.runtime.process import CompanionProcess
    from mavlink_msgs.messages import AttitudeTarget
    profile = load_profile("paper")
    core = CompanionCore(profile, BarrierSet(profile, ()), CoreConfig())
    said = []
    proc = CompanionProcess(core, "udpout:127.0.0.1:14999", "udpin:127.0.0.1:0", [],
                            log=lambda text, **kw: said.append(text))
    try:
        safe = AttitudeTarget.rates_thrust(0.1, 0.0, 0.0, 0.5, time_boot_ms=10).to_msg()
        proc.dispatch([Out(VEHICLE, msg=safe)])
        assert proc.safe_send_failures == 0 and not said          # sent: nothing to say
        proc.vehicle.sock.close()                                   # the socket now refuses every send (EBADF)
        for _ in range(3):
            proc.dispatch([Out(VEHICLE, msg=safe)])
        assert proc.safe_send_failures == 3
        assert len(said) == 1 and "could not send a safe command" in said[0] and "1 failed" in said[0]
        proc.report()
        assert "safe commands not sent 3" in said[-1]
    finally:
        for link in [proc.vehicle, *proc.ground]:
            link.close()
