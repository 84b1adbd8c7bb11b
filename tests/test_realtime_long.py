"""The real-time issue's long forms, as users fly them: real time, ``fly → companion → plant`` as three processes
over loopback UDP, judged on the plant's truth (the excess after entry, every barrier, ≤ 5 mm, mm/s or mrad).

Marked ``slow``: not in the default suite (pyproject's addopts deselect them), run with
``./scripts/test -m slow`` (about 25 minutes on this 2-core machine).  Their short forms in the default suite:
tests/test_robust_law_realtime.py (three real-time flights), tests/test_netsim.py (the fault cases in virtual
time) and the real-time end-to-end tests of tests/test_companion_e2e.py."""
from __future__ import annotations

import dataclasses
import subprocess

import pytest

from companion.tools import demo, report
from mavlink_msgs.scenario import load_scenario, scenario_to_toml

TOL = 0.005
PAPER = ("altitude", "lateral-position", "lateral-velocity", "unified")

pytestmark = pytest.mark.slow


def worst(run) -> dict[str, float]:
    s = report.summarize_run(run)
    assert s["source"] == "truth"
    return {b["kind"]: b["excess"] for b in s["barriers"]}


def assert_inside(name: str, figures: dict[str, float]) -> None:
    over = {k: round(v * 1e3, 1) for k, v in figures.items() if v > TOL}
    assert not over, f"{name}: outside by (mm or mm/s) {over}"


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("rate_hz", [250.0, 100.0])
def test_the_papers_four_in_real_time(tmp_path, rate_hz, seed):
    """Measured at df3d57d: 48 of 48 figures within 5 mm, the worst +0.6 mm (README, "Real time")."""
    for name in PAPER:
        run = demo.fly_experiment(name, tmp_path, noise=True, realtime=True, rate_hz=rate_hz, seed=seed)
        assert_inside(f"{name} at {rate_hz:g} Hz, seed {seed}", worst(run))


@pytest.mark.parametrize("seed", [1, 2])
def test_through_the_fault_proxy_at_100_hz(tmp_path, seed):
    """10 % loss, 5 ms delay, 20 ms jitter both ways (measured: −12.5, −18.5 mm)."""
    run = demo.fly_experiment("lateral-position", tmp_path, noise=True, realtime=True, rate_hz=100.0,
                              faults=["--loss", "0.1", "--delay", "5", "--jitter", "20", "--seed", str(seed)])
    assert_inside(f"lateral-position through faults, seed {seed}", worst(run))


def test_a_300_s_soak(tmp_path):
    """The unified flight for 300 s (measured: altitude +2.8 mm, lateral position −0.8 mm)."""
    base = load_scenario("unified")
    path = tmp_path / "soak.toml"
    path.write_text(scenario_to_toml(dataclasses.replace(base, duration=300.0)))
    assert_inside("300 s soak", worst(demo.fly_experiment(str(path), tmp_path / "run", noise=True, realtime=True)))


@pytest.mark.parametrize("name", ["lateral-position", "unified"])
def test_beside_two_busy_processes(tmp_path, name):
    """Two processes spinning on the 2 cores (measured at load 2.9: all inside, the worst +0.6 mm)."""
    hogs = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(2)]
    try:
        run = demo.fly_experiment(name, tmp_path, noise=True, realtime=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait(timeout=5)
    assert_inside(f"{name} beside two busy processes", worst(run))
