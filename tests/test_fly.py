"""The ``fly`` pilot (companion/tools/pilot.py): its sans-I/O core, and real processes over loopback UDP.

End-to-end tests start ``python -m plant`` in lockstep (``--connect udpin:127.0.0.1:0``: it prints
the port it bound) and ``python -m companion fly --connect udpout:127.0.0.1:PORT``, wait for fly's
exit status, then stop the plant with SIGTERM (it closes its truth log) — killed in a finally block
whatever happens.  Each is checked on the plant's truth log.
"""
import csv
import math
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from procs import REPO, ProcGroup

from companion.tools import pilot as pilot_mod
from companion.tools.pilot import Pilot
from mavlink_msgs.dialect import mavlink, new_encoder
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario


# -- helpers ---------------------------------------------------------------------------------------

def read_truth(path: Path) -> list[dict]:
    with open(path) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def t0_of(fly_out: str) -> float:
    """Vehicle time of scenario t = 0, from fly's summary line."""
    m = re.search(r"t=0 at vehicle ([\d.]+) s", fly_out)
    assert m, fly_out
    return float(m.group(1))


def fly_against_plant(tmp_path: Path, fly_args: list[str], plant_args: list[str], timeout: float = 30.0):
    """Run a lockstep plant and fly against it; (fly rc, fly stdout, fly stderr, truth rows, plant stderr)."""
    truth = tmp_path / "truth.csv"
    with ProcGroup(tmp_path, kill=True) as procs:
        plant = procs.start("plant", [sys.executable, "-m", "plant", "--lockstep", "--connect", "udpin:127.0.0.1:0",
                                      "--truth-log", str(truth), "--duration", "120", *plant_args])
        port = plant.local_port()
        fly = procs.start("fly", [sys.executable, "-m", "companion", "fly", "--connect", f"udpout:127.0.0.1:{port}",
                                  *fly_args])
        rc = fly.wait(timeout)
        plant.stop()
        return rc, fly.stdout(), fly.stderr(), read_truth(truth), plant.stderr()


SCENARIO = """\
name = "{name}"
description = "fly test"
profile = "paper"
duration = {duration}
noise = 1.0

[initial]
position = [0.0, 0.0, {z0}]

[reference]
amplitude = {amplitude}
omega = {omega}
offset = {offset}
yaw = 0.0
{extra}
"""


def write_scenario(tmp_path: Path, name: str, *, duration=5.0, z0=-3.0, amplitude=(0, 0, 0), omega=(0, 0, 0),
                   offset=(0, 0, -3), extra="") -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(SCENARIO.format(name=name, duration=duration, z0=z0, amplitude=list(amplitude),
                                 omega=list(omega), offset=list(offset), extra=extra))
    return p


# -- end to end ----------------------------------------------------------------------------------

def test_fly_holds_hover_on_bare_plant(tmp_path):
    rc, out, err, rows, perr = fly_against_plant(tmp_path, ["--scenario", "hover"], ["--scenario", "hover"])
    assert rc == 0, (out, err, perr)
    assert "found PX4 autopilot" in err and "OFFBOARD confirmed by HEARTBEAT" in err
    assert re.search(r"hover done: t=5\.00/5 s", out), out
    assert "arm ACCEPTED, mode ACCEPTED" in out
    t0 = t0_of(out)
    flown = [r for r in rows if t0 + 2.0 <= r["t"] <= t0 + 5.0]
    assert len(flown) > 700           # 3 s at 250 Hz, every tick answered (lockstep)
    worst = max(math.dist((r["x"], r["y"], r["z"]), (0.0, 0.0, -3.0)) for r in flown)
    assert worst < 0.03, worst        # noisy telemetry (σ 2 cm) fed raw to the PD: ~6 mm measured
    # Every command was the pilot's, type_mask 128 thrust near hover (paper: 0.45·9.81/36 ≈ 0.123).
    assert all(abs(r["cmd_thrust"] - 0.1226) < 0.05 for r in flown)
    # Lockstep: fly answered every tick from t = 0 (vehicle 0.000 s) on, and none had to be re-sent.
    m = re.search(r"ticks answered (\d+), commands sent (\d+) \(re-sent (\d+)\)", out)
    assert int(m.group(1)) == round((t0 + 5.0) * 250) and m.group(3) == "0", out


def test_fly_tracks_moving_reference(tmp_path):
    scn = write_scenario(tmp_path, "sine", duration=8.0, amplitude=(1.0, 0.0, 0.0), omega=(1.0, 0.0, 0.0))
    rc, out, err, rows, perr = fly_against_plant(tmp_path, ["--scenario", str(scn), "--quiet"],
                                                 ["--scenario", str(scn)])
    assert rc == 0, (out, err, perr)
    assert err == "", err             # --quiet: nothing but warnings and errors
    t0 = t0_of(out)
    ref = load_scenario(str(scn)).reference
    errs = [math.dist((r["x"], r["y"], r["z"]), ref.position(r["t"] - t0)) for r in rows
            if t0 + 3.0 <= r["t"] <= t0 + 8.0]
    assert len(errs) > 1200
    # 1 m, 1 rad/s sinusoid (1 m/s, 1 m/s² peak) with feed-forward: a few cm of rate-loop lag.
    assert max(errs) < 0.04, max(errs)      # measured 1.6 cm
    xs = [r["x"] for r in rows if r["t"] >= t0 + 3.0]
    assert max(xs) > 0.9 and min(xs) < -0.9


def test_fly_arms_and_takes_off_from_the_ground(tmp_path):
    scn = write_scenario(tmp_path, "takeoff", duration=6.0, z0=0.0, offset=(0.0, 0.0, -1.0))
    # No plant scenario: disarmed on the ground plane, in AUTO.LOITER.
    rc, out, err, rows, perr = fly_against_plant(tmp_path, ["--scenario", str(scn)], [])
    assert rc == 0, (out, err, perr)
    assert "disarmed" in err.split("found PX4 autopilot", 1)[1].splitlines()[0]
    assert "armed (COMMAND_ACK ACCEPTED)" in err and "OFFBOARD confirmed" in err
    assert "armed" in perr            # the plant's own STATUSTEXT/stderr line
    t0 = t0_of(out)
    # On the ground through the pre-stream (1 s of vehicle time: armed, not yet OFFBOARD); the
    # pre-roll (hold r_d(0)) lifts it off once OFFBOARD is ACKed, before the HEARTBEAT confirms it.
    liftoff = next(r["t"] for r in rows if r["z"] < 0.0)
    assert pilot_mod.PRESTREAM_S <= liftoff <= t0
    end = [r for r in rows if t0 + 5.0 <= r["t"] <= t0 + 6.0]
    assert end and all(abs(r["z"] + 1.0) < 0.05 for r in end), end[-1]


def test_fly_no_vehicle_exits_nonzero(tmp_path):
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # a port nobody answers on
    silent.bind(("127.0.0.1", 0))
    try:
        port = silent.getsockname()[1]
        t = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "companion", "fly", "--connect", f"udpout:127.0.0.1:{port}",
                            "--scenario", "hover", "--connect-timeout", "1.5"],
                           cwd=REPO, capture_output=True, text=True, timeout=20)
        took = time.monotonic() - t
        assert r.returncode == 1, (r.stdout, r.stderr)
        assert "no HEARTBEAT from an autopilot (system 1, component 1) within 1.5 s" in r.stderr
        assert 1.5 <= took < 10
        # It did announce itself meanwhile: MAVSDK's ids, a GCS heartbeat.
        silent.settimeout(0.1)
        data, _ = silent.recvfrom(2048)
        p = mavlink.MAVLink(None)
        msgs = p.parse_buffer(data)
        assert msgs[0].get_type() == "HEARTBEAT" and msgs[0].type == mavlink.MAV_TYPE_GCS
        assert (msgs[0].get_srcSystem(), msgs[0].get_srcComponent()) == (245, 190)
    finally:
        silent.close()


def test_fly_ctrl_c_is_130():
    # SIGINT restored to default in the child: a shell's background job may inherit it ignored.
    p = subprocess.Popen([sys.executable, "-m", "companion", "fly", "--connect", "udpout:127.0.0.1:9",
                          "--scenario", "hover"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        time.sleep(1.0)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=10)
        assert p.returncode == 130 and "fly: interrupted" in err, err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)


def test_fly_bad_scenario_is_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "companion", "fly", "--scenario", str(tmp_path / "nope.toml")],
                       cwd=REPO, capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "no such file" in r.stderr


# -- the sans-I/O core, driven directly ----------------------------------------------------------

class Vehicle:
    """Encodes messages as system 1 (component 1 or 191) and decodes them, as the link would."""

    def __init__(self):
        self.enc = {c: new_encoder(1, c) for c in (1, 191)}
        self.parser = mavlink.MAVLink(None)

    def msg(self, m, comp: int = 1):
        return self.parser.parse_buffer(m.pack(self.enc[comp]))[0]

    def heartbeat(self, autopilot=mavlink.MAV_AUTOPILOT_PX4, armed=True, custom_mode=4 << 16 | 3 << 24):
        base = 1 | (128 if armed else 0)
        return self.msg(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, autopilot, base,
                                                          custom_mode, 4, 3))

    def tick(self, ms: int, z: float = -3.0):
        return [self.msg(mavlink.MAVLink_attitude_message(ms, 0, 0, 0, 0, 0, 0)),
                self.msg(mavlink.MAVLink_local_position_ned_message(ms, 0, 0, z, 0, 0, 0))]

    def ack(self, command: int, result: int):
        return self.msg(mavlink.MAVLink_command_ack_message(command, result, 0, 0, 245, 190))


def drive(p: Pilot, msgs, now: float):
    for m in msgs:
        p.handle(m, now)
    return p.poll(now)


def types(out):
    return [m.get_type() for m in out]


def make(scn="hover", **kw) -> Pilot:
    s = load_scenario(scn)
    return Pilot(s, load_profile(s.profile), **kw)


def test_core_sequence_ardupilot_guid_options_guided_arm_takeoff_then_fly():
    """ArduCopter: thrust must be throttle (GUID_OPTIONS bit 3), GUIDED, arm, NAV_TAKEOFF, climb —
    and no attitude target before it is flying (one during the takeoff would abort it)."""
    v, p = Vehicle(), make()
    out = drive(p, [v.heartbeat(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, armed=False, custom_mode=5)], 0.0)
    assert types(out) == ["HEARTBEAT", "PARAM_SET"] and out[1].param_value == 8.0 and out[1].target_component == 1
    assert types(drive(p, v.tick(0, z=0.0), 0.1)) == []          # no setpoint on the ground
    pv = v.msg(mavlink.MAVLink_param_value_message(b"GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_INT32, 1, 0))
    out = drive(p, [pv] + v.tick(4, z=0.0), 0.2)
    assert types(out) == ["COMMAND_LONG"] and (out[0].command, out[0].param1, out[0].param2) == (176, 1, 4)
    out = drive(p, [v.ack(176, mavlink.MAV_RESULT_ACCEPTED)] + v.tick(8, z=0.0), 0.3)
    assert types(out) == ["COMMAND_LONG"] and (out[0].command, out[0].param1) == (400, 1.0)
    out = drive(p, [v.ack(400, mavlink.MAV_RESULT_ACCEPTED)] + v.tick(12, z=0.0), 0.4)
    assert types(out) == ["COMMAND_LONG"] and out[0].command == 22 and out[0].param7 == 3.0   # hover at 3 m
    out = drive(p, [v.ack(22, mavlink.MAV_RESULT_ACCEPTED)] + v.tick(16, z=-1.0), 0.5)
    assert "SET_ATTITUDE_TARGET" not in types(out) and p.phase == pilot_mod.AP_CLIMB
    out = drive(p, v.tick(20, z=-2.8), 0.6)
    assert p.phase == pilot_mod.FLYING
    out = drive(p, v.tick(24, z=-2.8), 0.7)
    assert types(out) == ["SET_ATTITUDE_TARGET"] and p.t0_ms == 24


def test_core_sequence_ardupilot_without_guid_options_bit_fails_clearly():
    v, p = Vehicle(), make()
    drive(p, [v.heartbeat(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, armed=False, custom_mode=5)], 0.0)
    pv = v.msg(mavlink.MAVLink_param_value_message(b"GUID_OPTIONS", 0.0, mavlink.MAV_PARAM_TYPE_INT32, 1, 0))
    for k in range(10):
        drive(p, [pv] + v.tick(4 * k, z=0.0), 0.6 * k)
    assert p.finished and "climb rate" in p.failed and "GUID_OPTIONS 8" in p.failed


def test_core_sequence_px4_modes():
    for ap, p2, p1_armed in ((mavlink.MAV_AUTOPILOT_PX4, 6, 129),):
        v, p = Vehicle(), make()
        assert types(drive(p, [], 0.0)) == ["HEARTBEAT"]
        drive(p, [v.heartbeat(ap, armed=False, custom_mode=0)], 0.1)
        out = drive(p, v.tick(0), 0.2)
        assert types(out) == ["SET_ATTITUDE_TARGET", "COMMAND_LONG"]    # a setpoint first, then arm
        sp, arm = out
        assert sp.type_mask == 128 and list(sp.q) == [0, 0, 0, 0] and sp.time_boot_ms == 0
        assert (arm.command, arm.param1, arm.target_system, arm.target_component) == (400, 1.0, 1, 1)
        out = drive(p, [v.ack(400, mavlink.MAV_RESULT_ACCEPTED)] + v.tick(4), 0.3)
        assert types(out) == ["SET_ATTITUDE_TARGET"]
        ms, now = 4, 0.3
        while "COMMAND_LONG" not in types(out) and ms < 2000:     # PRESTREAM_S of vehicle time first
            ms += 4
            now += 0.004
            out = drive(p, v.tick(ms), now)
        assert ms >= 1000
        mode = out[-1]
        assert (mode.command, mode.param1, mode.param2) == (176, p1_armed, p2)
        drive(p, [v.ack(176, mavlink.MAV_RESULT_ACCEPTED)], now)
        offb = 6 << 16 if ap == mavlink.MAV_AUTOPILOT_PX4 else 4
        drive(p, [v.heartbeat(ap, armed=True, custom_mode=offb)], now)
        assert p.phase == pilot_mod.FLYING and p.t0_ms is None
        drive(p, v.tick(ms + 4), now)
        assert p.t0_ms == ms + 4


def test_core_arming_denied_prints_result():
    v, p = Vehicle(), make()
    drive(p, [v.heartbeat(armed=False, custom_mode=0)], 0.0)
    drive(p, v.tick(0), 0.0)
    drive(p, [v.ack(400, mavlink.MAV_RESULT_DENIED)], 0.1)
    assert p.finished and p.exit_code == 1 and "arming refused: COMMAND_ACK DENIED" in p.failed


def test_core_arming_retries_then_gives_up():
    v, p = Vehicle(), make()
    drive(p, [v.heartbeat(armed=False, custom_mode=0)], 0.0)
    sends = 0
    for k in range(20):
        now = k * 0.25
        sends += types(drive(p, v.tick(4 * k), now)).count("COMMAND_LONG")
        if p.finished:
            break
    assert sends == 4 and "no COMMAND_ACK after 4 tries" in p.failed


def test_core_rate_gating_and_lockstep_resend():
    v, p = Vehicle(), make(rate_hz=50.0)
    drive(p, [v.heartbeat()], 0.0)
    sent = [ms for ms in range(0, 184, 4) if "SET_ATTITUDE_TARGET" in types(drive(p, v.tick(ms), 0.0))]
    assert sent == [0, 20, 40, 60, 80, 100, 120, 140, 160, 180]
    # The same tick again (a lockstep plant re-sending): the same command again.
    out = drive(p, v.tick(180), 0.0)
    assert [m.time_boot_ms for m in out if m.get_type() == "SET_ATTITUDE_TARGET"] == [180]
    assert p.resent == 1


def test_core_events_param_set_retry_and_echo(tmp_path):
    extra = '[[event]]\nt = 0.5\nset = { QS_A = 1.25, QS_B = 0.9 }\n'
    s = load_scenario(str(write_scenario(tmp_path, "ev", extra=extra)))
    v, p = Vehicle(), Pilot(s, load_profile("paper"))
    drive(p, [v.heartbeat(custom_mode=6 << 16)], 0.0)
    drive(p, v.tick(0), 0.0)                       # the first setpoint, then the arm command
    drive(p, [v.ack(400, 0)], 0.0)
    ms = 0
    while p.phase != pilot_mod.MODE and ms < 2000:
        ms += 4
        drive(p, v.tick(ms), 0.0)
    drive(p, [v.ack(176, 0)], 0.0)
    assert p.phase == pilot_mod.CONFIRM
    drive(p, [v.heartbeat(custom_mode=6 << 16)], 0.0)
    t0, out = ms + 4, []
    for ms in range(t0, t0 + 600, 4):
        out = drive(p, v.tick(ms), 0.0)
        if "PARAM_SET" in types(out):
            break
    assert (ms - t0) / 1000 == pytest.approx(0.5)
    assert types(out) == ["PARAM_SET", "PARAM_SET", "SET_ATTITUDE_TARGET"]   # before the tick's setpoint
    a = out[0]
    assert (a.target_system, a.target_component, a.param_value) == (1, 191, pytest.approx(1.25))
    # QS_A echoes back from the companion; QS_B never does: 3 tries in all, then one warning.
    p.handle(v.msg(mavlink.MAVLink_param_value_message(b"QS_A", 1.25, 9, 2, 0), comp=191), 0.1)
    retries = []
    for k in range(1, 8):
        ms += 4
        retries += [pid for pid in (getattr(m, "param_id", None) for m in drive(p, v.tick(ms), 0.5 * k)) if pid]
    assert retries == ["QS_B", "QS_B"]
    warns = [t for kind, t in p.pop_notes() if kind == "warn"]
    assert len(warns) == 1 and "QS_B" in warns[0] and not p.finished


def test_core_telemetry_loss_and_done():
    v, p = Vehicle(), make(duration=0.1, telemetry_timeout=3.0)
    drive(p, [v.heartbeat()], 0.0)
    drive(p, v.tick(0), 0.0)
    drive(p, [], 2.9)
    assert not p.finished
    drive(p, [], 3.2)
    assert p.finished and "telemetry lost" in p.failed and p.exit_code == 1
