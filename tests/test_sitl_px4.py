"""Opt-in: MAVSDK flying PX4 SITL (SIH quadrotor) through the companion with velocity setpoints, checked on the
simulator's ground truth (issue 15).

Set ``PX4_SITL`` to the ``px4`` binary of a ``make px4_sitl_default`` build (``build/px4_sitl_default/bin/px4``; its
``etc`` next to ``bin``).  CI has none: the test is skipped and says why.  The stack, as ``../shared/peers.md``
measured it: PX4 headless with ``PX4_SIM_MODEL=sihsim_quadx PX4_SIMULATOR=sihsim PX4_SYS_AUTOSTART=10040``; its
offboard link (14580 → 14540) is the companion's vehicle link; MAVSDK-Python is the commander; the truth is SIH's
HIL_STATE_QUATERNION on its display link (UDP 19410), converted to NED around the first sample.

The flight: MAVSDK arms and takes off (PX4's own AUTO.TAKEOFF, 2.5 m), then its canonical offboard sequence —
one ``set_velocity_ned(0)``, ``start()`` — and 1.5 m/s north for 8 s, against the ±2 m lateral box of
``lp-px4``'s barriers; then zero velocity.  Judged by the project's judge on the truth while the companion
commands (from ``start()`` to the last setpoint), with the ArduPilot SITL test's tolerance reasoning: the companion
sees PX4's EKF, not SIH's state.

Measured on this machine (2026-12-24, PX4 main of 2026-03-02): no crash in 4 runs; +0.148, +0.705, +0.026 and
+0.346 m beyond the box on the truth (max tilt up to 0.56 rad).  In the worst run the companion's own estimate left the set by 0.2 m (h_LP −0.59):
PX4's rate loop (a PID behind a 50 ms motor lag) is not the first-order loop the companion models — the real-time
issue's work.  So this test fails today at the tolerance below; it is here to measure that work.
"""
from __future__ import annotations

import asyncio
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import pytest
from procs import ProcGroup
from pymavlink import mavutil

from companion.tools.metrics import barrier_figures
from mavlink_msgs.attitude import quat_normalize
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

PX4 = os.environ.get("PX4_SITL")
pytestmark = [pytest.mark.sitl,
              pytest.mark.skipif(not PX4, reason="PX4_SITL is not set: point it at a px4_sitl_default build's "
                                                 "bin/px4 (SIH) to fly the companion in front of PX4 (CI has none)")]

TOL = 0.05           # m beyond the box on the truth (the real-time issue's bound for PX4 SITL)
SPEED, PUSH_S = 1.5, 8.0
EARTH_R = 6378137.0
SCENARIO = """
name = "px4-sitl-velocity"
description = "PX4 SITL (SIH): MAVSDK velocity setpoints north against a ±2 m lateral box"
profile = "px4-sih-quadx"
duration = 30.0
noise = 1.0

[initial]
position = [0.0, 0.0, 0.0]

[reference]
amplitude = [0.0, 0.0, 0.0]
omega = [0.0, 0.0, 0.0]
offset = [0.0, 0.0, -2.5]
yaw = 0.0

[[barrier]]
kind = "lateral_position"
center = [0.0, 0.0]
limit = [2.0, 2.0]

[[barrier]]
kind = "tilt"
center = [0.0]
limit = [0.6]
"""


async def mavsdk_flight(port: int) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins import action, offboard
    out = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=30)
        assert system is not None
        act, off = action.ActionAsync(system), offboard.OffboardAsync(system)
        for _ in range(30):                     # until PX4's EKF and preflight checks let it arm
            try:
                await act.arm()
                break
            except Exception:                   # noqa: BLE001 - ActionError: retried
                await asyncio.sleep(1.0)
        await act.takeoff()
        await asyncio.sleep(10.0)
        await off.set_velocity_ned(offboard.VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await off.start()
        out["start"] = time.time()
        await off.set_velocity_ned(offboard.VelocityNedYaw(SPEED, 0.0, 0.0, 0.0))
        await asyncio.sleep(PUSH_S)
        await off.set_velocity_ned(offboard.VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(3.0)
        out["end"] = time.time()
        out["active"] = await off.is_active()
    return out


def test_mavsdk_velocity_setpoints_keep_px4_sitl_inside_on_the_sih_truth(tmp_path):
    build = Path(PX4).resolve().parents[1]
    scn = tmp_path / "scenario.toml"
    scn.write_text(SCENARIO)
    rootfs = Path(tempfile.mkdtemp(prefix="px4-rootfs-", dir=tmp_path))
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim", PX4_SYS_AUTOSTART="10040")
    truth = {k: [] for k in ("t", "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz")}
    cmdr = 14640
    with ProcGroup(tmp_path, merged=True) as procs:
        px4 = procs.start("px4", [PX4, "-d", str(build / "etc"), "-w", str(rootfs), "-s", "etc/init.d-posix/rcS"],
                          cwd=rootfs, env=env)
        px4.wait_for(r"Ready for takeoff", 60)
        sih = mavutil.mavlink_connection("udpin:127.0.0.1:19410", source_system=250, dialect="common")
        procs.start("companion", [sys.executable, "-m", "companion", "run", "--vehicle", "udpin:127.0.0.1:14540",
                                  "--commander", f"udpout:127.0.0.1:{cmdr}", "--gcs", "none", "--profile",
                                  "px4-sih-quadx", "--scenario", str(scn)])
        procs["companion"].wait_for(r"refused setpoints", 15)
        rows: list = []

        async def record(stop):
            while not stop.is_set():
                m = sih.recv_match(type="HIL_STATE_QUATERNION", blocking=False)
                if m is None:
                    await asyncio.sleep(0.002)
                    continue
                rows.append((time.time(), m))

        async def both():
            stop = asyncio.Event()
            rec = asyncio.ensure_future(record(stop))
            try:
                return await mavsdk_flight(cmdr)
            finally:
                stop.set()
                await rec

        rep = asyncio.run(asyncio.wait_for(both(), 120))
        sih.close()
    # NED about the vehicle's start on the ground (the first sample), where PX4's local origin and the box are.
    first = rows[0][1]
    lat0 = math.radians(first.lat * 1e-7)
    for wall, m in rows:
        if not rep["start"] <= wall <= rep["end"]:       # judged while the companion commands
            continue
        x = math.radians((m.lat - first.lat) * 1e-7) * EARTH_R
        y = math.radians((m.lon - first.lon) * 1e-7) * EARTH_R * math.cos(lat0)
        row = (wall - rep["start"], x, y, -(m.alt - first.alt) * 1e-3, m.vx / 100, m.vy / 100, m.vz / 100,
               *quat_normalize(tuple(m.attitude_quaternion)))
        for k, v in zip(truth, row):
            truth[k].append(v)
    figs = {f.kind: f for f in barrier_figures(load_scenario(str(scn)), load_profile("px4-sih-quadx"), truth)}
    tilt = max(math.acos(max(-1.0, min(1.0, 1 - 2 * (qx * qx + qy * qy)))) for qx, qy in zip(truth["qx"], truth["qy"]))
    xmax, ymax = max(map(abs, truth["x"])), max(map(abs, truth["y"]))
    print(f"\nPX4 SITL truth while the companion commands ({len(truth['t'])} samples): max |x| {xmax:.3f} m, "
          f"max |y| {ymax:.3f} m, "
          f"max tilt {tilt:.3f} rad; " + ", ".join(f"{k} excess {f.excess:+.3f}" for k, f in figs.items()))
    assert rep["active"]
    assert tilt < math.radians(60), "flipped"
    assert xmax > 1.5, "the setpoints should have pushed the vehicle to the limit"
    assert figs["lateral_position"].excess <= TOL
