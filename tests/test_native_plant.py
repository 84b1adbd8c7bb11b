"""The bundled plant's compiled physics (plant._native, issue 14) against its reference, the Python step.

The same flights — the paper's four on the ideal and a rotor profile, a windy gusty draw, a flight with a
latency (physics stepped one by one), a hover hold and a disarmed fall — flown with either physics must leave
the same truth, bit for bit (the Rust follows the Python's operation order).  Skips without a Rust toolchain.
"""
from __future__ import annotations

import shutil

import pytest

from companion.tools import sim
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario
from plant import dynamics, native_physics
from plant.vehicle import Vehicle

if native_physics._native is None:
    if shutil.which("cargo") is None:
        pytest.skip("no Rust toolchain (cargo) here: the compiled physics is not built", allow_module_level=True)
    pytest.fail(f"cargo is on PATH but {native_physics.WHY_NOT}", pytrace=False)


def _both(monkeypatch, fly):
    monkeypatch.setenv("QS_PLANT_CORE", "python")
    ref = fly()
    monkeypatch.setenv("QS_PLANT_CORE", "auto")
    return ref, fly()


@pytest.mark.parametrize("name,profile", [("unified", "paper"), ("lateral-position", "px4-sih-quadx"),
                                          ("altitude", "arducopter-sitl"), ("lateral-velocity", "paper")])
def test_a_flight_leaves_the_same_truth_with_either_physics(monkeypatch, name, profile, request):
    kw = dict(duration=3.0, profile=load_profile(profile), core="python", backup=False)
    if name == "unified":
        kw["latency"] = 0.002              # commands act between ticks: the physics is stepped one by one
    ref, nat = _both(monkeypatch, lambda: sim.run(load_scenario(name), **kw))
    assert ref.columns.keys() == nat.columns.keys()
    for col in ref.columns:
        assert ref.columns[col] == nat.columns[col], col


def test_hold_disarm_and_a_fall_to_the_ground_agree(monkeypatch):
    def fly():
        v = Vehicle(load_profile("px4-sih-quadx"), dynamics.State(0, 0, -2.0, 0, 0, 0, 1, 0, 0, 0, 0.2, -0.1, 0),
                    seed=3)
        rows, steps = [], []
        for k in range(600):
            if k == 250:
                v.autopilot.arm(False, True, v.on_ground)     # a forced disarm in flight: it falls
            v.advance_tick()
            rows.append(tuple(v.state))
        steps.append(getattr(v, "native_steps", 0))
        return rows, steps
    (ref, _), (nat, nsteps) = _both(monkeypatch, fly)
    assert ref == nat
    assert nsteps[0] > 0                     # the compiled path was taken (hold, then off)
    assert nat[-1][2] == 0.0                 # on the ground
