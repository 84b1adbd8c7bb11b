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
import threading
import time
from pathlib import Path

import pytest
from procs import REPO, ProcGroup, free_udp_port
from pymavlink.dialects.v20 import ardupilotmega as apm

from companion.cli import build_parser
from companion.tools import pilot as pilot_mod
from companion.tools.metrics import barrier_figures
from companion.tools.metrics import read_truth as truth_columns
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
noise = {noise}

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
                   offset=(0, 0, -3), extra="", noise=1.0) -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(SCENARIO.format(name=name, duration=duration, z0=z0, amplitude=list(amplitude),
                                 omega=list(omega), offset=list(offset), extra=extra, noise=noise))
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
    r = subprocess.run([sys.executable, "-m", "companion", "fly", "--scenario", "hover", "--safe-tolerance", "-1"],
                       cwd=REPO, capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "--safe-tolerance takes a number >= 0" in r.stderr


def test_fly_help_states_the_exit_codes_and_the_default_tolerance():
    fly = build_parser()._subparsers._group_actions[0].choices["fly"]
    assert f"\n  {pilot_mod.EXIT_UNSAFE}    the flight left the scenario's safe set" in fly.epilog
    assert f"{pilot_mod.NOISE_SIGMAS:g} sigma" in fly.epilog
    assert fly.parse_args(["--scenario", "hover"]).safe_tolerance == pilot_mod.SAFE_TOLERANCE


# -- against a scripted fake ArduPilot over real UDP ---------------------------------------------

class FakeArduPilot:
    """ArduCopter as far as fly's sequence goes, scripted with plain pymavlink on a real UDP socket (a thread in
    the test): HEARTBEAT (autopilot ARDUPILOTMEGA, 2 Hz) in STABILIZE, ATTITUDE + LOCAL_POSITION_NED at 20 Hz on
    the ground; "ArduPilot Ready" ``ready_after`` s after fly's first packet, which resets the mode to STABILIZE
    (as ArduCopter V4.8.0-dev does); before it, arming is refused; DO_SET_MODE is always accepted (disarmed,
    ArduCopter switches to any mode); GUID_OPTIONS echoed; NAV_TAKEOFF refused with MAV_RESULT_FAILED forever,
    with a STATUSTEXT.  Everything received is kept with the vehicle's mode and arming at that moment."""

    REFUSAL = "Takeoff: fake vehicle refuses"

    def __init__(self, ready_after: float = 1.5):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.mav = apm.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = apm.MAVLink(None)
        self.ready_after = ready_after
        self.mode, self.armed, self.ready_at = 0, False, None
        self.peer, self.contact = None, None
        self.received: list[tuple[float, object, int, bool]] = []   # (wall s since contact, msg, mode, armed)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)
        self.sock.close()

    def commands(self):
        return [(t, m.command, mode, armed) for t, m, mode, armed in self.received if m.get_type() == "COMMAND_LONG"]

    def _send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.peer)

    def _handle(self, m, now: float) -> None:
        self.received.append((now - self.contact, m, self.mode, self.armed))
        kind = m.get_type()
        if kind == "PARAM_SET":
            self._send(apm.MAVLink_param_value_message(m.param_id.encode(), m.param_value, m.param_type, 1, 0))
        elif kind == "COMMAND_LONG":
            result = apm.MAV_RESULT_ACCEPTED
            if m.command == apm.MAV_CMD_DO_SET_MODE:
                self.mode = int(m.param2)
            elif m.command == apm.MAV_CMD_COMPONENT_ARM_DISARM:
                if self.ready_at is None:
                    result = apm.MAV_RESULT_FAILED
                    self._send(apm.MAVLink_statustext_message(apm.MAV_SEVERITY_CRITICAL, b"PreArm: not ready", 0, 0))
                else:
                    self.armed = m.param1 == 1.0
            elif m.command == apm.MAV_CMD_NAV_TAKEOFF:
                result = apm.MAV_RESULT_FAILED
                self._send(apm.MAVLink_statustext_message(apm.MAV_SEVERITY_WARNING, self.REFUSAL.encode(), 0, 0))
            self._send(apm.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _run(self) -> None:
        boot = time.monotonic()
        next_hb = next_tlm = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                data, addr = self.sock.recvfrom(4096)
                if self.peer is None:
                    self.peer, self.contact = addr, now
                for m in self.parser.parse_buffer(data) or []:
                    self._handle(m, now)
            except (socket.timeout, BlockingIOError):
                pass
            if self.peer is None:
                continue
            if self.ready_at is None and now - self.contact >= self.ready_after:
                self.ready_at, self.mode = now - self.contact, 0      # "ArduPilot Ready" resets to STABILIZE
                self._send(apm.MAVLink_statustext_message(apm.MAV_SEVERITY_INFO, b"ArduPilot Ready", 0, 0))
            if now >= next_hb:
                next_hb = now + 0.5
                base = apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (apm.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self._send(apm.MAVLink_heartbeat_message(apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                                         self.mode, apm.MAV_STATE_STANDBY, 3))
            if now >= next_tlm:
                next_tlm = now + 0.05
                ms = int((now - boot) * 1000)
                self._send(apm.MAVLink_attitude_message(ms, 0, 0, 0, 0, 0, 0))
                self._send(apm.MAVLink_local_position_ned_message(ms, 0, 0, 0, 0, 0, 0))


def test_fly_waits_for_ardupilot_ready_keeps_guided_and_gives_up_on_a_refused_takeoff(tmp_path):
    with FakeArduPilot(ready_after=1.5) as fake, ProcGroup(tmp_path, kill=True) as procs:
        fly = procs.start("fly", [sys.executable, "-m", "companion", "fly", "--connect", f"udpout:127.0.0.1:{fake.port}",
                                  "--scenario", "hover"])
        rc = fly.wait(40)
        out, err = fly.stdout(), fly.stderr()
    assert rc == 1, (out, err)
    assert fake.ready_at is not None
    cmds = fake.commands()
    # Nothing before Ready (it would be reset), then GUIDED once, arming once, and NAV_TAKEOFF exactly
    # TAKEOFF_TRIES times, each in GUIDED and armed: GUIDED survived "ArduPilot Ready".
    assert [c for _, c, _, _ in cmds] == [176, 400] + [22] * pilot_mod.TAKEOFF_TRIES, cmds
    assert cmds[0][0] >= fake.ready_at
    takeoffs = [(t, mode, armed) for t, c, mode, armed in cmds if c == 22]
    assert all(mode == 4 and armed for _, mode, armed in takeoffs), takeoffs
    assert takeoffs[-1][0] - takeoffs[0][0] <= 10.0
    assert not [m for _, m, _, _ in fake.received if m.get_type() == "SET_ATTITUDE_TARGET"]   # never flying
    assert "fly: ready ('ArduPilot Ready')" in err and "GUIDED confirmed by HEARTBEAT" in err
    error = next(line for line in err.splitlines() if line.startswith("fly: error:"))
    assert f"NAV_TAKEOFF refused: {pilot_mod.TAKEOFF_TRIES} sends" in error and "last COMMAND_ACK FAILED" in error
    assert FakeArduPilot.REFUSAL in error


# -- the verdict: the same flight without and with the companion ----------------------------------

LEAVE_X = """\
name = "leave-x"
description = "a 2 m sweep in x against a 1 m lateral position barrier"
profile = "paper"
duration = 6.0
noise = 1.0

[initial]
position = [0.0, 0.0, -3.0]

[reference]
amplitude = [2.0, 0.0, 0.0]
omega = [1.0, 0.0, 0.0]
offset = [0.0, 0.0, -3.0]
yaw = 0.0

[[barrier]]
kind = "lateral_position"
center = [0.0, 0.0]
limit = [1.0, 1.0]

# Without it the companion lost this flight (HEAD 7b19d85: 16 rad/s roll commands at 4 s, a tumble, the ground).
[[barrier]]
kind = "tilt"
center = [0.0]
limit = [0.6]
"""


def test_fly_exit_3_when_the_bare_plant_leaves_the_set_and_0_through_the_companion(tmp_path):
    """Noisy telemetry (σ 2 cm): the judge's tolerance must hold a guarded flight and still catch a bare one."""
    scn_path = tmp_path / "leave-x.toml"
    scn_path.write_text(LEAVE_X)
    scn = load_scenario(str(scn_path))
    runs = {}
    for guarded in (False, True):
        d = tmp_path / ("guarded" if guarded else "bare")
        d.mkdir()
        truth = d / "truth.csv"
        with ProcGroup(d, kill=True) as procs:
            plant = procs.start("plant", [sys.executable, "-m", "plant", "--scenario", str(scn_path), "--lockstep",
                                          "--connect", "udpin:127.0.0.1:0", "--truth-log", str(truth),
                                          "--duration", "60"])
            target = f"udpout:127.0.0.1:{plant.local_port()}"
            if guarded:
                pc = free_udp_port()
                procs.start("companion", [sys.executable, "-m", "companion", "run", "--vehicle", target,
                                          "--commander", f"udpout:127.0.0.1:{pc}", "--gcs", "none",
                                          "--scenario", str(scn_path), "--lockstep-wait", "0.5", "--quiet"])
                time.sleep(0.3)                   # bound before the pilot's first packet (as the demo does)
                target = f"udpin:127.0.0.1:{pc}"
            fly = procs.start("fly", [sys.executable, "-m", "companion", "fly", "--connect", target,
                                      "--scenario", str(scn_path), "--quiet"])
            rc = fly.wait(60)
            plant.stop()
            runs[guarded] = rc, fly.stdout(), fly.stderr(), truth_columns(truth)
    # The truth first (an independent check of what fly says): bare ~1 m outside, guarded within a centimetre.
    excess = {g: next(f.excess for f in barrier_figures(scn, load_profile("paper"), r[3]) if f.kind == "lateral_position")
              for g, r in runs.items()}
    assert excess[False] > 0.5 and excess[True] < 0.01, excess
    rc, out, err, _ = runs[False]
    assert rc == pilot_mod.EXIT_UNSAFE, (out, err)
    tel = float(re.search(r"lateral_position ([+-][\d.]+) m \(tol ([\d.]+)\) LEFT", out).group(1))
    assert tel == pytest.approx(excess[False], abs=0.1)      # telemetry ≈ truth + noise
    assert "fly: UNSAFE: left the safe set on telemetry: lateral_position by" in err
    rc, out, err, _ = runs[True]
    assert rc == 0, (out, err)
    assert re.search(r"lateral_position [+-][\d.]+ m \(tol 0\.170\)(?! LEFT)", out), out


# -- the sans-I/O core, driven directly ----------------------------------------------------------

class Vehicle:
    """Encodes messages as system 1 (component 1 or 191) and decodes them, as the link would."""

    def __init__(self):
        self.enc = {c: new_encoder(1, c) for c in (1, 191)}
        self.parser = mavlink.MAVLink(None)

    def msg(self, m, comp: int = 1):
        return self.parser.parse_buffer(m.pack(self.enc[comp]))[0]

    def heartbeat(self, autopilot=mavlink.MAV_AUTOPILOT_PX4, armed=True, custom_mode=4 << 16 | 3 << 24,
                  status=mavlink.MAV_STATE_ACTIVE):
        base = 1 | (128 if armed else 0)
        return self.msg(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, autopilot, base,
                                                          custom_mode, status, 3))

    def text(self, text: str, chunk_id: int = 0, seq: int = 0):
        return self.msg(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, text.encode(), chunk_id, seq))

    def tick(self, ms: int, z: float = -3.0, vx: float = 0.0, roll: float = 0.0):
        return [self.msg(mavlink.MAVLink_attitude_message(ms, roll, 0, 0, 0, 0, 0)),
                self.msg(mavlink.MAVLink_local_position_ned_message(ms, 0, 0, z, vx, 0, 0))]

    def ack(self, command: int, result: int):
        return self.msg(mavlink.MAVLink_command_ack_message(command, result, 0, 0, 245, 190))


def drive(p: Pilot, msgs, now: float):
    for m in msgs:
        p.handle(m, now)
    return p.poll(now)


def types(out):
    return [m.get_type() for m in out]


def sent(out):
    """What was sent but the pilot's own 1 Hz HEARTBEAT."""
    return [t for t in types(out) if t != "HEARTBEAT"]


def make(scn="hover", **kw) -> Pilot:
    s = load_scenario(scn)
    return Pilot(s, load_profile(s.profile), **kw)


AP = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
STABILIZE, GUIDED = 0, 4


def ap_heartbeat(v, armed=False, mode=STABILIZE, status=mavlink.MAV_STATE_STANDBY):
    return v.heartbeat(AP, armed=armed, custom_mode=mode, status=status)


def ap_to_guided(v, p, ms=0, now=0.0):
    """Drive an ArduPilot pilot through Ready and GUID_OPTIONS to its DO_SET_MODE; (ms, now, that command)."""
    drive(p, [ap_heartbeat(v), v.text("ArduPilot Ready")], now)
    pv = v.msg(mavlink.MAVLink_param_value_message(b"GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_INT32, 1, 0))
    out = drive(p, [pv] + v.tick(ms + 4, z=0.0), now + 0.1)
    assert types(out) == ["COMMAND_LONG"] and (out[0].command, out[0].param2) == (176, GUIDED), types(out)
    return ms + 4, now + 0.1, out[0]


def ap_to_armed(v, p):
    """... then GUIDED ACKed and shown, armed (the arm ACKed); (ms, now)."""
    ms, now, _ = ap_to_guided(v, p)
    drive(p, [v.ack(176, 0)], now)
    out = drive(p, [ap_heartbeat(v, mode=GUIDED)], now)
    assert sent(out) == ["COMMAND_LONG"] and out[-1].command == 400
    drive(p, [v.ack(400, 0)], now)
    return ms, now


def test_core_sequence_ardupilot_ready_guid_options_guided_confirmed_arm_takeoff_then_fly():
    """ArduCopter: "ArduPilot Ready" first (it resets the mode), thrust as throttle (GUID_OPTIONS bit 3), GUIDED
    confirmed by HEARTBEAT, arm, GUIDED still shown after arming, NAV_TAKEOFF, climb — and no attitude target
    before it is flying (one during the takeoff would abort it)."""
    v, p = Vehicle(), make()
    out = drive(p, [ap_heartbeat(v)], 0.0)
    assert types(out) == ["HEARTBEAT"] and p.phase == pilot_mod.AP_READY       # STANDBY is not ready yet
    assert sent(drive(p, v.tick(0, z=0.0), 1.0)) == []
    out = drive(p, [v.text("ArduPilot Ready")], 1.1)
    assert sent(out) == ["PARAM_SET"] and out[0].param_value == 8.0 and out[0].target_component == 1
    pv = v.msg(mavlink.MAVLink_param_value_message(b"GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_INT32, 1, 0))
    out = drive(p, [pv] + v.tick(4, z=0.0), 1.2)
    assert types(out) == ["COMMAND_LONG"] and (out[0].command, out[0].param1, out[0].param2) == (176, 1, 4)
    # ACCEPTED is not enough: a HEARTBEAT after it must show GUIDED before arming.
    assert types(drive(p, [v.ack(176, mavlink.MAV_RESULT_ACCEPTED)] + v.tick(8, z=0.0), 1.3)) == []
    assert types(drive(p, [ap_heartbeat(v, mode=STABILIZE)], 1.4)) == []
    out = drive(p, [ap_heartbeat(v, mode=GUIDED)], 1.5)
    assert types(out) == ["COMMAND_LONG"] and (out[0].command, out[0].param1) == (400, 1.0)
    assert types(drive(p, [v.ack(400, mavlink.MAV_RESULT_ACCEPTED)] + v.tick(12, z=0.0), 1.6)) == []
    out = drive(p, [ap_heartbeat(v, armed=True, mode=GUIDED, status=mavlink.MAV_STATE_ACTIVE)], 1.7)
    assert types(out) == ["COMMAND_LONG"] and out[0].command == 22 and out[0].param7 == 3.0   # hover at 3 m
    out = drive(p, [v.ack(22, mavlink.MAV_RESULT_ACCEPTED)] + v.tick(16, z=-1.0), 1.8)
    assert "SET_ATTITUDE_TARGET" not in types(out) and p.phase == pilot_mod.AP_CLIMB
    out = drive(p, v.tick(20, z=-2.8), 1.9)
    assert p.phase == pilot_mod.FLYING
    out = drive(p, v.tick(24, z=-2.8), 2.0)
    assert sent(out) == ["SET_ATTITUDE_TARGET"] and p.t0_ms == 24


@pytest.mark.parametrize("texts", [["APM: ArduPilot Ready"], ["ArduPilot Re", "ady"], ["ARDUPILOT  READY."],
                                   [("x" * 38 + "ArduPilot Re", 7, 0), ("ady", 7, 1)]],
                         ids=["prefixed", "split", "case-and-spacing", "mavlink2-chunks"])
def test_core_ardupilot_ready_matched_split_or_prefixed(texts):
    v, p = Vehicle(), make()
    drive(p, [ap_heartbeat(v)], 0.0)
    msgs = [v.text(*t) if isinstance(t, tuple) else v.text(t) for t in texts]
    for m in msgs[:-1]:
        drive(p, [m], 0.1)
        assert not p.ardupilot_ready
    out = drive(p, [msgs[-1]], 0.2)
    assert p.ardupilot_ready and types(out) == ["PARAM_SET"]


def test_core_ardupilot_ready_missed_then_standby_after_the_grace():
    """fly started after the vehicle booted: no "ArduPilot Ready" will come; a STANDBY HEARTBEAT after the
    grace period counts, and nothing is sent before it."""
    v, p = Vehicle(), make(ready_grace=5.0)
    for k in range(10):
        assert sent(drive(p, [ap_heartbeat(v, status=mavlink.MAV_STATE_BOOT)] + v.tick(500 * k, z=0.0), 0.5 * k)) == []
    assert sent(drive(p, [ap_heartbeat(v, status=mavlink.MAV_STATE_BOOT)], 5.5)) == []     # still booting
    out = drive(p, [ap_heartbeat(v, status=mavlink.MAV_STATE_STANDBY)], 5.6)
    assert sent(out) == ["PARAM_SET"]
    assert any("no 'ArduPilot Ready' within 5 s" in t for _, t in p.pop_notes())


def test_core_ardupilot_never_ready_fails():
    v, p = Vehicle(), make(ready_grace=5.0, connect_timeout=2.0)
    for k in range(15):
        drive(p, [ap_heartbeat(v, status=mavlink.MAV_STATE_CALIBRATING)] + v.tick(500 * k, z=0.0), 0.5 * k)
    assert p.finished and p.exit_code == 1 and "ArduPilot not ready" in p.failed and "CALIBRATING" in p.failed


def test_core_ardupilot_mode_reset_after_arming_is_set_again_bounded():
    """A late "ArduPilot Ready" resets the mode after fly confirmed GUIDED and armed: the HEARTBEAT after
    arming shows STABILIZE, so DO_SET_MODE GUIDED goes again, then NAV_TAKEOFF without arming again.  A vehicle
    that keeps resetting it gets at most MODE_TRIES re-sends, then a failure that says so."""
    v, p = Vehicle(), make()
    ms, now = ap_to_armed(v, p)
    out = drive(p, [ap_heartbeat(v, armed=True, mode=STABILIZE)], now + 0.5)
    assert sent(out) == ["COMMAND_LONG"] and (out[-1].command, out[-1].param2) == (176, GUIDED)
    drive(p, [v.ack(176, 0)], now + 0.6)
    out = drive(p, [ap_heartbeat(v, armed=True, mode=GUIDED)], now + 0.7)
    assert sent(out) == ["COMMAND_LONG"] and out[-1].command == 22

    # Scripted: every NAV_TAKEOFF is refused and the mode falls back to STABILIZE with it.
    v, p = Vehicle(), make()
    ms, now = ap_to_armed(v, p)
    mode, inbox, commands = STABILIZE, [], []
    for k in range(400):
        now += 0.1
        ms += 100
        hb = [ap_heartbeat(v, armed=True, mode=mode, status=mavlink.MAV_STATE_ACTIVE)] if k % 5 == 0 else []
        out = drive(p, inbox + hb + v.tick(ms, z=0.0), now)
        inbox = []
        for m in out:
            if m.get_type() == "COMMAND_LONG":
                commands.append(m.command)
                ok = m.command != 22
                mode = GUIDED if m.command == 176 else STABILIZE if m.command == 22 else mode
                inbox.append(v.ack(m.command, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED))
        if p.finished:
            break
    assert p.finished and f"after {pilot_mod.MODE_TRIES} DO_SET_MODE GUIDED re-sends" in p.failed, p.failed
    # Armed all along: never asked to arm again; each reset found by the HEARTBEAT after a refused takeoff.
    assert commands == [176, 22] * pilot_mod.MODE_TRIES


def test_core_ardupilot_takeoff_refused_is_bounded_and_says_why():
    v, p = Vehicle(), make()
    ms, now = ap_to_armed(v, p)
    takeoffs = []
    msgs = [ap_heartbeat(v, armed=True, mode=GUIDED), v.text("Takeoff: bad EKF (fake)")]
    while not p.finished and now < 60.0:
        now += 0.1
        ms += 100
        out = drive(p, msgs + v.tick(ms, z=0.0), now)
        msgs = []
        takeoffs += [now for m in out if m.get_type() == "COMMAND_LONG" and m.command == 22]
        if takeoffs and takeoffs[-1] == now:
            msgs = [v.ack(22, mavlink.MAV_RESULT_FAILED)]      # at once, as ArduCopter does
    assert len(takeoffs) == pilot_mod.TAKEOFF_TRIES
    assert all(b - a >= pilot_mod.TAKEOFF_RETRY_S - 1e-9 for a, b in zip(takeoffs, takeoffs[1:]))
    assert p.exit_code == 1 and "NAV_TAKEOFF refused: 5 sends" in p.failed and "last COMMAND_ACK FAILED" in p.failed
    assert "Takeoff: bad EKF (fake)" in p.failed
    assert now - takeoffs[0] <= 10.0


def test_core_sequence_ardupilot_without_guid_options_bit_fails_clearly():
    v, p = Vehicle(), make()
    drive(p, [ap_heartbeat(v, mode=5), v.text("ArduPilot Ready")], 0.0)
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


# -- the verdict, driven directly -------------------------------------------------------------

VELOCITY_EVENT = """
[[barrier]]
kind = "lateral_velocity"
center = [0.0, 0.0]
limit = [4.0, 2.0]

[[event]]
t = 0.5
set = { QS_LV_LIM1 = 1.0 }
"""


def fly_ticks(p: Pilot, v: Vehicle, samples, msgs_at=None) -> None:
    """Clock "vehicle" (t = time_boot_ms): feed (ms, tick kwargs) until the pilot is done."""
    drive(p, [v.heartbeat(custom_mode=6 << 16)], 0.0)
    for ms, kw in samples:
        drive(p, (msgs_at or {}).get(ms, []) + v.tick(ms, **kw), 0.0)
    assert p.finished, p.phase


@pytest.mark.parametrize("vx_late, left", [(1.04, False), (1.2, True)])
def test_core_verdict_is_the_judge_on_telemetry_after_entry_with_events_replayed(tmp_path, vx_late, left):
    """ẋ = 2 m/s is inside ±4 until the event at t = 0.5 s tightens it to ±1: outside the new set, not counted
    until it enters again (ẋ = 0.5); then ẋ = vx_late is vx_late − 1 outside (on the ẋ axis the r = 4 set's
    nearest point is (1, 0)), judged against 0.05 m/s (noise-free scenario: no noise allowance)."""
    scn = load_scenario(str(write_scenario(tmp_path, "lv", duration=1.5, extra=VELOCITY_EVENT, noise=0.0)))
    v, p = Vehicle(), Pilot(scn, load_profile("paper"), clock="vehicle")
    assert p.judge.tolerance == {"lateral_velocity": pytest.approx(0.05)}
    samples = [(ms, {"vx": 2.0 if ms < 900 else 0.5 if ms < 1100 else vx_late}) for ms in range(0, 1504, 4)]
    fly_ticks(p, v, samples)
    (f,) = p.judge.figures()
    assert f.excess == pytest.approx(vx_late - 1.0, abs=1e-6)
    assert f.entry_times == [pytest.approx(0.9 - 0.5)]          # the second stretch entered at 0.9 s
    assert p.exit_code == (pilot_mod.EXIT_UNSAFE if left else 0)
    assert (" LEFT" in p.summary()) == left and f"lateral_velocity {vx_late - 1:+.3f} m/s (tol 0.050)" in p.summary()


def test_core_verdict_tolerance_grows_with_the_declared_noise():
    p = make("unified")                           # paper profile σ 2 cm / 5 cm/s / 5 mrad, noise 1.0
    tol = p.judge.tolerance
    assert tol["lateral_position"] == pytest.approx(0.05 + pilot_mod.NOISE_SIGMAS * 0.02)
    assert tol["altitude_velocity"] == pytest.approx(0.05 + pilot_mod.NOISE_SIGMAS * 0.05)
    assert tol["tilt"] == pytest.approx(0.05 + pilot_mod.NOISE_SIGMAS * 0.005)
    s = load_scenario("unified")
    assert Pilot(s, load_profile("paper"), safe_tolerance=math.inf).judge.tolerance["tilt"] == math.inf


@pytest.mark.parametrize("evidence", ["ground", "statustext", "disarm"])
def test_core_verdict_hit_the_ground_while_it_should_fly(evidence):
    """Airborne at 3 m (the reference too), then: z ≥ 0 on LOCAL_POSITION_NED, ArduCopter's crash check
    STATUSTEXT, or a HEARTBEAT disarmed — exit 3 at the end of the flight, which still goes on."""
    v, p = Vehicle(), make(duration=1.0, clock="vehicle")
    at = 500
    msgs = {"statustext": {at: [v.text("Crash: Disarming")]},
            "disarm": {at: [v.heartbeat(armed=False, custom_mode=6 << 16)]}}.get(evidence)
    samples = [(ms, {"z": 0.01 if evidence == "ground" and ms >= at else -3.0}) for ms in range(0, 1004, 4)]
    fly_ticks(p, v, samples, msgs)
    assert p.phase == pilot_mod.DONE and p.exit_code == pilot_mod.EXIT_UNSAFE
    (why,) = p.unsafe
    assert {"ground": "hit the ground: LOCAL_POSITION_NED z +0.01 m at t=0.50 s", "statustext": "Crash: Disarming",
            "disarm": "disarmed in flight"}[evidence] in why
    assert why in p.summary()


def test_core_verdict_ground_before_takeoff_and_a_landing_reference_are_not_crashes(tmp_path):
    v, p = Vehicle(), make(duration=1.0, clock="vehicle")
    fly_ticks(p, v, [(ms, {"z": 0.01 if ms < 500 else -3.0}) for ms in range(0, 1004, 4)])   # on the ground first
    assert p.exit_code == 0 and p.unsafe == []
    land = load_scenario(str(write_scenario(tmp_path, "land", duration=1.0, offset=(0, 0, 0))))
    v, p = Vehicle(), Pilot(land, load_profile("paper"), clock="vehicle")
    fly_ticks(p, v, [(ms, {"z": -3.0 if ms < 500 else 0.0}) for ms in range(0, 1004, 4)])   # asked to be there
    assert p.exit_code == 0 and p.unsafe == []


def test_core_ardupilot_guided_lost_before_arming_is_set_again_and_a_refusal_is_retried():
    """Measured beside ArduCopter SITL ×1/×2: GUIDED accepted and shown after "ArduPilot Ready", then the mode
    went back to STABILIZE ~0.2 s later (before arming); fly armed in STABILIZE and gave up at the first
    "Mode change to Guided failed: requires position".  Now the lost mode sends it back to GUIDED before arming,
    and a refused GUIDED is asked again a second later (within the budget) instead of failing."""
    v, p = Vehicle(), make()
    ms, now, _ = ap_to_guided(v, p)
    drive(p, [v.ack(176, mavlink.MAV_RESULT_ACCEPTED)], now)
    out = drive(p, [ap_heartbeat(v, mode=GUIDED)], now + 0.1)
    assert sent(out) == ["COMMAND_LONG"] and out[-1].command == 400          # arming asked
    out = drive(p, [ap_heartbeat(v, mode=STABILIZE)], now + 0.3)             # the reset, before the arm ACK
    assert p.phase == pilot_mod.AP_MODE
    out = drive(p, [v.ack(400, mavlink.MAV_RESULT_FAILED)] + v.tick(ms + 4, z=0.0), now + 0.4)
    assert any(m.get_type() == "COMMAND_LONG" and m.command == 176 for m in out), types(out)   # GUIDED again
    out = drive(p, [v.ack(176, mavlink.MAV_RESULT_FAILED)], now + 0.5)        # "requires position"
    assert p.phase == pilot_mod.AP_MODE, p.failed
    out = drive(p, v.tick(ms + 8, z=0.0), now + 1.6)                           # asked again a second later
    assert any(m.get_type() == "COMMAND_LONG" and m.command == 176 for m in out), types(out)
    drive(p, [v.ack(176, mavlink.MAV_RESULT_ACCEPTED)], now + 1.7)
    out = drive(p, [ap_heartbeat(v, mode=GUIDED)], now + 1.8)
    assert sent(out) == ["COMMAND_LONG"] and out[-1].command == 400          # and on to arming, in GUIDED


def test_core_ardupilot_guided_acked_but_not_shown_is_asked_again():
    """Measured beside ArduCopter SITL ×2: the GUIDED HEARTBEAT came in the same batch as the ACK (not counted),
    and 0.08 s later the mode was STABILIZE for good.  fly waited 3 s and failed; now it asks again."""
    v, p = Vehicle(), make()
    ms, now, _ = ap_to_guided(v, p)
    drive(p, [v.ack(176, mavlink.MAV_RESULT_ACCEPTED)], now)
    out = []
    for k in range(1, 5):                                    # STABILIZE, once a second, past MODE_CONFIRM_S
        out += drive(p, [ap_heartbeat(v, mode=STABILIZE)] + v.tick(ms + 1000 * k, z=0.0), now + k)
    assert p.phase in (pilot_mod.AP_MODE, pilot_mod.AP_MODE_CONFIRM) and p.failed is None, p.failed
    assert sum(1 for m in out if m.get_type() == "COMMAND_LONG" and m.command == 176) >= 1, types(out)
