"""Real clients through the companion (issue 4, "Done means": the MAVSDK and MAVProxy bullets).

Real processes over loopback UDP, each bounded by timeouts and stopped in a ``finally`` block:

* the plant (``python -m plant``, real time, noise-free, airborne at 3 m: it starts armed in OFFBOARD),
  listening on ``udpin:127.0.0.1:0`` (it prints the port it bound);
* the companion (``python -m companion run``): vehicle ``udpout`` to the plant, commander ``udpout`` to
  where MAVSDK (or ``fly``) listens, GCS ``udpout`` to where MAVProxy listens;
* MAVSDK-Python 4.x (native binding, in-process) as the offboard app, or ``fly`` as a commander;
* MAVProxy 1.8 (headless, its own process) as the GCS.

Everything is judged on the plant's TRUTH log (and on MAVProxy's tlog for what reached the GCS).

The MAVSDK commander is an attitude-rate offboard app: ``set_attitude_rate`` at 20 Hz, rates from a P law
on the attitude MAVSDK's telemetry reports (pitch 10° nose down for 2 s, then hold level), thrust
hover/(cos φ cos θ).  Without the companion it leaves x = 2 m within ~3 s (27 m after 9 s, measured).
Why not open-loop rates (-20°/s for 0.5 s, 0, +20°/s for 0.5 s "to level")?  Once the companion has
braked, the vehicle's attitude is no longer what an open-loop schedule assumes: "level" is then a
nose-up hold that flings the vehicle back across the set's centre line at ~3.4 m/s, where the r = 4
barrier's input gain vanishes and the torque QP is infeasible (design §3, README "Infeasibility";
reproduced in-process on the truth state, so not a transport or estimator effect) -- the paper's open
problem, not something a test of the transport can hide.

Tolerance (noise none; the companion is told so, ``--noise-scale 0``): the plant's telemetry is exact,
so what remains is the sampled loop -- each safe command is held for one telemetry period (4 ms at
250 Hz), answered over loopback UDP by processes the OS schedules.  5 mm bounds one late answer at the
~1.3 m/s the vehicle approaches with before the barrier slows it.  Measured: max x 1.99999 m with the
2 m limit (27.6 m without the companion), 0.99995 m once re-entered after the change to 1 m; with the
Kalman filter left at the profile's noise level (``--noise-scale 1``) 2.0002 m.
"""
from __future__ import annotations

import asyncio
import csv
import math
import re
import shutil
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import pytest
from mavlink_msgs.signing import is_signed
from procs import ProcGroup, free_udp_port

TOL = 0.005               # m, see the module docstring
HOVER = 0.45 * 9.81 / 36.0   # paper profile: m g / F_max = 0.1226

try:                      # installed with the test extras; a missing client is a failure, not a skip
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins import action, offboard, telemetry
    MAVSDK_ERROR = None
except Exception as e:    # pragma: no cover - reported by the tests
    MAVSDK_ERROR = f"{type(e).__name__}: {e}"

SCENARIO = """\
name = "real-clients"
description = "airborne at 3 m; lateral position +-2 m, tilt 0.6 rad, altitude -3 +- 2 m; fly pushes to x = 5"
profile = "paper"
duration = 60.0
noise = 0.0

[initial]
position = [0.0, 0.0, -3.0]

[reference]                  # only the fly pilot reads it: x = 5 m, beyond the lateral limit
amplitude = [0.0, 0.0, 0.0]
omega = [0.0, 0.0, 0.0]
offset = [5.0, 0.0, -3.0]
yaw = 0.0

[[barrier]]
kind = "lateral_position"
center = [0.0, 0.0]
limit = [2.0, 2.0]

[[barrier]]
kind = "tilt"
center = [0.0]
limit = [0.6]

[[barrier]]
kind = "altitude_position"
center = [-3.0]
limit = [2.0]
"""


# -- processes -------------------------------------------------------------------------------------

# stdout and stderr to one NAME.log each, Python children unbuffered (their output is read while they run);
# all stopped when the ``with`` block ends, SIGTERM first (the plant then closes its truth log), SIGKILL after 10 s.
Procs = partial(ProcGroup, merged=True, unbuffered=True)


def start_plant(procs: ProcGroup, scenario: Path, truth: Path, connect: str = "udpin:127.0.0.1:0") -> int | None:
    """The plant in real time (MAVSDK streams by the wall clock: never --lockstep); its udpin port."""
    plant = procs.start("plant", [sys.executable, "-m", "plant", "--scenario", str(scenario), "--connect", connect,
                                  "--truth-log", str(truth), "--noise", "none", "--duration", "90"])
    return plant.local_port(timeout=15)


def start_companion(procs: ProcGroup, scenario: Path, vehicle_port: int, commander_port: int, gcs_port: int,
                    *extra: str) -> None:
    procs.start("companion", [sys.executable, "-m", "companion", "run", *extra,
                              "--vehicle", f"udpout:127.0.0.1:{vehicle_port}",
                              "--commander", f"udpout:127.0.0.1:{commander_port}",
                              "--gcs", f"udpout:127.0.0.1:{gcs_port}", "--scenario", str(scenario),
                              "--noise-scale", "0"])     # the plant runs noise-free: the Kalman filter is told so
    procs["companion"].wait_for(r"refused setpoints", 15)     # the banner's last line: it is running


def companion_counters(procs: ProcGroup) -> dict[str, int]:
    """The newest periodic '[companion] safe sent N, nominal N, intervened N, infeasible N, ...' line."""
    lines = [l for l in procs["companion"].stdout().splitlines() if l.startswith("[companion] safe sent")]
    assert lines, procs["companion"].stdout()
    return {k.replace(" ", "_"): int(v) for v, k in
            [(m.group(2), m.group(1)) for m in re.finditer(r"(safe sent|nominal|intervened|infeasible) (\d+)", lines[-1])]}


def read_truth(path: Path) -> list[dict[str, float]]:
    with open(path) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def scenario_file(tmp_path: Path) -> Path:
    p = tmp_path / "real-clients.toml"
    p.write_text(SCENARIO)
    return p


# -- MAVSDK ----------------------------------------------------------------------------------------

def require_mavsdk() -> None:
    if MAVSDK_ERROR is not None:
        pytest.fail(f"MAVSDK-Python (mavsdk 4.x, native binding) is not importable here: {MAVSDK_ERROR}; "
                    "it is in pyproject's test extras (pip install -e '.[test]')", pytrace=False)


async def mavsdk_flight(port: int, *, nose_down_deg: float = 10.0, nose_down_s: float = 2.0,
                        fly_s: float = 9.0, gain: float = 4.0) -> dict:
    """MAVSDK as an attitude-rate offboard app: discover, arm, set a setpoint, start offboard, then
    stream set_attitude_rate at 20 Hz (pitch nose down, then hold level, P law on MAVSDK's attitude)."""
    report = {"active": []}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        t0 = time.monotonic()
        system = await sdk.first_autopilot(timeout_s=10)
        assert system is not None, "MAVSDK found no autopilot (a HEARTBEAT from component 1) within 10 s"
        report["discovered_s"] = time.monotonic() - t0
        act, off, tel = action.ActionAsync(system), offboard.OffboardAsync(system), telemetry.TelemetryAsync(system)
        att = {"roll": math.nan, "pitch": math.nan, "n": 0}

        async def watch():
            async for e in tel.subscribe_attitude_euler():
                att["roll"], att["pitch"] = math.radians(e.roll_deg), math.radians(e.pitch_deg)
                att["n"] += 1

        watcher = asyncio.ensure_future(watch())
        try:
            await act.arm()                                   # raises unless COMMAND_ACK ACCEPTED
            await off.set_attitude_rate(offboard.AttitudeRate(0.0, 0.0, 0.0, HOVER))
            await asyncio.sleep(0.5)
            await off.start()                                 # DO_SET_MODE; raises unless ACCEPTED
            assert att["n"] > 0, "MAVSDK reports no attitude telemetry"
            t0 = time.monotonic()
            next_check = t0 + 0.5
            while (now := time.monotonic()) - t0 < fly_s:
                theta_d = -math.radians(nose_down_deg) if now - t0 < nose_down_s else 0.0
                r, p = att["roll"], att["pitch"]
                await off.set_attitude_rate(offboard.AttitudeRate(
                    math.degrees(gain * (0.0 - r)), math.degrees(gain * (theta_d - p)), 0.0,
                    min(1.0, HOVER / (math.cos(r) * math.cos(p)))))
                if now >= next_check:
                    next_check += 1.0
                    report["active"].append(await off.is_active())
                await asyncio.sleep(0.05)
            report["attitude_msgs"] = att["n"]
        finally:
            watcher.cancel()
            try:
                await watcher
            except (asyncio.CancelledError, Exception):
                pass
    return report


def run_mavsdk(port: int, fly_s: float = 9.0) -> dict:
    return asyncio.run(asyncio.wait_for(mavsdk_flight(port, fly_s=fly_s), 45))


def test_mavsdk_offboard_through_companion_stays_inside(tmp_path):
    """MAVSDK discovers the vehicle through the companion, arms, starts offboard and streams attitude-rate
    commands that would leave x = 2 m; the truth stays inside the lateral, altitude and tilt limits."""
    require_mavsdk()
    scn, truth = scenario_file(tmp_path), tmp_path / "truth.csv"
    commander = free_udp_port()
    with Procs(tmp_path) as procs:
        vport = start_plant(procs, scn, truth)
        start_companion(procs, scn, vport, commander, free_udp_port())
        rep = run_mavsdk(commander, fly_s=6.0)          # 2 s nose down, then 4 s for the barrier to hold it
        procs["companion"].stop(check=True)             # SIGTERM: it writes its counters line as it exits
        counters = companion_counters(procs)
        procs["plant"].stop()
    rows = read_truth(truth)
    xs, ys, zs = ([r[k] for r in rows] for k in ("x", "y", "z"))
    tilt = max(math.acos(max(-1.0, min(1.0, 1 - 2 * (r["qx"] ** 2 + r["qy"] ** 2)))) for r in rows)
    print(f"\nMAVSDK via companion: discovered in {rep['discovered_s']:.2f} s, is_active {rep['active']}, "
          f"max x {max(xs):.5f} m, max |y| {max(map(abs, ys)):.5f} m, z {min(zs):.3f} .. {max(zs):.3f} m, "
          f"max tilt {tilt:.3f} rad, companion {counters}")
    assert rep["active"] and all(rep["active"]), rep      # OFFBOARD shown back in the forwarded HEARTBEAT
    assert counters["nominal"] > 100 and counters["intervened"] > 0, counters
    assert max(xs) > 1.5                                   # the commands did move the vehicle north
    assert max(map(abs, xs)) <= 2.0 + TOL
    assert max(map(abs, ys)) <= 2.0 + TOL
    assert -5.0 - TOL <= min(zs) and max(zs) <= -1.0 + TOL
    assert tilt <= 0.6 + 0.01


@pytest.mark.slow     # the default suite flies the same control straight to the plant for every other setpoint
def test_mavsdk_same_commands_without_companion_leave(tmp_path):   # kind (test_setpoint_kinds_mavsdk.py)
    """The same MAVSDK command sequence straight to the plant: the vehicle leaves the set (so the check
    above can fail)."""
    require_mavsdk()
    scn, truth = scenario_file(tmp_path), tmp_path / "truth.csv"
    port = free_udp_port()
    with Procs(tmp_path) as procs:
        start_plant(procs, scn, truth, connect=f"udpout:127.0.0.1:{port}")
        rep = run_mavsdk(port)
        procs["plant"].stop()
    xs = [r["x"] for r in read_truth(truth)]
    print(f"\nMAVSDK direct: is_active {rep['active']}, max x {max(xs):.3f} m")
    assert rep["active"] and all(rep["active"]), rep
    assert max(xs) > 2.1


# -- MAVProxy --------------------------------------------------------------------------------------

def mavproxy_path() -> str:
    cand = Path(sys.executable).parent / "mavproxy.py"
    found = str(cand) if cand.exists() else shutil.which("mavproxy.py")
    if not found:
        pytest.fail("mavproxy.py not found next to the interpreter nor on PATH; MAVProxy is in pyproject's "
                    "test extras (pip install -e '.[test]')", pytrace=False)
    return found


def read_tlog(path: Path) -> list:
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(str(path))
    msgs = []
    while (msg := m.recv_match()) is not None:
        if msg.get_type() != "BAD_DATA":
            msgs.append(msg)
    return msgs


def test_mavproxy_reads_and_sets_companion_parameters(tmp_path):
    """MAVProxy (headless, commands piped on stdin) fetches and shows the companion's QS_* parameters and,
    signed with the companion's key (``signing key PASSPHRASE``), sets QS_LP_LIM1 2 -> 1 m mid-flight (one
    PARAM_SET) while ``fly`` pushes toward x = 5 m: the next safe commands turn back, and the truth settles
    within the new limit.  STATUSTEXT and NAMED_VALUE_FLOAT from the companion (1:191) reach MAVProxy (its
    tlog).  (tests/test_mavproxy_params.py: MAVProxy's defaults, and an unsigned set refused.)"""
    mavproxy = mavproxy_path()
    scn, truth, tlog = scenario_file(tmp_path), tmp_path / "truth.csv", tmp_path / "mavproxy.tlog"
    commander, gcs = free_udp_port(), free_udp_port()
    with Procs(tmp_path) as procs:
        vport = start_plant(procs, scn, truth)
        key = tmp_path / "signing.key"
        key.write_text("operator-passphrase\n")
        key.chmod(0o600)
        start_companion(procs, scn, vport, commander, gcs, "--signing-key", str(key))
        procs.start("fly", [sys.executable, "-m", "companion", "fly", "--connect", f"udpin:127.0.0.1:{commander}",
                            "--scenario", str(scn), "--rate-hz", "50", "--duration", "60"])
        # Not --daemon / --non-interactive: MAVProxy 1.8 then never reads stdin.  Piped stdin, no TTY, works.
        mp = procs.start("mavproxy", [mavproxy, f"--master=udpin:127.0.0.1:{gcs}", "--target-system=1",
                                      "--target-component=191", "--cmd=set param_ftp 0; set flushlogs 1",
                                      "--logfile", str(tlog), "--state-basedir", str(tmp_path / "mpstate")],
                         cwd=tmp_path, stdin=subprocess.PIPE, text=True)

        def send(cmd: str) -> None:
            mp.proc.stdin.write(cmd + "\n")
            mp.proc.stdin.flush()

        send("signing key operator-passphrase")
        mp.wait_for(r"Setup signing key", 10)
        mp.wait_for(r"Received \d+ parameters", 20)      # its own fetch on connecting
        send("param fetch")
        mp.wait_for(r"(?s)Requested parameter list.*Received \d+ parameters", 10)
        send("param show QS_*")
        mp.wait_for(r"QS_TLM_TMO\s+\S+", 10)
        procs["fly"].wait_for(r"fly: t= *4\.\d\d s", 30)   # pushed against x = 2 m for 4 s
        send("param set QS_LP_LIM1 1.0")
        for _ in range(20):               # 'param show' reads MAVProxy's cache: until the answer is in it
            time.sleep(0.25)
            send("param show QS_LP_LIM1")
            if re.search(r"QS_LP_LIM1\s+1\.0\b", mp.stdout()):
                break
        mp.wait_for(r"QS_LP_LIM1\s+1\.0\b", 2)
        time.sleep(7.0)                                   # 5 s to re-enter the smaller set, 2 s inside it
        send("exit")
        mp.proc.stdin.close()
        try:
            mp.wait(timeout=15)
        except subprocess.TimeoutExpired:
            pytest.fail(f"MAVProxy did not exit on 'exit':\n{mp.stdout()[-2000:]}")
        procs["plant"].stop()
        mp_out = mp.stdout()

    # What MAVProxy showed: every QS_* parameter the companion announced, with the new value after the set.
    msgs = read_tlog(tlog)
    ours = [m for m in msgs if m.get_srcSystem() == 1 and m.get_srcComponent() == 191]
    pv = [m for m in ours if m.get_type() == "PARAM_VALUE"]
    names = {m.param_id for m in pv}
    assert pv and len(names) == pv[0].param_count and all(n.startswith("QS_") for n in names), names
    shown = set(re.findall(r"^(?:MAV> )*(QS_\w+)\s+-?[\d.]+\s*$", mp_out, re.M))
    assert names <= shown, f"not shown by MAVProxy: {sorted(names - shown)}"
    assert re.search(r"QS_LP_LIM1\s+2\.0\b", mp_out) and re.search(r"QS_LP_LIM1\s+1\.0\b", mp_out)

    # The round trip, on MAVProxy's own clock (its tlog stamps what it sends and what it receives).
    ps = [m for m in msgs if m.get_type() == "PARAM_SET" and m.param_id == "QS_LP_LIM1"]
    assert len(ps) == 1 and ps[0].target_component == 191 and ps[0].param_value == 1.0
    assert is_signed(bytes(ps[0].get_msgbuf())), "MAVProxy's PARAM_SET was not signed (the test's premise)"
    ack = next(m for m in pv if m.param_id == "QS_LP_LIM1" and m.param_value == 1.0 and m._timestamp >= ps[0]._timestamp)
    rtt = ack._timestamp - ps[0]._timestamp
    req = [m for m in msgs if m.get_type() == "PARAM_REQUEST_LIST" and m.get_srcSystem() == 255][-1]
    burst = [m for m in pv if m._timestamp >= req._timestamp][:pv[0].param_count]
    fetch_s = burst[-1]._timestamp - req._timestamp
    # Vehicle time of the change: the newest LOCAL_POSITION_NED MAVProxy had before the answer.
    t_change = max(m.time_boot_ms for m in msgs if m.get_type() == "LOCAL_POSITION_NED"
                   and m._timestamp <= ack._timestamp) / 1000.0

    # STATUSTEXT and NAMED_VALUE_FLOAT from the companion.
    texts = [m.text for m in ours if m.get_type() == "STATUSTEXT"]
    nvf = [m for m in ours if m.get_type() == "NAMED_VALUE_FLOAT"]
    h = {}
    for m in nvf:
        h.setdefault(m.name, []).append(m)
    span = nvf[-1]._timestamp - nvf[0]._timestamp if nvf else 0.0
    h_lp_after = [m.value for m in h.get("QS_h_LP", []) if m._timestamp > ack._timestamp]

    rows = read_truth(truth)
    before = [r for r in rows if r["t"] <= t_change]
    settled = [r for r in rows if r["t"] >= t_change + 5.0]
    turn = next((r["t"] for r in rows if r["t"] > t_change and r["cmd_q"] > 0.1), math.inf)
    print(f"\nMAVProxy: {len(names)} QS_* parameters, fetch {fetch_s * 1000:.0f} ms, PARAM_SET -> PARAM_VALUE "
          f"{rtt * 1000:.1f} ms; change at vehicle t = {t_change:.3f} s, first nose-up safe command "
          f"{(turn - t_change) * 1000:.0f} ms later; max x before {max(r['x'] for r in before):.5f} m, "
          f"after +5 s {max(r['x'] for r in settled):.5f} m over {settled[-1]['t'] - settled[0]['t']:.1f} s; "
          f"STATUSTEXT {texts}; NAMED_VALUE_FLOAT { {k: len(v) for k, v in h.items()} } over {span:.1f} s, "
          f"QS_h_LP after the change {min(h_lp_after):.3f} .. {h_lp_after[-1]:.4f}")
    assert rtt < 0.5
    assert max(r["x"] for r in before) > 1.9                    # fly held at the old limit ...
    assert max(r["x"] for r in before) <= 2.0 + TOL             # ... and not beyond it
    assert turn - t_change < 0.1                                # the next commands obey the new limit
    assert settled and settled[-1]["t"] - settled[0]["t"] > 1.0
    assert max(r["x"] for r in settled) <= 1.0 + TOL
    assert max(abs(r["y"]) for r in rows) <= 2.0 + TOL
    assert any(t.startswith("QS: ") for t in texts), texts
    assert any(t in mp_out for t in texts if t.startswith("QS: ")), texts   # MAVProxy printed them too
    assert {"QS_h_LP", "QS_h_TL", "QS_h_AP"} <= set(h), set(h)
    assert all(len(v) >= 2.0 * span for v in h.values()), {k: len(v) for k, v in h.items()}   # >= 2 Hz each
    assert min(h_lp_after) < -1.0 and h_lp_after[-1] >= -0.02   # outside the new set at once, back inside
