"""quad-plant with a real MAVSDK client (peers.md): discovery, arm, offboard attitude-rate stream,
is_active() while offboard.  Skipped where the ``mavsdk`` package (4.x native binding) is absent."""
import asyncio
import sys

import pytest
from procs import Proc, free_udp_port

mavsdk = pytest.importorskip("mavsdk.asyncio", reason="mavsdk (4.x) not installed")


def test_mavsdk_arms_starts_offboard_and_climbs(tmp_path):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins import action, offboard

    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    plant = Proc(tmp_path, "plant", [sys.executable, "-m", "plant", "--connect", f"udpout:127.0.0.1:{port}",
                                     "--duration", "60", "--truth-log", str(truth)])

    async def fly():
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10)
        assert system is not None
        act, off = action.ActionAsync(system), offboard.OffboardAsync(system)
        await act.arm()
        await off.set_attitude_rate(offboard.AttitudeRate(0.0, 0.0, 0.0, 0.16))
        await asyncio.sleep(0.5)
        await off.start()
        active = []
        for _ in range(4):
            await asyncio.sleep(0.5)
            active.append(await off.is_active())
        await off.stop()
        return active

    try:
        active = asyncio.run(asyncio.wait_for(fly(), 40))
        assert all(active)
    finally:
        plant.kill()
    last = truth.read_text().splitlines()[-1].split(",")
    assert float(last[3]) < -1.0                 # climbed under MAVSDK's 0.16 thrust stream
