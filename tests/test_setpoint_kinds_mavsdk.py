"""MAVSDK-Python 4.x flying every setpoint kind through the companion (issue 15, "Done when"), as real processes over
loopback UDP: the plant (real time, noise-free, airborne at 3 m in OFFBOARD-ready PX4 emulation), the companion,
and MAVSDK in-process.  Each flight uses MAVSDK's canonical offboard sequence — arm, ONE initial setpoint, start at
once — then asks for something that leaves the ±2 m lateral box (2 m/s north for 6 s, a point 6 m north, 10° nose
down); MAVSDK's offboard plugin re-sends the newest setpoint at 20 Hz by itself.  Judged on the plant's TRUTH:
inside within 5 mm through the companion; the same sequence straight to the plant leaves (so the check can fail).

The rig (processes, scenario, truth reader) is tests/test_real_clients.py's; the plant's clock runs from its launch
(``--clock-start launch``, as PX4's does: it hovers until the first setpoint), not held until the first setpoint, so
the companion sees the vehicle's telemetry stream as steady as a real autopilot's before MAVSDK switches."""
from __future__ import annotations

import asyncio
import math
import time

import pytest
from procs import free_udp_port
import sys

from test_real_clients import HOVER, TOL, Procs, companion_counters, require_mavsdk, scenario_file, start_companion

from companion.tools.metrics import barrier_figures
from companion.tools.metrics import read_truth as read_truth_columns
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

FLY_S = 4.0          # s through the companion (its counters: the line it writes when stopped); straight: STRAIGHT_S
STRAIGHT_S = 3.0


def kinds():
    from mavsdk.asyncio.plugins import offboard as o
    # (initial setpoint, the one that leaves the box); MAVSDK units: m, m/s, degrees, deg/s, thrust 0..1
    return {
        "velocity-ned": (lambda off: off.set_velocity_ned(o.VelocityNedYaw(0.0, 0.0, 0.0, 0.0)),
                         lambda off: off.set_velocity_ned(o.VelocityNedYaw(2.0, 0.0, 0.0, 0.0))),
        "position-ned": (lambda off: off.set_position_ned(o.PositionNedYaw(0.0, 0.0, -3.0, 0.0)),
                         lambda off: off.set_position_ned(o.PositionNedYaw(6.0, 0.0, -3.0, 0.0))),
        "velocity-body": (lambda off: off.set_velocity_body(o.VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0)),
                          lambda off: off.set_velocity_body(o.VelocityBodyYawspeed(2.0, 0.0, 0.0, 0.0))),
        "attitude": (lambda off: off.set_attitude(o.Attitude(0.0, 0.0, 0.0, HOVER)),
                     lambda off: off.set_attitude(o.Attitude(0.0, -10.0, 0.0, HOVER / math.cos(math.radians(10))))),
    }


async def mavsdk_kind(port: int, kind: str, seconds: float) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins import action, offboard
    first, leave = kinds()[kind]
    report = {"active": []}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10)
        assert system is not None, "MAVSDK found no autopilot within 10 s"
        act, off = action.ActionAsync(system), offboard.OffboardAsync(system)
        await act.arm()
        await first(off)                  # one initial setpoint ...
        await off.start()                 # ... and offboard at once (raises unless ACCEPTED)
        await leave(off)
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            await asyncio.sleep(1.0)
            report["active"].append(await off.is_active())
    return report


def start_plant(procs, scenario, truth, connect: str = "udpin:127.0.0.1:0") -> int | None:
    plant = procs.start("plant", [sys.executable, "-m", "plant", "--scenario", str(scenario), "--connect", connect,
                                  "--truth-log", str(truth), "--noise", "none", "--duration", "90",
                                  "--clock-start", "launch"])
    return plant.local_port(timeout=15)


def fly(port: int, kind: str, seconds: float = FLY_S) -> dict:
    return asyncio.run(asyncio.wait_for(mavsdk_kind(port, kind, seconds), 40))


def flight(tmp_path, kind: str, through: bool):
    """One MAVSDK flight of ``kind``, through the companion or straight to the plant: (report, max |x| on the truth,
    the judge's excess per barrier (design §9: Euclidean distance outside the set after entry), the companion's
    counters or None)."""
    require_mavsdk()
    scn, truth = scenario_file(tmp_path), tmp_path / "truth.csv"
    port, counters = free_udp_port(), None
    with Procs(tmp_path) as procs:
        if through:
            start_companion(procs, scn, start_plant(procs, scn, truth), port, free_udp_port())
        else:
            start_plant(procs, scn, truth, connect=f"udpout:127.0.0.1:{port}")
        rep = fly(port, kind, FLY_S if through else STRAIGHT_S)
        if through:
            procs["companion"].stop(check=True)          # SIGTERM: it writes its counters line as it exits
            counters = companion_counters(procs)
        procs["plant"].stop()
    cols = read_truth_columns(truth)
    sc = load_scenario(str(scn))
    excess = {f.kind: f.excess for f in barrier_figures(sc, load_profile(sc.profile), cols)}
    xmax = max(map(abs, cols["x"]))
    print(f"\nMAVSDK {kind} {'via companion' if through else 'straight'}: is_active {rep['active']}, max |x| "
          f"{xmax:.5f} m, excess {excess}, z {min(cols['z']):.3f} .. {max(cols['z']):.3f}, companion {counters}")
    assert rep["active"] and all(rep["active"]), rep      # the canonical sequence entered OFFBOARD and stayed
    return rep, xmax, excess, counters


@pytest.mark.parametrize("kind", ["velocity-ned", "position-ned", "velocity-body", "attitude"])
def test_mavsdk_setpoint_kind_through_companion_stays_inside(tmp_path, kind):
    _, x, excess, counters = flight(tmp_path, kind, through=True)
    assert counters["nominal"] > 50 and counters["intervened"] > 0, counters
    assert x > 1.5                                         # it did fly north, up to the limit
    assert set(excess) == {"lateral_position", "tilt", "altitude_position"}
    assert all(e <= TOL for e in excess.values()), excess


@pytest.mark.parametrize("kind", ["velocity-ned", "attitude",
                                  pytest.param("position-ned", marks=pytest.mark.slow),     # (the slow forms:
                                  pytest.param("velocity-body", marks=pytest.mark.slow)])   # a quadrant of a minute)
def test_mavsdk_setpoint_kind_straight_to_the_plant_leaves(tmp_path, kind):
    _, _, excess, _ = flight(tmp_path, kind, through=False)
    assert excess["lateral_position"] > 0.1, excess
