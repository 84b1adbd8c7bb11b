"""quad-plant end to end over real loopback UDP, with a plain pymavlink client (not quadsafe's classes).

Each test starts ``python -m plant`` as a subprocess that sends to the client's bound port
(``--connect udpout:127.0.0.1:PORT``) and kills it in a finally block.
"""
import math
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil                            # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as apm  # noqa: E402

import pytest  # noqa: E402
from procs import Proc  # noqa: E402

PAPER_HOVER = 0.45 * 9.81 / 36.0           # profile "paper": F = thrust * 36 N
OFFBOARD = 6 << 16


def start_plant(tmp_path: Path, *args: str, name: str = "plant") -> Proc:
    """``python -m plant *args``, output to files."""
    return Proc(tmp_path, name, [sys.executable, "-m", "plant", *args])


class Client:
    """A plain pymavlink GCS/offboard app (sysid 245, compid 190, like MAVSDK) bound to a free port."""

    def __init__(self):
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=245, source_component=190,
                                               dialect="ardupilotmega")
        self.port = self.conn.port.getsockname()[1]
        self.msgs: list = []          # everything received, with arrival wall time
        self.times: list[float] = []
        self.unseen: list = []        # received but not yet looked at by wait_for

    def poll(self, timeout: float = 0.0):
        """Receive what is pending (waiting up to timeout for the first)."""
        got = []
        m = self.conn.recv_match(blocking=timeout > 0, timeout=timeout if timeout > 0 else None)
        while m is not None:
            if m.get_type() != "BAD_DATA":
                got.append(m)
                self.unseen.append(m)
                self.msgs.append(m)
                self.times.append(time.monotonic())
            m = self.conn.recv_match(blocking=False)
        return got

    def wait_for(self, pred, timeout: float, pump=None):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.poll(0.02)
            while self.unseen:
                m = self.unseen.pop(0)
                if pred(m):
                    return m
            if pump:
                pump()
        return None

    def heartbeat(self, timeout: float = 10.0):
        return self.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
                             and m.get_srcComponent() == 1, timeout)

    def command(self, cmd: int, *params: float, target=(1, 1), pump=None, timeout: float = 3.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(target[0], target[1], cmd, 0, *p)
        ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout, pump)
        return None if ack is None else ack.result

    def setpoint(self, p=0.0, q=0.0, r=0.0, thrust=PAPER_HOVER, time_boot_ms=0, mask=128):
        self.conn.mav.set_attitude_target_send(time_boot_ms, 1, 1, mask, [0.0, 0.0, 0.0, 0.0], p, q, r, thrust)

    def stream(self, seconds: float, hz: float = 50.0, **sp):
        """Stream setpoints at hz for seconds of wall time, receiving meanwhile."""
        end = time.monotonic() + seconds
        nxt = time.monotonic()
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= nxt:
                self.setpoint(**sp)
                nxt += 1.0 / hz
            self.poll(max(0.001, min(0.01, nxt - time.monotonic())))

    def close(self):
        self.conn.close()


def of(msgs, kind, since=None):
    return [m for m in msgs if m.get_type() == kind]


def rates_between(client, t0, t1, kind):
    n = sum(1 for m, t in zip(client.msgs, client.times) if t0 <= t < t1 and m.get_type() == kind)
    return n / (t1 - t0)


def last(client, kind):
    for m in reversed(client.msgs):
        if m.get_type() == kind:
            return m
    return None


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


# -- real time -------------------------------------------------------------------------------

def test_arm_offboard_stream_rates_timeout_hold_and_resume(tmp_path, client):
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--truth-log",
                        str(tmp_path / "truth.csv"), "--duration", "60")
    try:
        hb = client.heartbeat()
        assert hb is not None, plant.stderr()
        assert hb.type == apm.MAV_TYPE_QUADROTOR and hb.autopilot == apm.MAV_AUTOPILOT_PX4
        assert not hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED

        nan = math.nan                  # MAVSDK leaves unused parameters NaN, as MAVLink allows
        assert client.command(400, 1, nan, nan, nan, nan, nan, nan) == apm.MAV_RESULT_ACCEPTED
        # Like PX4, OFFBOARD needs a setpoint stream first.
        assert client.command(176, 1 | 128, 6) == apm.MAV_RESULT_TEMPORARILY_REJECTED
        client.stream(0.3, thrust=0.14)
        assert client.command(176, 1 | 128, 6, pump=lambda: client.setpoint(thrust=0.14)) == apm.MAV_RESULT_ACCEPTED
        hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == OFFBOARD, 3.0,
                             pump=lambda: client.setpoint(thrust=0.14))
        assert hb is not None and hb.base_mode & 1 and hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED

        # Climb for 2 s at 0.14 (> hover 0.1226); measure the telemetry rates meanwhile.
        t0 = time.monotonic()
        client.stream(2.0, thrust=0.14)
        t1 = time.monotonic()
        for kind in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
            assert 200 <= rates_between(client, t0 + 0.2, t1, kind) <= 300, kind
        assert 1 <= rates_between(client, t0, t1, "SYS_STATUS") * (t1 - t0) <= 3   # 1 Hz
        lpn = last(client, "LOCAL_POSITION_NED")
        assert lpn.z < -0.3 and lpn.vz < 0          # climbing (NED: up is −z)
        # time_boot_ms is sim time and advances like the wall clock at --speed 1
        stamps = [m.time_boot_ms for m, t in zip(client.msgs, client.times)
                  if t0 <= t < t1 and m.get_type() == "ATTITUDE"]
        assert 1.5 < (stamps[-1] - stamps[0]) / 1000.0 < 2.5

        # Stop streaming: the setpoint timeout (0.5 s) holds a level hover and says so.
        st = client.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "timeout" in m.text, 3.0)
        assert st is not None
        client.wait_for(lambda m: False, 2.0)
        lpn = last(client, "LOCAL_POSITION_NED")
        assert abs(lpn.vz) < 0.3                    # the hold damped the climb
        att = last(client, "ATTITUDE")
        assert abs(att.roll) < 0.05 and abs(att.pitch) < 0.05

        # Resume.
        client.setpoint(thrust=PAPER_HOVER)
        st = client.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "resumed" in m.text, 3.0,
                             pump=lambda: client.setpoint(thrust=PAPER_HOVER))
        assert st is not None

        # SET_MESSAGE_INTERVAL: ATTITUDE at 50 Hz, LOCAL_POSITION_NED unchanged.
        pump = lambda: client.setpoint(thrust=PAPER_HOVER)  # noqa: E731
        assert client.command(511, 30, 20000, pump=pump) == apm.MAV_RESULT_ACCEPTED
        t0 = time.monotonic()
        client.stream(1.5, thrust=PAPER_HOVER)
        t1 = time.monotonic()
        assert 40 <= rates_between(client, t0 + 0.2, t1, "ATTITUDE") <= 60
        assert 200 <= rates_between(client, t0 + 0.2, t1, "LOCAL_POSITION_NED") <= 300
        assert client.command(511, 30, -1, pump=pump) == apm.MAV_RESULT_ACCEPTED
        client.stream(0.3, thrust=PAPER_HOVER)
        n0 = len(of(client.msgs, "ATTITUDE"))
        client.stream(0.5, thrust=PAPER_HOVER)
        assert len(of(client.msgs, "ATTITUDE")) == n0           # disabled
        assert client.command(511, 30, 0, pump=pump) == apm.MAV_RESULT_ACCEPTED

        # REQUEST_MESSAGE: known → the message; unknown → UNSUPPORTED; unknown command → UNSUPPORTED.
        assert client.command(512, apm.MAVLINK_MSG_ID_AUTOPILOT_VERSION, nan, nan, nan, nan, nan, nan,
                              pump=pump) == apm.MAV_RESULT_ACCEPTED
        assert client.wait_for(lambda m: m.get_type() == "AUTOPILOT_VERSION", 2.0, pump) is not None
        assert client.command(512, 4242, pump=pump) == apm.MAV_RESULT_UNSUPPORTED
        # TIMESYNC, as PX4 and ArduPilot answer it: our ts1 echoed, the vehicle's clock (ns) in tc1.
        client.conn.mav.timesync_send(0, 777_000_123)
        ts = client.wait_for(lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 777_000_123, 2.0, pump)
        hb_ms = last(client, "ATTITUDE").time_boot_ms
        assert ts is not None and ts.tc1 > 0 and abs(ts.tc1 / 1e6 - hb_ms) < 500, (ts, hb_ms)
        assert client.command(410, pump=pump) == apm.MAV_RESULT_UNSUPPORTED
        # A disarm for another system is ignored (no ACK, still armed).
        assert client.command(400, 0, 21196, target=(7, 1), pump=pump, timeout=1.0) is None
        hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 2.0, pump)
        assert hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED
        # Disarming in flight is refused unless forced.
        assert client.command(400, 0, pump=pump) == apm.MAV_RESULT_DENIED
    finally:
        plant.kill()


def test_ardupilot_dialect_heartbeat_and_guided(tmp_path, client):
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--dialect", "ardupilot",
                        "--duration", "30")
    try:
        hb = client.heartbeat()
        assert hb.autopilot == apm.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert client.command(400, 1) == apm.MAV_RESULT_ACCEPTED
        pump = lambda: client.setpoint(thrust=0.2)  # noqa: E731
        client.stream(0.3, thrust=0.2)
        assert client.command(176, 1, 4, pump=pump) == apm.MAV_RESULT_ACCEPTED
        hb = client.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 4, 3.0, pump)
        assert hb is not None
        # ArduPilot's rule: body rates all three or none.
        client.setpoint(thrust=0.2, mask=128 | 1)
        st = client.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "all three" in m.text, 3.0)
        assert st is not None
    finally:
        plant.kill()


def test_bad_profile_is_a_clear_error_with_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n')
    for args in (["--profile", "no-such-profile"], ["--profile", str(bad)], ["--scenario", "nope"]):
        p = start_plant(tmp_path, *args, name="bad")
        try:
            assert p.wait(30) == 2
            assert "error" in p.stderr()
        finally:
            p.kill()


# -- lockstep ----------------------------------------------------------------------------

def lockstep_flight(tmp_path: Path, name: str, sim_seconds: float = 3.0, extra=()) -> bytes:
    """Fly a deterministic client against a lockstep plant; return the truth log's bytes."""
    c = Client()
    truth = tmp_path / f"{name}.csv"
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{c.port}", "--lockstep", "--seed", "7",
                        "--position", "0,0,-2", "--velocity", "0.5,0,0", "--truth-log", str(truth),
                        "--duration", str(sim_seconds), "--lockstep-timeout", "5", *extra, name=name)
    try:
        answered = -1
        end = time.monotonic() + 60
        started = False
        while plant.proc.poll() is None and time.monotonic() < end:
            if not started:
                c.setpoint(thrust=PAPER_HOVER, time_boot_ms=0)   # starts sim time
                started = True
            for m in c.poll(0.05):
                if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > answered:
                    answered = m.time_boot_ms
                    # A deterministic PD controller on the (noisy, seeded) telemetry: climb to 3 m, brake x.
                    thrust = PAPER_HOVER * (1.0 + 0.3 * (m.z + 3.0) + 0.3 * m.vz)
                    pitch_rate = 0.2 * m.vx
                    c.setpoint(q=pitch_rate, thrust=min(1.0, max(0.0, thrust)), time_boot_ms=m.time_boot_ms)
        assert plant.wait(30) == 0, plant.stderr()
        assert "lockstep timeouts 0" in plant.stderr(), plant.stderr()
        return truth.read_bytes()
    finally:
        plant.kill()
        c.close()


def test_two_lockstep_runs_same_seed_give_identical_truth_even_under_cpu_load(tmp_path):
    a = lockstep_flight(tmp_path, "a", sim_seconds=5.0)
    loaders = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        time.sleep(0.5)                             # both cores busy before the second run starts
        b = lockstep_flight(tmp_path, "b", sim_seconds=5.0)
    finally:
        for p in loaders:
            p.kill()
            p.wait()
    rows = a.decode().splitlines()
    assert rows[0] == "t,x,y,z,vx,vy,vz,qw,qx,qy,qz,p,q,r,F,tau_x,tau_y,tau_z,cmd_thrust,cmd_p,cmd_q,cmd_r"
    assert len(rows) == 1 + 5 * 250 + 1            # tick 0 .. tick 1250 at 250 Hz
    last_row = [float(v) for v in rows[-1].split(",")]
    assert last_row[0] == 5.0 and last_row[3] < -2.5   # it flew (climbing toward 3 m)
    assert a == b
    # Not vacuous: the seeded noise reaches the flight through the client, so another seed differs.
    c = lockstep_flight(tmp_path, "c", sim_seconds=1.0, extra=("--seed", "8")).decode().splitlines()
    assert c[1:] != rows[1:len(c)] and c[1] == rows[1]          # same start, different flight


# -- bad input -----------------------------------------------------------------------------

def malformed_datagrams(n: int, seed: int = 5):
    """n datagrams, none of which may be followed: garbage, truncation, CRC errors, NaN/Inf and
    out-of-range fields, invalid type_masks, unknown ids, commands and setpoints for another system."""
    rng = random.Random(seed)
    enc = apm.MAVLink(None, srcSystem=66, srcComponent=1)
    good = apm.MAVLink_set_attitude_target_message(0, 1, 1, 128, [0, 0, 0, 0], 3.0, -3.0, 3.0, 1.0)
    out = []
    kinds = ["random", "truncated", "crc", "nan", "range", "mask", "unknown", "foreign", "cmd_nan", "foreign_cmd"]
    for i in range(n):
        k = kinds[i % len(kinds)]
        if k == "random":
            d = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280)))
        elif k == "truncated":
            f = good.pack(enc)
            d = f[:rng.randint(1, len(f) - 1)]
        elif k == "crc":
            f = bytearray(good.pack(enc))
            f[rng.randint(10, len(f) - 1)] ^= 1 << rng.randint(0, 7)
            d = bytes(f)
        elif k == "nan":
            d = apm.MAVLink_set_attitude_target_message(0, 1, 1, 128, [0, 0, 0, 0], math.nan, 0, math.inf, 0.5).pack(enc)
        elif k == "range":
            d = apm.MAVLink_set_attitude_target_message(0, 1, 1, 128, [0, 0, 0, 0], 0, 0, 0, 7.5).pack(enc)
        elif k == "mask":
            d = apm.MAVLink_set_attitude_target_message(0, 1, 1, 0, [0, 0, 0, 0], 0, 0, 0, 0.9).pack(enc)
        elif k == "unknown":
            f = bytearray(apm.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3).pack(enc))
            f[7:10] = (0xF0F0F0).to_bytes(3, "little")      # a message id nobody defines
            d = bytes(f)
        elif k == "foreign":
            d = apm.MAVLink_set_attitude_target_message(0, 42, 1, 128, [0, 0, 0, 0], 3, 3, 3, 1.0).pack(enc)
        elif k == "cmd_nan":
            d = apm.MAVLink_command_long_message(1, 1, 400, 0, math.nan, 0, 0, 0, 0, 0, 0).pack(enc)
        else:
            d = apm.MAVLink_command_long_message(42, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(enc)
        out.append(d)
    return out


def test_fuzz_ten_thousand_malformed_datagrams_while_flying(tmp_path, client):
    truth = tmp_path / "fuzz.csv"
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--connect", "udpin:127.0.0.1:0",
                        "--position", "0,0,-2", "--truth-log", str(truth), "--duration", "9")
    fuzz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        port = plant.local_port("udpin")
        assert client.heartbeat() is not None
        client.stream(0.5)
        datagrams = malformed_datagrams(12_000)
        t0 = time.monotonic()
        sent = 0
        next_batch = next_sp = time.monotonic()
        while sent < len(datagrams):            # 30 datagrams every 10 ms (3000/s), setpoints at 50 Hz
            now = time.monotonic()
            if now >= next_batch:
                for d in datagrams[sent:sent + 30]:
                    fuzz.sendto(d, ("127.0.0.1", port))
                sent += 30
                next_batch += 0.01
            if now >= next_sp:
                client.setpoint()
                next_sp += 0.02
            client.poll(0.002)
            time.sleep(0.001)
        t1 = time.monotonic()
        client.stream(1.0)
        t2 = time.monotonic()
        # Telemetry never stopped, during and after the storm.
        assert rates_between(client, t0, t1, "LOCAL_POSITION_NED") > 150
        assert rates_between(client, t1, t2, "LOCAL_POSITION_NED") > 150
        hb = last(client, "HEARTBEAT")
        assert hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == OFFBOARD
        # It said so.
        texts = [m.text for m in of(client.msgs, "STATUSTEXT")]
        assert any(t.startswith("input: bad frames") for t in texts), (texts, plant.stderr())
        assert t1 - t0 > 3.0                     # the storm lasted (a paced, not instantaneous, flood)
        assert any("rejected setpoint" in t for t in texts)
        assert plant.wait(30) == 0
        err = plant.stderr()
        summary = [line for line in err.splitlines() if "stopped at" in line][-1]
        counts = {}
        for part in summary.split(";", 1)[1].split(","):
            name, num = part.strip().rsplit(" ", 1)
            counts[name] = int(num)
        per_kind = len(datagrams) // 10
        assert counts["rejected setpoints"] >= 3 * per_kind        # nan, range, mask
        assert counts["for other ids"] >= 2 * per_kind             # foreign setpoint and disarm
        assert counts["rejected commands"] >= per_kind             # NaN arm
        assert counts["bad frames"] + counts["truncated"] + counts["unknown ids"] >= 3 * per_kind   # truncated, crc, unknown (+ random)
        assert counts["unknown ids"] >= per_kind
        assert sum(counts.values()) >= len(datagrams)
        assert counts["handler errors"] == 0                       # all of it handled by design, no luck
        # The truth stayed sane: it hovered where it started, level, never disarmed.
        rows = truth.read_text().splitlines()[1:]
        for line in rows:
            v = [float(x) for x in line.split(",")[:14]]
            assert all(math.isfinite(x) for x in v)
            assert abs(v[3] + 2.0) < 0.05 and abs(v[1]) < 0.05 and abs(v[2]) < 0.05
            assert abs(v[8]) < 1e-6 and abs(v[9]) < 1e-6        # qx, qy: level
    finally:
        fuzz.close()
        plant.kill()


def test_scenario_start_is_airborne_armed_in_offboard_and_speed_scales_sim_time(tmp_path, client):
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--scenario", "hover",
                        "--speed", "4", "--duration", "20")
    try:
        hb = client.heartbeat()
        assert hb.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == OFFBOARD
        t0 = time.monotonic()
        client.stream(1.5)
        t1 = time.monotonic()
        stamps = [m.time_boot_ms for m, t in zip(client.msgs, client.times)
                  if t0 + 0.2 <= t < t1 and m.get_type() == "LOCAL_POSITION_NED"]
        sim_per_wall = (stamps[-1] - stamps[0]) / 1000.0 / (t1 - t0 - 0.2)
        assert 3.0 < sim_per_wall < 5.0                   # --speed 4
        assert abs(last(client, "LOCAL_POSITION_NED").z + 3.0) < 0.2   # the scenario's 3 m
    finally:
        plant.kill()


def test_lockstep_waits_for_the_answer_and_resends_the_tick(tmp_path, client):
    plant = start_plant(tmp_path, "--connect", f"udpout:127.0.0.1:{client.port}", "--lockstep", "--position", "0,0,-1",
                        "--duration", "10", "--lockstep-timeout", "3")
    try:
        assert client.heartbeat() is not None
        client.wait_for(lambda m: False, 1.2)               # nobody answers: sim time stands still
        lpn = of(client.msgs, "LOCAL_POSITION_NED")
        assert len(lpn) >= 4 and {m.time_boot_ms for m in lpn} == {0}   # tick 0 re-sent every ~0.2 s
        hbs = [m for m in client.msgs if m.get_type() == "HEARTBEAT"]
        assert len(hbs) >= 2                                   # keep-alive while waiting
        # An answer to tick 0 advances exactly one tick (4 ms), then it waits again.
        client.setpoint(time_boot_ms=0)
        m = client.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > 0, 3.0)
        assert m.time_boot_ms == 4
        client.setpoint(time_boot_ms=0)                        # stale for tick 4: dropped
        client.wait_for(lambda m: False, 0.6)
        assert max(m.time_boot_ms for m in of(client.msgs, "LOCAL_POSITION_NED")) == 4
        client.setpoint(time_boot_ms=4)
        m = client.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms > 4, 3.0)
        assert m.time_boot_ms == 8
    finally:
        plant.kill()
