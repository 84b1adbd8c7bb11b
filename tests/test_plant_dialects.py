"""quad-plant's ArduCopter-GUIDED and PX4 semantics, end to end over loopback UDP with a plain pymavlink client.

ArduPilot dialect: the parameter protocol, thrust as a climb-rate demand unless GUID_OPTIONS bit 3,
takeoff before attitude control, all-or-no body rates (GUIDED then holds position), GUID_TIMEOUT (silent),
SIM_STATE = the truth log.  PX4: COM_OF_LOSS_T and the optional OFFBOARD stream warm-up.
Helpers (start_plant, Client) are tests/test_plant_mavlink.py's.
"""
import math
import time

from test_plant_mavlink import Client, apm, of, start_plant

import pytest

SIH = "px4-sih-quadx"            # 1 kg, 4 x 5 N, linear thrust curve: hover 0.4905
SIH_HOVER = 9.81 / 20.0
LOC_SCALE = 0.011131884502145034  # ArduPilot: metres per 1e-7 degree of latitude


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def truth_rows(path):
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    return [dict(zip(head, map(float, line.split(",")))) for line in lines[1:]]


def text_seen(client, needle, timeout, pump=None):
    return client.wait_for(lambda m: m.get_type() == "STATUSTEXT" and needle in m.text, timeout, pump)


def param_values(client, timeout=2.0, pump=None, want=None):
    """PARAM_VALUEs received within timeout (until `want` of them arrived)."""
    got = []
    end = time.monotonic() + timeout
    while time.monotonic() < end and (want is None or len(got) < want):
        m = client.wait_for(lambda m: m.get_type() == "PARAM_VALUE", max(0.0, end - time.monotonic()), pump)
        if m is not None:
            got.append(m)
    return got


def pid(m):
    return m.param_id if isinstance(m.param_id, str) else m.param_id.decode()


def sim_ms(client):
    """time_boot_ms of the newest LOCAL_POSITION_NED (sim time now, to the tick)."""
    for m in reversed(client.msgs):
        if m.get_type() == "LOCAL_POSITION_NED":
            return m.time_boot_ms
    return None


def window(rows, t0, t1):
    return [r for r in rows if t0 <= r["t"] <= t1]


def test_ardupilot_parameter_protocol_list_read_set_and_silence_on_unknown(tmp_path, client):
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--dialect", "ardupilot",
                  "--profile", SIH, "--rate-hz", "50", "--duration", "8")
    try:
        assert client.heartbeat() is not None, plant.stderr()
        client.conn.mav.param_request_list_send(1, 1)
        got = param_values(client, want=9)
        names = {pid(m): m for m in got}
        assert len(got) == 9 and {m.param_count for m in got} == {9}
        assert sorted(m.param_index for m in got) == list(range(9))
        assert all(m.param_type == apm.MAV_PARAM_TYPE_REAL32 for m in got)
        expect = {"GUID_OPTIONS": 0.0, "GUID_TIMEOUT": 3.0, "MOT_THST_HOVER": SIH_HOVER, "MOT_THST_EXPO": 0.0,
                  "ATC_INPUT_TC": 0.15, "SYSID_THISMAV": 1.0, "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0,
                  "ATC_ANGLE_BOOST": 1.0}
        for name, value in expect.items():
            assert names[name].param_value == pytest.approx(value, abs=1e-6), name
        # Read by name and by index.
        client.conn.mav.param_request_read_send(1, 1, b"GUID_TIMEOUT", -1)
        m = param_values(client, want=1)[0]
        assert pid(m) == "GUID_TIMEOUT" and m.param_value == 3.0
        i = names["ATC_INPUT_TC"].param_index
        client.conn.mav.param_request_read_send(1, 1, b"", i)
        m = param_values(client, want=1)[0]
        assert pid(m) == "ATC_INPUT_TC" and m.param_index == i
        # Set: the answer is the new value.
        client.conn.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, apm.MAV_PARAM_TYPE_REAL32)
        m = param_values(client, want=1)[0]
        assert pid(m) == "GUID_OPTIONS" and m.param_value == 8.0
        client.conn.mav.param_request_read_send(1, 1, b"GUID_OPTIONS", -1)
        assert param_values(client, want=1)[0].param_value == 8.0
        # Unknown names: ArduPilot stays silent.
        client.conn.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
        client.conn.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, apm.MAV_PARAM_TYPE_REAL32)
        client.conn.mav.param_request_read_send(1, 1, b"", 99)
        assert param_values(client, timeout=1.0) == []
        assert plant.wait(30) == 0
        assert "unknown params 3" in plant.stderr(), plant.stderr()
    finally:
        plant.kill()


def test_ardupilot_takeoff_first_then_thrust_is_a_climb_rate_then_guid_timeout_then_throttle(tmp_path, client):
    truth = tmp_path / "truth.csv"
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--dialect", "ardupilot",
                  "--profile", SIH, "--noise", "none", "--rate-hz", "50", "--speed", "2",
                  "--truth-log", str(truth), "--duration", "60")
    try:
        hb = client.heartbeat()
        assert hb.autopilot == apm.MAV_AUTOPILOT_ARDUPILOTMEGA, plant.stderr()
        assert client.command(400, 1) == apm.MAV_RESULT_ACCEPTED
        assert client.command(176, 1, 4) == apm.MAV_RESULT_ACCEPTED        # GUIDED: no stream needed
        # On the ground, attitude targets are ignored (counted, said) — even a "climb" of 0.9.
        client.stream(0.5, thrust=0.9)
        assert text_seen(client, "ignored setpoint: not flying", 2.0) is not None
        t_ignored = sim_ms(client) / 1000.0
        # Takeoff: FAILED without altitude, ACCEPTED with 2 m; climbs there and says so.
        assert client.command(22, 0, 0, 0, 0, 0, 0, 0) == apm.MAV_RESULT_FAILED
        assert client.command(22, 0, 0, 0, 0, 0, 0, 2.0) == apm.MAV_RESULT_ACCEPTED
        assert text_seen(client, "takeoff complete", 5.0) is not None
        assert client.command(22, 0, 0, 0, 0, 0, 0, 3.0) == apm.MAV_RESULT_FAILED     # already flying
        client.wait_for(lambda m: False, 0.8)
        marks = {}
        for name, thrust, secs in (("hold", 0.5, 1.0), ("climb", 0.7, 1.5)):
            marks[name + "0"] = sim_ms(client) / 1000.0
            client.stream(secs, thrust=thrust)
            marks[name + "1"] = sim_ms(client) / 1000.0
        # Stop climbing, roll a little, then stop streaming: GUID_TIMEOUT (3 s) levels and holds altitude.
        client.stream(0.5, thrust=0.5, p=0.15)
        t_last = sim_ms(client) / 1000.0
        # ArduCopter says nothing on GUID_TIMEOUT (peers.md): the plant logs it to stderr only.
        end = time.monotonic() + 3.0
        while "GUID_TIMEOUT" not in plant.stderr() and time.monotonic() < end:
            client.poll(0.05)
        assert "GUID_TIMEOUT" in plant.stderr()
        assert not any("GUID_TIMEOUT" in m.text for m in client.msgs if m.get_type() == "STATUSTEXT")
        client.wait_for(lambda m: False, 1.0)
        t_hold = sim_ms(client) / 1000.0
        # Throttle semantics: GUID_OPTIONS 8, the same 0.7 now accelerates along the thrust curve.
        client.conn.mav.param_set_send(1, 1, b"GUID_OPTIONS", 8.0, apm.MAV_PARAM_TYPE_REAL32)
        assert param_values(client, want=1)[0].param_value == 8.0
        marks["thr0"] = sim_ms(client) / 1000.0
        client.stream(0.6, thrust=0.7)
        marks["thr1"] = sim_ms(client) / 1000.0
        assert plant.stop(check=True) == 0     # SIGTERM: the truth log is flushed and closed
    finally:
        plant.kill()
    rows = truth_rows(truth)
    # Ignored on the ground: never left it, although commanded; and the takeoff climbed to 2 m.
    assert all(r["z"] == 0.0 for r in window(rows, 0.0, t_ignored))
    before = window(rows, marks["hold0"] - 0.1, marks["hold0"])
    assert abs(before[-1]["z"] + 2.0) < 0.1 and abs(before[-1]["vz"]) < 0.1
    # 0.5 = hold altitude.
    hold = window(rows, marks["hold0"] + 0.1, marks["hold1"])
    assert max(r["z"] for r in hold) - min(r["z"] for r in hold) < 0.03
    # 0.7 = climb at (0.7 - 0.5) * 2 * 2.5 m/s = 1.0 m/s, steadily (no acceleration once there).
    # (The altitude target moves at the demanded rate from where the vehicle was; catching up with it
    # overshoots to ~1.2 m/s for a moment, then the climb rate settles.)
    climb = window(rows, marks["climb0"] + 1.6, marks["climb1"])
    assert len(climb) > 20
    assert all(abs(r["vz"] + 1.0) < 0.05 for r in climb), [r["vz"] for r in climb][::10]
    rate = -(climb[-1]["z"] - climb[0]["z"]) / (climb[-1]["t"] - climb[0]["t"])
    assert rate == pytest.approx(1.0, abs=0.03)
    # The timeout: fired GUID_TIMEOUT after the last target, and the vehicle is level, at its altitude.
    fired = [line for line in plant.stderr().splitlines() if "GUID_TIMEOUT" in line]
    t_fire = float(fired[0].split("t=", 1)[1].split(":", 1)[0])
    assert 2.9 < t_fire - t_last < 3.3, (t_fire, t_last)
    end_hold = window(rows, t_hold - 0.2, t_hold)
    assert all(abs(r["qx"]) < 0.01 and abs(r["qy"]) < 0.01 and abs(r["vz"]) < 0.1 for r in end_hold)
    # Throttle 0.7: a = 0.7 * 20 N / 1 kg - g = 4.19 m/s^2 (level), not a 1 m/s climb.
    thr = window(rows, marks["thr0"] + 0.1, marks["thr1"])
    a = -(thr[-1]["vz"] - thr[0]["vz"]) / (thr[-1]["t"] - thr[0]["t"])
    assert a == pytest.approx(0.7 * 20.0 - 9.81, rel=0.05)
    assert thr[-1]["vz"] < -2.0                                      # faster than any climb-rate demand


def test_ardupilot_airborne_start_flies_at_once_partial_rates_hold_and_sim_state_is_the_truth(tmp_path, client):
    truth = tmp_path / "truth.csv"
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--dialect", "ardupilot",
                  "--profile", SIH, "--position", "3,-2,-4", "--velocity", "1.0,0.5,0", "--rate-hz", "50",
                  "--setpoint-timeout", "1.5", "--truth-log", str(truth), "--duration", "60")
    try:
        hb = client.heartbeat()
        assert hb.custom_mode == 4 and hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED
        client.conn.mav.param_request_read_send(1, 1, b"GUID_TIMEOUT", -1)
        assert param_values(client, want=1)[0].param_value == 1.5         # --setpoint-timeout sets it
        # Started airborne = flying: a rate target is followed at once (no takeoff).
        t0 = time.monotonic()
        client.stream(1.0, thrust=0.5, p=0.2, q=-0.1)
        att = [m for m, t in zip(client.msgs, client.times) if t > t0 + 0.5 and m.get_type() == "ATTITUDE"]
        assert att and abs(att[-1].roll) > 0.1
        # A partial rate mask: rejected, and GUIDED falls back to a position hold (levels again).
        client.setpoint(thrust=0.5, p=0.2, mask=128 | 4)
        st = text_seen(client, "all three", 2.0)
        assert st is not None
        client.wait_for(lambda m: False, 1.5)
        att = [m for m in of(client.msgs, "ATTITUDE")][-1]
        assert abs(att.roll) < 0.05 and abs(att.pitch) < 0.05
        # Thrust ignored is refused too (ArduCopter needs thrust).
        client.setpoint(thrust=0.5, mask=128 | 64)
        assert text_seen(client, "thrust ignored", 2.0) is not None
        # SIM_STATE (50 Hz) and HOME_POSITION; GET_HOME_POSITION answers.
        assert client.command(410) == apm.MAV_RESULT_ACCEPTED
        home = client.wait_for(lambda m: m.get_type() == "HOME_POSITION", 2.0)
        assert home is not None
        msgs = list(client.msgs)
        assert plant.stop(check=True) == 0
    finally:
        plant.kill()
    assert (home.latitude, home.longitude, home.altitude) == (-353632610, 1491652300, 584000)
    rows = {round(r["t"] * 1000): r for r in truth_rows(truth)}
    pairs = []
    for i, m in enumerate(msgs):
        if m.get_type() != "SIM_STATE":
            continue
        nxt = next((n for n in msgs[i + 1:i + 6] if n.get_type() == "LOCAL_POSITION_NED"), None)
        if nxt is not None and nxt.time_boot_ms in rows:
            pairs.append((m, rows[nxt.time_boot_ms]))
    assert len(pairs) > 100
    lon_scale = math.cos(math.radians(home.latitude * 1e-7))
    worst = {"q": 0.0, "v": 0.0, "w": 0.0, "z": 0.0, "ne": 0.0}
    for s, r in pairs:
        # Back to NED around HOME_POSITION, with ArduPilot's flat-earth scaling.
        x = (s.lat_int - home.latitude) * LOC_SCALE
        y = (s.lon_int - home.longitude) * LOC_SCALE * lon_scale
        z = home.altitude / 1000.0 - s.alt
        worst["q"] = max(worst["q"], *(abs(a - r[k]) for a, k in zip((s.q1, s.q2, s.q3, s.q4),
                                                                     ("qw", "qx", "qy", "qz"))))
        worst["v"] = max(worst["v"], abs(s.vn - r["vx"]), abs(s.ve - r["vy"]), abs(s.vd - r["vz"]))
        worst["w"] = max(worst["w"], abs(s.xgyro - r["p"]), abs(s.ygyro - r["q"]), abs(s.zgyro - r["r"]))
        worst["z"] = max(worst["z"], abs(z - r["z"]))
        worst["ne"] = max(worst["ne"], abs(x - r["x"]), abs(y - r["y"]))
    assert worst["q"] < 1e-3 and worst["v"] < 1e-3 and worst["w"] < 1e-3 and worst["z"] < 1e-3, worst
    # lat_int / lon_int are degE7: a quantum is 1.1 cm north (0.9 cm east here), so half of it at most.
    assert worst["ne"] < 0.006, worst
    moving = [r for _, r in pairs if math.hypot(r["vx"], r["vy"]) > 0.2]
    assert moving                                    # the comparison covered a moving vehicle


def test_px4_com_of_loss_t_and_offboard_stream_warmup(tmp_path, client):
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--offboard-warmup", "1.0",
                  "--rate-hz", "50", "--duration", "60")
    try:
        assert client.heartbeat() is not None
        client.conn.mav.param_request_list_send(1, 1)
        got = {pid(m): m for m in param_values(client, want=9)}
        assert len(got) == 9 and {m.param_count for m in got.values()} == {9}
        assert got["COM_OBL_RC_ACT"].param_type == apm.MAV_PARAM_TYPE_INT32     # PX4's default 0: Position mode
        assert got["COM_OBL_RC_ACT"].param_value == 0.0 and got["COM_DISARM_LAND"].param_value == 2.0
        assert (got["MPC_LAND_SPEED"].param_value, got["MPC_Z_VEL_MAX_UP"].param_value,
                got["MPC_Z_VEL_MAX_DN"].param_value) == pytest.approx((0.7, 3.0, 1.5))
        assert got["COM_OF_LOSS_T"].param_value == 0.5 and got["MPC_THR_HOVER"].param_value == pytest.approx(
            0.45 * 9.81 / 36.0)
        assert got["SYS_AUTOSTART"].param_type == apm.MAV_PARAM_TYPE_INT32
        client.conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.3, apm.MAV_PARAM_TYPE_REAL32)
        assert param_values(client, want=1)[0].param_value == pytest.approx(0.3)
        assert client.command(400, 1) == apm.MAV_RESULT_ACCEPTED
        pump = lambda: client.setpoint(thrust=0.14)  # noqa: E731
        client.stream(0.3, thrust=0.14)
        assert client.command(176, 1 | 128, 6, pump=pump) == apm.MAV_RESULT_TEMPORARILY_REJECTED
        client.stream(0.9, thrust=0.14)
        assert client.command(176, 1 | 128, 6, pump=pump) == apm.MAV_RESULT_ACCEPTED
        st = text_seen(client, "Failsafe activated: setpoint timeout (0.3 s", 3.0)
        assert st is not None
    finally:
        plant.kill()
