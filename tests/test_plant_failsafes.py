"""quad-plant's offboard-loss failsafes and ArduPilot's boot, over loopback UDP with a plain pymavlink client,
judged on the plant's truth log.

PX4 (COM_OF_LOSS_T → COM_OBL_RC_ACT, PX4 v1.14+ commander_params.c / failsafe.cpp): 0 Position and 5 Hold brake
and hold where they stopped, 1 Altitude holds altitude and drifts, 4 Land lands and disarms; HEARTBEAT shows
the failsafe's mode (px4_custom_mode.h) and the next setpoint clears it.  ArduCopter: GUID_TIMEOUT levels and
holds altitude, not position, stays GUIDED and armed, says nothing; "ArduPilot Ready" resets the mode to
STABILIZE and arming is refused before it (peers.md, measured on V4.8.0-dev).
Helpers are tests/test_plant_mavlink.py's and tests/test_plant_dialects.py's.
"""
import math
import struct
import time

from test_plant_dialects import param_values, sim_ms, truth_rows, window
from test_plant_mavlink import Client, apm, start_plant

import pytest

PAPER_HOVER = 0.45 * 9.81 / 36.0
ATT_GAIN, RATE_GAIN = 8.0, 20.0        # profile "paper": attitude P (1/s), rate loop Kω (1/s)
XY_ACC_MAX = 3.0                       # plant/autopilot.py: the failsafe's lean limit, m/s²
LOSS_T = 0.5                           # COM_OF_LOSS_T (the plant's default)
RATE_HZ = 50.0
OFFBOARD, POSCTL, ALTCTL = 6 << 16, 3 << 16, 2 << 16
AUTO_LAND = 4 << 16 | 6 << 24
GUIDED, STABILIZE = 4, 0


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def int_param(n: int) -> float:
    """An INT32 parameter value as PX4 puts it on the wire: the integer's bytes in the float."""
    return struct.unpack("<f", struct.pack("<i", n))[0]


def heartbeat_mode(client, mode, timeout, pump=None):
    return client.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                           and m.custom_mode == mode, timeout, pump)


def texts(client):
    """Every STATUSTEXT received, as (text, severity), chunks joined (MAVLink 2: by id, in chunk_seq order)."""
    whole, parts = [], {}
    for m in client.msgs:
        if m.get_type() != "STATUSTEXT":
            continue
        if m.id == 0:
            whole.append((m.text, m.severity))
        else:
            parts.setdefault(m.id, [m.severity]).append((m.chunk_seq, m.text))
    return whole + [("".join(t for _, t in sorted(p[1:])), p[0]) for p in parts.values()]


def said(client, needle, timeout=0.0, pump=None):
    """(text, severity) of a STATUSTEXT containing needle, received already or within timeout; or None."""
    end = time.monotonic() + timeout
    while True:
        hit = next((t for t in texts(client) if needle in t[0]), None)
        if hit is not None or time.monotonic() >= end:
            return hit
        client.poll(0.02)
        if pump:
            pump()


def stream(client, sim_seconds, speed=4.0, **sp):
    """Setpoints at 50 Hz wall for sim_seconds of sim time at `speed`; returns the sim time of the newest
    telemetry when the last one went out (at or before its arrival: a bound's conservative side)."""
    end = time.monotonic() + sim_seconds / speed
    t_sent = None
    while time.monotonic() < end:
        client.setpoint(**sp)
        t_sent = sim_ms(client)
        client.poll(0.02)
    return t_sent / 1000.0


def event_time(plant, needle):
    """Sim time of the plant's first stderr event line containing needle ("quad-plant t=1.500: ...")."""
    for line in plant.stderr().splitlines():
        if needle in line and line.startswith("quad-plant t="):
            return float(line.split("t=", 1)[1].split(":", 1)[0])
    return None


def fly_then_lose(tmp_path, client, *extra, position="0,0,-5", velocity="0,2,0", act=None, wait_sim=8.0):
    """PX4, airborne in OFFBOARD at `velocity`, level hover setpoints for 1.5 s sim, then silence for wait_sim s
    of sim time.  Returns (plant, truth path, sim time of the last setpoint sent)."""
    truth = tmp_path / "truth.csv"
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--position", position,
                        "--velocity", velocity, "--noise", "none", "--rate-hz", str(RATE_HZ), "--speed", "4",
                        "--truth-log", str(truth), "--duration", "60", *extra)
    assert client.heartbeat() is not None, plant.stderr()
    if act is not None:
        client.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", int_param(act), apm.MAV_PARAM_TYPE_INT32)
        assert [m.param_value for m in param_values(client, want=1)] == [int_param(act)]
    t_last = stream(client, 1.5, thrust=PAPER_HOVER)
    client.wait_for(lambda m: False, wait_sim / 4)
    return plant, truth, t_last


def test_px4_position_failsafe_brakes_within_the_braking_distance_holds_there_and_a_setpoint_clears_it(
        tmp_path, client):
    v = 2.0
    plant, truth, t_last = fly_then_lose(tmp_path, client, wait_sim=9.0)
    try:
        text, severity = said(client, "Failsafe activated")
        assert "Position mode (COM_OBL_RC_ACT 0)" in text and severity == apm.MAV_SEVERITY_CRITICAL
        hb = heartbeat_mode(client, POSCTL, 2.0)            # PX4 shows its nav_state: POSCTL
        assert hb is not None and hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED
        # The next setpoint clears the fallback (PX4: ClearCondition::WhenConditionClears): OFFBOARD again.
        pump = lambda: client.setpoint(thrust=PAPER_HOVER)  # noqa: E731
        pump()
        assert said(client, "failsafe cleared", 2.0, pump) is not None
        assert heartbeat_mode(client, OFFBOARD, 2.0, pump) is not None
        assert plant.stop(check=True) == 0
    finally:
        plant.kill()
    t_fire = event_time(plant, "Failsafe activated")
    assert LOSS_T <= t_fire - t_last <= LOSS_T + 0.1, (t_fire, t_last)     # coasted until COM_OF_LOSS_T
    rows = truth_rows(truth)
    y_last = window(rows, t_last - 0.05, t_last)[-1]["y"]
    lost = window(rows, t_fire, t_fire + 9.0)
    y_stop = max(r["y"] for r in lost)
    # Coasting v·T, then braking at XY_ACC_MAX: v²/(2a); margin: the lean lags its demand by the attitude and
    # rate loops' time constants (v·(1/k_att + 1/k_rate) = 0.35 m) and the telemetry tick (v/50 Hz = 0.04 m).
    bound = v * LOSS_T + v * v / (2 * XY_ACC_MAX) + v * (1 / ATT_GAIN + 1 / RATE_GAIN) + v / RATE_HZ
    assert y_stop - y_last <= bound, (y_stop - y_last, bound)
    assert y_stop - y_last >= v * LOSS_T + v * v / (2 * XY_ACC_MAX) * 0.9     # it braked, not crashed into a wall
    # Held where it stopped (not pulled back to where the failsafe began), to < 0.2 m for 5 s, at its altitude.
    hold = window(rows, t_fire + 3.5, t_fire + 8.5)
    assert len(hold) > 200
    ys = [r["y"] for r in hold]
    assert max(ys) - min(ys) < 0.2 and abs(ys[-1] - y_stop) < 0.1, (min(ys), max(ys), y_stop)
    assert all(abs(r["x"]) < 0.05 and abs(r["z"] + 5.0) < 0.05 for r in lost)


def test_px4_altitude_failsafe_holds_altitude_but_drifts_and_bad_values_are_refused(tmp_path, client):
    plant, truth, t_last = fly_then_lose(tmp_path, client, act=1, wait_sim=3.0)
    try:
        assert heartbeat_mode(client, ALTCTL, 2.0) is not None
        assert "Altitude mode (COM_OBL_RC_ACT 1)" in said(client, "Failsafe activated")[0]
        # Out of PX4's range: refused, said, the old value kept.
        client.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", int_param(9), apm.MAV_PARAM_TYPE_INT32)
        assert said(client, "COM_OBL_RC_ACT: value 9 outside [0, 7]", 2.0) is not None
        client.conn.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
        assert param_values(client, want=1)[0].param_value == int_param(1)
        assert plant.stop(check=True) == 0
    finally:
        plant.kill()
    t_fire = event_time(plant, "Failsafe activated")
    after = window(truth_rows(truth), t_fire, t_fire + 2.5)
    assert len(after) > 100
    assert all(abs(r["z"] + 5.0) < 0.02 and abs(r["qx"]) < 1e-3 and abs(r["qy"]) < 1e-3 for r in after)
    # Level, nothing brakes the 2 m/s: it drifts on at that speed.
    drift = (after[-1]["y"] - after[0]["y"]) / (after[-1]["t"] - after[0]["t"])
    assert drift == pytest.approx(2.0, abs=0.02)


def test_px4_land_failsafe_descends_at_mpc_land_speed_and_disarms_on_the_ground(tmp_path, client):
    plant, truth, t_last = fly_then_lose(tmp_path, client, position="0,0,-2", velocity="0,1,0", act=4,
                                         wait_sim=6.5)
    try:
        assert "Land mode (COM_OBL_RC_ACT 4)" in said(client, "Failsafe activated")[0]
        assert said(client, "disarmed after 2 s on the ground", 3.0) is not None
        hb = client.heartbeat(2.0)
        assert not hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED
        assert plant.stop(check=True) == 0
    finally:
        plant.kill()
    t_fire = event_time(plant, "Failsafe activated")
    t_down = next(r["t"] for r in truth_rows(truth) if r["t"] > t_fire and r["z"] == 0.0)
    t_disarm = event_time(plant, "disarmed after")
    assert 2.0 <= t_disarm - t_down <= 2.0 + 1.5 / RATE_HZ               # COM_DISARM_LAND 2 s
    rows = truth_rows(truth)
    descent = [r for r in window(rows, t_fire + 1.0, t_down) if r["z"] < -0.1]
    assert len(descent) > 20
    assert all(abs(r["vz"] - 0.7) < 0.05 for r in descent)               # MPC_LAND_SPEED
    assert abs(descent[-1]["vy"]) < 0.05                                # braked first, landed where it stopped
    assert all(r["F"] == 0.0 for r in window(rows, t_disarm + 0.1, t_disarm + 0.5))


def test_ardupilot_guid_timeout_levels_holds_altitude_drifts_stays_guided_armed_and_silent(tmp_path, client):
    truth = tmp_path / "truth.csv"
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--dialect", "ardupilot",
                        "--position", "0,0,-4", "--velocity", "0,1.5,0", "--noise", "none", "--rate-hz", "50",
                        "--speed", "4", "--setpoint-timeout", "1", "--truth-log", str(truth), "--duration", "60")
    try:
        assert client.heartbeat() is not None, plant.stderr()
        assert said(client, "ArduPilot Ready", 1.0) is not None           # ready at boot without --ready-delay
        t_last = stream(client, 1.0, thrust=0.5, p=0.1)                    # climb rate 0, rolling a little
        client.wait_for(lambda m: False, 3.5 / 4)
        hb = client.heartbeat(2.0)
        assert hb.custom_mode == GUIDED and hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED
        said_ = [t for t, _ in texts(client)]
        assert not any("GUID_TIMEOUT" in t or "resumed" in t for t in said_), said_
        assert plant.stop(check=True) == 0
    finally:
        plant.kill()
    t_fire = event_time(plant, "GUID_TIMEOUT")
    assert 1.0 <= t_fire - t_last <= 1.1, (t_fire, t_last)
    rows = truth_rows(truth)
    z0 = window(rows, t_fire - 0.05, t_fire)[-1]["z"]
    after = window(rows, t_fire + 1.0, t_fire + 2.5)
    assert all(abs(r["qx"]) < 0.01 and abs(r["qy"]) < 0.01 and abs(r["z"] - z0) < 0.05 for r in after)
    # Not position: the horizontal speed it had is kept (it was rolling, so it even gained some).
    vh = [math.hypot(r["vx"], r["vy"]) for r in after]
    assert min(vh) > 0.3 and max(vh) - min(vh) < 0.05, (min(vh), max(vh))


def test_ardupilot_ready_resets_the_mode_to_stabilize_and_arming_waits_for_it(tmp_path, client):
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--dialect", "ardupilot",
                        "--ready-delay", "3", "--speed", "2", "--rate-hz", "50", "--duration", "30")
    try:
        assert client.heartbeat() is not None, plant.stderr()
        t0 = time.monotonic()
        assert client.command(400, 1) == apm.MAV_RESULT_FAILED              # as ArduCopter answers a failed arm
        assert said(client, "PreArm:", 1.0)[1] == apm.MAV_SEVERITY_CRITICAL
        assert client.command(176, 1, GUIDED) == apm.MAV_RESULT_ACCEPTED
        assert heartbeat_mode(client, GUIDED, 1.2) is not None              # accepted, shown (1 Hz) ...
        assert time.monotonic() - t0 < 1.4, "too slow to act before Ready (3 s sim at x2)"
        assert said(client, "ArduPilot Ready", 2.0) is not None
        assert heartbeat_mode(client, STABILIZE, 2.0) is not None           # ... and lost at Ready
        assert client.command(400, 1) == apm.MAV_RESULT_ACCEPTED
        hb = client.heartbeat(2.0)
        assert hb.custom_mode == STABILIZE and hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        plant.kill()
    assert event_time(plant, "ArduPilot Ready") == pytest.approx(3.0, abs=0.021)


def test_ready_delay_is_ardupilot_only_and_not_negative(tmp_path):
    for args in (["--ready-delay", "1"], ["--dialect", "ardupilot", "--ready-delay", "-1"]):
        p = start_plant(tmp_path, *args, name="bad")
        try:
            assert p.wait(30) == 2
            assert "--ready-delay" in p.stderr()
        finally:
            p.kill()


@pytest.mark.parametrize("dialect", ["ardupilot", "px4"])
def test_a_zero_velocity_target_brakes_to_a_stop_and_holds_there(tmp_path, client, dialect):
    """SET_POSITION_TARGET_LOCAL_NED with only a zero velocity valid (ArduCopter GUIDED's velocity target, MAVSDK's
    set_velocity_ned(0, 0, 0)): the position controller brakes to a stop and holds there, with the altitude, until
    the next attitude target; a target it cannot fly (FORCE_SET) is refused (other velocity targets are flown by the
    position controller: tests/test_plant_setpoints.py).  ArduCopter's
    GUID_TIMEOUT without it lets the vehicle coast (the test above): this is what the companion sends it when it
    cannot fly its law."""
    truth = tmp_path / "truth.csv"
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--dialect", dialect,
                        "--position", "0,0,-4", "--velocity", "0,1.5,0", "--noise", "none", "--rate-hz", "50",
                        "--speed", "4", "--setpoint-timeout", "1", "--truth-log", str(truth), "--duration", "60")
    try:
        assert client.heartbeat() is not None, plant.stderr()
        stream(client, 0.5, thrust=PAPER_HOVER if dialect == "px4" else 0.5)
        t_stop = sim_ms(client) / 1000.0
        client.conn.mav.set_position_target_local_ned_send(0, 1, 1, apm.MAV_FRAME_LOCAL_NED, 0b110111000111 | 512,
                                                           0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0)
        assert said(client, "FORCE_SET", 1.0) is not None                 # a force target: refused
        end = time.monotonic() + 4.0 / 4
        while time.monotonic() < end:                                      # 4 s sim of stop targets at 25 Hz wall
            client.conn.mav.set_position_target_local_ned_send(0, 1, 1, apm.MAV_FRAME_LOCAL_NED, 0b110111000111,
                                                               0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            client.poll(0.04)
        hb = client.heartbeat(2.0)
        assert hb.custom_mode == (GUIDED if dialect == "ardupilot" else OFFBOARD)
        assert plant.stop(check=True) == 0
    finally:
        plant.kill()
    rows = truth_rows(truth)
    y0 = window(rows, t_stop - 0.05, t_stop + 0.05)[-1]["y"]
    z0 = window(rows, t_stop - 0.05, t_stop + 0.05)[-1]["z"]
    # Braked: 1.5 m/s stops within its braking distance at the brake's lean limit (v²/2a, with the gain's lag).
    held = window(rows, t_stop + 2.5, t_stop + 4.0)
    assert held and all(math.hypot(r["vx"], r["vy"]) < 0.05 for r in held)
    assert all(r["y"] - y0 < 1.5 ** 2 / (2 * XY_ACC_MAX) + 1.5 / 4.0 + 0.1 for r in held), (held[-1]["y"], y0)
    assert all(abs(r["z"] - z0) < 0.1 for r in held)
