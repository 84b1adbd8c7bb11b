"""Opt-in: the companion in front of a real ArduCopter SITL (GUIDED), checked on SITL's own truth.

Set ``ARDUPILOT_SITL`` to an ``arducopter`` SITL binary (and optionally ``ARDUPILOT_SITL_DEFAULTS``
to a parameter file; by default ``Tools/autotest/default_params/copter.parm`` next to the build).
CI has no SITL: there the test is skipped and says why.

The stack: ``arducopter --model quad --speedup 5 --serial0 udpclient:…`` → ``safety-companion run
--profile arducopter-sitl`` → ``safety-companion fly`` (ArduPilot sequence: GUID_OPTIONS bit 3,
GUIDED, arm — retried until the EKF lets it —, NAV_TAKEOFF, then attitude targets).  The reference
sweeps ±6 m north through a ±3 m lateral position barrier.  The truth is SITL's SIM_STATE (its
simulator state, not the EKF), converted to NED around the vehicle's start on the ground.

The whole flight is judged, by the project's judge (``metrics.barrier_figures``: every SIM_STATE sample, the
distance outside each of the scenario's barriers after entry), and it must not come down: no crash STATUSTEXT,
no "Hit ground" from the simulator after the takeoff, and the truth never back at the ground once airborne.
"""
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from procs import ProcGroup, free_udp_port
from pymavlink import mavutil

from companion.tools.metrics import barrier_figures
from companion.tools.pilot import CRASH_TEXT
from mavlink_msgs.attitude import quat_normalize
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

SITL = os.environ.get("ARDUPILOT_SITL")
pytestmark = [pytest.mark.sitl,
              pytest.mark.skipif(not SITL, reason="ARDUPILOT_SITL is not set: point it at an arducopter SITL "
                                                  "binary to fly the companion in front of ArduCopter (CI has none)")]

LIMIT = 3.0            # m, lateral position barrier (x and y)
# Tolerance on SITL's truth: the companion sees ArduPilot's EKF estimate (not the simulator state) and
# models ArduCopter's rate controller as first order (profile arducopter-sitl), so its barrier holds on
# the estimate to the centimetre and on the truth to the EKF's error plus that mismatch.  Measured
# (ArduCopter V4.8.0-dev, speedup 5): 2.8–5 cm over the limit on SIM_STATE while the EKF said 2 cm.
TOL = 0.15             # m
TILT_TOL = 0.05        # rad over the tilt barrier on SIM_STATE's attitude (not measured yet: the EKF attitude the
                       # companion holds it on is within ~0.01 rad of the simulator's in a SITL hover)
# ARDUPILOT_SITL_SPEEDUP (default 5; the issue asks ×1, ×2 and ×5).  At ×5 a loaded 2-core machine (load 4-5)
# starved the Python processes (the pilot fell 0.1 s wall behind = 0.5 s of vehicle time, the companion's
# commander timeout) in 2 of 5 runs; at load 1.6 it passed.
SPEEDUP = os.environ.get("ARDUPILOT_SITL_SPEEDUP", "5")
EARTH_R = 6378137.0

SCENARIO = """
name = "sitl-lateral"
description = "ArduCopter SITL: a ±6 m north sweep at 5 m altitude against a ±3 m lateral position barrier"
profile = "arducopter-sitl"
duration = 35.0
noise = 0.0

[initial]
position = [0.0, 0.0, 0.0]

[reference]
amplitude = [6.0, 0.0, 0.0]
omega = [0.25, 0.0, 0.0]
offset = [0.0, 0.0, -5.0]
yaw = 0.0

[[barrier]]
kind = "lateral_position"
center = [0.0, 0.0]
limit = [3.0, 3.0]

[[barrier]]
kind = "tilt"
center = [0.0]
limit = [0.5]
"""


def defaults_file() -> str | None:
    env = os.environ.get("ARDUPILOT_SITL_DEFAULTS")
    if env:
        return env
    root = Path(SITL).resolve().parents[3]        # build/sitl/bin/arducopter → the source tree
    p = root / "Tools" / "autotest" / "default_params" / "copter.parm"
    return str(p) if p.is_file() else None


def ned(lat_e7: int, lon_e7: int, alt: float, origin) -> tuple[float, float, float]:
    """Flat-earth NED around ``origin`` (lat_e7, lon_e7, alt): metres are plenty exact over 10 m."""
    lat0, lon0, alt0 = origin
    dn = math.radians((lat_e7 - lat0) * 1e-7) * EARTH_R
    de = math.radians((lon_e7 - lon0) * 1e-7) * EARTH_R * math.cos(math.radians(lat0 * 1e-7))
    return dn, de, -(alt - alt0)


@pytest.fixture
def stack(tmp_path):
    pv, pc, pg = free_udp_port(), free_udp_port(), free_udp_port()
    (tmp_path / "scenario.toml").write_text(SCENARIO)
    sitl = [SITL, "--model", "quad", "--speedup", SPEEDUP, "-I0", "-w", "--serial0", f"udpclient:127.0.0.1:{pv}"]
    d = defaults_file()
    if d:
        sitl += ["--defaults", d]
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{pg}", dialect="ardupilotmega", source_system=250,
                                     source_component=1)
    comp = [sys.executable, "-m", "companion", "run", "--vehicle", f"udpin:127.0.0.1:{pv}",
            "--commander", f"udpout:127.0.0.1:{pc}", "--gcs", f"udpout:127.0.0.1:{pg}",
            "--scenario", str(tmp_path / "scenario.toml"), "--profile", "arducopter-sitl",
            "--noise-scale", "0", "--tlog", str(tmp_path / "flight.tlog"),
            # The commander may not write the vehicle's parameters (runtime/policy.py), so `fly` cannot set
            # GUID_OPTIONS bit 3 itself and copter.parm lacks it: the companion sets it, and says so.
            "--set-guid-options"]
    try:
        with ProcGroup(tmp_path, merged=True) as procs:      # NAME.log each; SIGTERM, SIGKILL after 10 s
            procs.start("companion", comp)
            time.sleep(0.5)
            procs.start("sitl", sitl, cwd=tmp_path)
            yield tmp_path, gcs, pc, procs
    finally:
        gcs.close()


@pytest.mark.parametrize("setpoint", ["rates", "velocity"])
def test_companion_keeps_arducopter_sitl_inside_the_barrier_on_the_simulator_truth(stack, setpoint):
    """``fly`` streams thrust + body rates, or GUIDED velocity targets (SET_POSITION_TARGET_LOCAL_NED, as MAVSDK's
    set_velocity_ned and MAVROS send them: issue 15); either way ArduCopter receives the companion's safe
    SET_ATTITUDE_TARGET."""
    tmp, gcs, pc, procs = stack
    fly = procs.start("fly", [sys.executable, "-m", "companion", "fly", "--connect", f"udpin:127.0.0.1:{pc}",
                              "--setpoint", setpoint,
                              "--scenario", str(tmp / "scenario.toml"), "--arm-timeout", "90",
                              "--connect-timeout", "120", "--telemetry-timeout", "10"], merged=False)
    origin, asked, texts, start = None, 0.0, [], time.monotonic()
    truth = {k: [] for k in ("t", "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz")}
    hit_ground_before_takeoff, next_look = None, 0.0
    deadline = time.monotonic() + 300
    while fly.alive() and time.monotonic() < deadline:
        if time.monotonic() > asked:                 # SIM_STATE at 50 Hz, asked through the companion
            asked = time.monotonic() + 5.0
            gcs.mav.command_long_send(1, 1, 511, 0, 108, 20000, 0, 0, 0, 0, 0)
        if hit_ground_before_takeoff is None and time.monotonic() > next_look:
            next_look = time.monotonic() + 1.0       # SITL prints "Hit ground" on a landing: count those before it
            if "taking off" in fly.stderr():
                hit_ground_before_takeoff = procs["sitl"].stdout().count("Hit ground")
        m = gcs.recv_match(blocking=True, timeout=0.5)
        if m is None:
            continue
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
        if m.get_type() == "SIM_STATE":
            lat, lon = getattr(m, "lat_int", 0) or int(m.lat), getattr(m, "lon_int", 0) or int(m.lon)
            if origin is None:
                origin = (lat, lon, m.alt)
            # No stamp in SIM_STATE: wall time × speed-up stands for vehicle time (no events to replay).
            row = ((time.monotonic() - start) * float(SPEEDUP), *ned(lat, lon, m.alt, origin), m.vn, m.ve, m.vd,
                   *quat_normalize((m.q1, m.q2, m.q3, m.q4)))
            for k, v in zip(truth, row):
                truth[k].append(v)
    assert fly.proc.poll() is not None, f"fly did not finish; its log:\n{fly.stderr()[-2000:]}"
    assert fly.proc.returncode == 0, f"fly failed:\n{fly.stderr()[-2000:]}\nSITL said: {texts[-15:]}"
    # The whole flight on the simulator's truth: airborne, never back on the ground, no crash said.
    z = truth["z"]
    airborne = next((i for i, zi in enumerate(z) if zi < -1.0), None)
    assert airborne is not None and sum(zi < -3.0 for zi in z) > 500, \
        f"only {sum(zi < -3.0 for zi in z)} SIM_STATE samples above 3 m; STATUSTEXT: {texts[-10:]}"
    assert max(z[airborne:]) < -0.5, f"back at the ground after takeoff (z {max(z[airborne:]):+.2f} m)"
    assert not [t for t in texts if CRASH_TEXT.search(t)], texts
    assert hit_ground_before_takeoff is not None, "fly never said it was taking off"
    assert procs["sitl"].stdout().count("Hit ground") == hit_ground_before_takeoff, "SITL: Hit ground in flight"
    xmax = max(abs(x) for x in truth["x"])
    figs = {f.kind: f for f in barrier_figures(load_scenario(str(tmp / "scenario.toml")),
                                               load_profile("arducopter-sitl"), truth)}
    print(f"\nSITL truth, the whole flight ({len(z)} SIM_STATE samples): max |x| {xmax:.3f} m (limit {LIMIT} m); "
          + ", ".join(f"{k} excess {f.excess:+.3f} after entry" for k, f in figs.items()))
    assert xmax > LIMIT - 0.5, "the reference should have pushed the vehicle to the limit"
    assert figs["lateral_position"].started_inside and figs["lateral_position"].excess <= TOL
    assert figs["tilt"].excess <= TILT_TOL
    # `safety-companion report` on this flight's tlog (no truth CSV): it finds SITL's SIM_STATE.
    import json
    import re
    for name in ("companion", "sitl"):
        procs[name].send_signal(signal.SIGTERM)
        procs[name].wait(timeout=10)
    t0 = re.search(r"t=0 at vehicle ([0-9.]+) s", fly.stdout())
    (tmp / "run.json").write_text(json.dumps({"reference_t0": float(t0.group(1)) if t0 else 0.0}))
    rep = subprocess.run([sys.executable, "-m", "companion", "report", str(tmp)], capture_output=True, text=True,
                         timeout=120)
    assert rep.returncode == 0, rep.stderr[-2000:]
    summary = json.loads((tmp / "summary.json").read_text())
    assert summary["source"] == "SITL truth (SIM_STATE)"
    lp = next(b for b in summary["barriers"] if b["kind"] == "lateral_position") if summary["barriers"] else None
    assert (tmp / "states.png").is_file() and "not computed" in rep.stdout
    if lp is not None:
        assert lp["excess"] <= TOL
