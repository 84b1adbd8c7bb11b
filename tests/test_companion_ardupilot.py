"""The companion in front of an ArduPilot vehicle, in the default suite: a scripted ArduCopter (plain
pymavlink over real UDP) that says MAV_AUTOPILOT_ARDUPILOTMEGA, answers GUID_OPTIONS and ATC_ANGLE_BOOST,
and streams a tilted hover.  Each test fails if its rule is broken: the GUID_OPTIONS gate, the
all-or-none body rates, the angle-boosted thrust (ArduCopter divides throttle by cos(tilt))."""
from __future__ import annotations

import csv
import math
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from mavlink_msgs.profile import load_profile
from test_companion_e2e import COMPANION, Rig, first_text, procs, rigs, scenario  # noqa: F401 (fixtures)

PROFILE = load_profile("arducopter-sitl")
ROLL = 0.3                                   # the scripted vehicle's tilt (rad)
HOVER = PROFILE.hover_thrust


class ArduRig(Rig):
    """Rig whose fake vehicle is an ArduCopter in GUIDED: HEARTBEAT (ARDUPILOTMEGA, custom_mode 4), a
    parameter table, ATTITUDE + LOCAL_POSITION_NED at 100 Hz of a vehicle hovering at roll ROLL."""

    def __init__(self, *a, guid_options=0, boost=1, **kw):
        super().__init__(*a, **kw)
        self.params = {"GUID_OPTIONS": float(guid_options), "ATC_ANGLE_BOOST": float(boost)}
        self._pseen = 0

    def _duties(self, now):
        v = self.veh
        if v is not None and v.addr is not None:
            if now >= self._next_hb:
                self._next_hb = now + 1.0
                v.send(apm.MAVLink_heartbeat_message(apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                     129 | 128, 4, apm.MAV_STATE_ACTIVE, 3))
            while self._pseen < len(v.rx):        # the parameter protocol (ArduPilot: values cast to float)
                m = v.rx[self._pseen][2]
                self._pseen += 1
                name = getattr(m, "param_id", None)
                if m.get_type() == "PARAM_SET" and name in self.params:
                    self.params[name] = float(m.param_value)
                if m.get_type() in ("PARAM_REQUEST_READ", "PARAM_SET") and name in self.params:
                    v.send(apm.MAVLink_param_value_message(name.encode(), self.params[name], apm.MAV_PARAM_TYPE_INT32,
                                                           len(self.params), 0))
            if self.tlm_live and now >= self._next_tlm:
                self._next_tlm = max(self._next_tlm + 1.0 / self.tlm_hz, now - 0.05)
                ms = self.vehicle_ms()
                for m in (apm.MAVLink_attitude_message(ms, ROLL, 0.0, 0.0, 0.0, 0.0, 0.0),
                          apm.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -3.0, 0.0, 0.0, 0.0)):
                    self.veh_sent.append((now, v.send(m)))
        Rig._duties(self, now) if v is None else self._commander(now)

    def _commander(self, now):
        # The base class's commander half, without its PX4 vehicle.
        veh, self.veh = self.veh, None
        try:
            Rig._duties(self, now)
        finally:
            self.veh = veh


def ardurig(procs, scenario, tmp_path, **kw):  # noqa: F811
    r = ArduRig(procs, "--scenario", str(scenario), "--profile", "arducopter-sitl",
                "--records", str(tmp_path / "records.csv"), **kw)
    r.cmdr_mode = "stream"                     # a nominal at 20 Hz, like MAVSDK
    return r


def safe_setpoints(rig, since=-math.inf):
    return [m for t, _, m in rig.veh.of("SET_ATTITUDE_TARGET", since) if m.get_srcComponent() == COMPANION]


def test_no_setpoint_is_made_safe_until_guid_options_bit_3_is_confirmed(procs, scenario, tmp_path):  # noqa: F811
    """Without bit 3 ArduCopter reads thrust as a climb-rate demand: the barrier arithmetic would be
    meaningless, so the companion sends nothing and says why; once the vehicle reports bit 3, it commands."""
    rig = ardurig(procs, scenario, tmp_path, guid_options=0)
    try:
        rig.up()
        rig.pump(2.5)
        assert rig.nominals_sent, "the commander sent nothing"
        assert safe_setpoints(rig) == []
        assert first_text(rig.gcs, "lacks bit 3"), [s for _, s in rig.gcs.texts()]
        rig.params["GUID_OPTIONS"] = 8.0         # the operator sets it; the companion re-reads it every 2 s
        t = time.monotonic()
        assert rig.pump(4.0, until=lambda: len(safe_setpoints(rig, t)) > 20), "never commanded after bit 3"
        assert first_text(rig.gcs, "thrust is throttle", t)
    finally:
        rig.close()


def test_body_rates_go_all_three_or_none(procs, scenario, tmp_path):  # noqa: F811
    """ArduCopter takes attitude-target body rates all three or none: a setpoint with some rates
    ignored is refused (STATUSTEXT), and nothing is made of it."""
    rig = ardurig(procs, scenario, tmp_path, guid_options=8)
    rig.cmdr_mode = None                         # no valid nominal yet: the companion is not engaged
    try:
        rig.up()
        assert rig.pump(3.0, until=lambda: first_text(rig.gcs, "thrust is throttle"))
        rig.pump(1.2)                            # complaints of one kind are said at most once a second
        t = time.monotonic()
        for _ in range(20):                      # roll and yaw rates, pitch ignored (type_mask bit 1)
            rig.send_nominal(p=0.1, r=0.0, thrust=HOVER, mask=128 | 2)
            rig.pump(0.02)
        rig.pump(0.5)
        assert safe_setpoints(rig, t) == []
        assert first_text(rig.gcs, "all three or none", t), [s for _, s in rig.gcs.texts(t)]
        rig.cmdr_mode = "stream"                 # the same commander with all three: commanded
        assert rig.pump(3.0, until=lambda: len(safe_setpoints(rig, t)) > 10)
    finally:
        rig.close()


@pytest.mark.parametrize("boost", [1, 0])
def test_thrust_sent_is_the_safe_force_after_arducopters_angle_boost(procs, scenario, tmp_path, boost):  # noqa: F811
    """ArduCopter divides the throttle it is given by cos(tilt) when ATC_ANGLE_BOOST is 1
    (AC_AttitudeControl_Multi::get_throttle_boosted).  Every thrust the companion sends, through that rule
    and the profile's thrust curve, must be the force its thrust QP chose (its records' F)."""
    rig = ardurig(procs, scenario, tmp_path, guid_options=8, boost=boost)
    try:
        rig.up()
        assert rig.pump(6.0, until=lambda: len(safe_setpoints(rig)) > 200)
    finally:
        rig.comp.stop(__import__("signal").SIGTERM)
        rig.pump(0.3)
        rig.close()
    sent = safe_setpoints(rig)
    rows = list(csv.DictReader(open(tmp_path / "records.csv")))
    n = min(len(sent), len(rows))
    assert n > 200
    fmax = PROFILE.actuator.thrust_max
    cos_tilt = math.cos(ROLL)
    for m, row in zip(sent[:n], rows[:n]):
        produced = PROFILE.thrust_curve.to_newtons(m.thrust, fmax) / (cos_tilt if boost else 1.0)
        assert produced == pytest.approx(min(float(row["F"]), fmax / (cos_tilt if boost else 1.0)), rel=2e-3, abs=1e-3), \
            (m.thrust, row["F"])


def test_telemetry_too_sparse_to_fly_on_makes_arducopter_brake_on_its_own(procs, scenario, tmp_path):  # noqa: F811
    """Streams lowered to 4 Hz (MAVProxy's defaults): the law is not flown on such ticks, and ArduCopter's
    GUID_TIMEOUT would only level the vehicle and let it coast (measured beside a ×5 SITL: +0.57 m past the
    limit), so the companion sends GUIDED velocity 0 (SET_POSITION_TARGET_LOCAL_NED), which its position
    controller brakes to, and says so; nothing else meanwhile; back at 100 Hz it flies the law again."""
    from mavlink_msgs.messages import is_stop_target
    rig = ardurig(procs, scenario, tmp_path, guid_options=8)
    try:
        rig.up()
        assert rig.pump(4.0, until=lambda: len(safe_setpoints(rig)) > 100)
        rig.tlm_hz = 4.0
        t_low = time.monotonic()
        assert rig.pump(3.0, until=lambda: first_text(rig.gcs, "GUIDED velocity 0", t_low)), \
            [s for _, s in rig.gcs.texts(t_low)]
        t_said = first_text(rig.gcs, "GUIDED velocity 0", t_low)[0]
        rig.pump(1.5)
        stops = [m for _, _, m in rig.veh.of("SET_POSITION_TARGET_LOCAL_NED", t_low)
                 if m.get_srcComponent() == COMPANION]
        assert len(stops) >= 4 and all(is_stop_target(m) and m.target_system == 1 for m in stops), stops
        assert safe_setpoints(rig, t_said + 0.1) == []               # no attitude target flown on 4 Hz
        rig.tlm_hz = 100.0
        t_back = time.monotonic()
        assert rig.pump(3.0, until=lambda: len(safe_setpoints(rig, t_back)) > 20)
    finally:
        rig.close()


def test_a_guided_velocity_target_reaches_arducopter_as_safe_attitude_targets(procs, scenario, tmp_path):  # noqa: F811
    """Issue 15: ArduPilot GUIDED's velocity target (SET_POSITION_TARGET_LOCAL_NED velocity only, as MAVSDK's
    set_velocity_ned and MAVROS send it) is made safe: ArduCopter receives the companion's SET_ATTITUDE_TARGET
    (thrust + all three body rates, type_mask 128), never the target's own bytes; before GUID_OPTIONS bit 3 nothing."""
    rig = ardurig(procs, scenario, tmp_path, guid_options=0)
    rig.cmdr_mode = None
    target = lambda: apm.MAVLink_set_position_target_local_ned_message(   # noqa: E731
        0, 1, 1, apm.MAV_FRAME_LOCAL_NED, 0b110111000111, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    try:
        rig.up()
        rig.pump(1.0)
        t0, sent = time.monotonic(), []
        for _ in range(10):
            sent.append(rig.cmdr.send(target()))
            rig.pump(0.05)
        assert safe_setpoints(rig, t0) == []                       # thrust would be a climb-rate demand: nothing
        assert first_text(rig.gcs, "refused setpoint", t0), [s for _, s in rig.gcs.texts(t0)]
        rig.params["GUID_OPTIONS"] = 8.0
        assert rig.pump(4.0, until=lambda: first_text(rig.gcs, "thrust is throttle"))
        t1 = time.monotonic()
        for _ in range(30):
            sent.append(rig.cmdr.send(target()))
            rig.pump(0.05)
        sats = safe_setpoints(rig, t1)
        assert len(sats) > 20 and all(m.type_mask == 128 and 0.0 < m.thrust < 1.0 for m in sats)
        assert not [d for _, d, _ in rig.veh.rx if d in sent]     # the target itself never reaches the vehicle
    finally:
        rig.close()
