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
    core = CompanionCore(PROFILE, BarrierSet(PROFILE, ()), CoreConfig())
    now = 0.0
    for k in range(50):
        now += 0.004
        tick(core, 10_000 + 4 * k, 1.0, now)
    tick(core, 10_000, 1.0, now)                 # a duplicate / late datagram (0.2 s old)
    assert core.counters.time_resets == 0
    assert core.estimator.counters.out_of_order >= 1
