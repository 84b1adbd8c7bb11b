"""Bounds at load (issue 12): r even in 2..12, limits and centres within the flight envelope, no start below
ground, events checked when the scenario is read; every message names the file and the barrier."""
from __future__ import annotations

import pytest

from companion.law.config import BarrierSet, check_events
from mavlink_msgs.profile import ProfileError, load_profile
from mavlink_msgs.scenario import LIMIT_RANGE, R_MAX, load_scenario

BASE = '''
name = "t"
description = "bounds"
profile = "paper"
duration = 1.0
[initial]
position = [0.0, 0.0, {z}]
[reference]
amplitude = [1.0, 1.0, 0.0]
omega = [0.5, 0.5, 0.0]
offset = [0.0, 0.0, -3.0]
[[barrier]]
kind = "{kind}"
center = {center}
limit = {limit}
r = {r}
{extra}
'''


def write(tmp_path, *, z=-3.0, kind="lateral_position", center="[0.0, 0.0]", limit="[2.0, 2.0]", r=4, extra=""):
    p = tmp_path / "s.toml"
    p.write_text(BASE.format(z=z, kind=kind, center=center, limit=limit, r=r, extra=extra))
    return str(p)


@pytest.mark.parametrize("r", [2, 4, 6, 8, 10, 12])
def test_every_even_r_up_to_12_loads(tmp_path, r):
    scn = load_scenario(write(tmp_path, r=r))
    assert scn.barriers[0].r == r


@pytest.mark.parametrize("r", [0, 3, 14, 1000])
def test_r_outside_2_to_12_is_refused_naming_file_and_barrier(tmp_path, r):
    path = write(tmp_path, r=r)
    with pytest.raises(ProfileError) as e:
        load_scenario(path)
    msg = str(e.value)
    assert path in msg and "#1 (lateral_position).r" in msg and str(R_MAX) in msg


@pytest.mark.parametrize("kind,center,limit,field", [
    ("lateral_position", "[0.0, 0.0]", "[2.0, 0.01]", "limit[1]"),          # below the envelope
    ("lateral_position", "[0.0, 0.0]", "[20000.0, 2.0]", "limit[0]"),       # a limit in cm for m
    ("lateral_velocity", "[0.0, 0.0]", "[100.0, 1.0]", "limit[0]"),
    ("lateral_velocity", "[1.5, 0.0]", "[1.0, 1.0]", "center[0]"),          # excludes hover
    ("altitude_velocity", "[0.9]", "[0.5]", "center"),
    ("altitude_position", "[1.0]", "[0.5]", "center"),                      # centred below ground
    ("altitude_combined", "[-3.0, 0.0]", "[2.0, 50.0]", "limit[1]"),
    ("tilt", "[0.0]", "[1.5]", "limit"),
])
def test_limits_and_centres_outside_the_envelope_are_refused(tmp_path, kind, center, limit, field):
    path = write(tmp_path, kind=kind, center=center, limit=limit)
    with pytest.raises(ProfileError) as e:
        load_scenario(path)
    assert f"({kind}).{field}:" in str(e.value) and path in str(e.value)


def test_poles_beyond_the_rate_loop_are_refused(tmp_path):
    path = write(tmp_path, kind="altitude_position", center="[-3.0]", limit="[1.0]",
                 extra="poles = [4.0, 400.0]")
    with pytest.raises(ProfileError, match=r"\(altitude_position\)\.poles"):
        load_scenario(path)


def test_start_below_ground_is_refused(tmp_path):
    path = write(tmp_path, z=0.5)
    with pytest.raises(ProfileError, match="below the ground"):
        load_scenario(path)
    assert load_scenario(write(tmp_path, z=0.0)).initial.position[2] == 0.0      # on the ground: a take-off


def test_events_are_checked_when_the_scenario_is_read(tmp_path):
    path = write(tmp_path, extra='[[event]]\nt = 4.0\nset = { QS_LP_R = 14.0 }\n')
    scn = load_scenario(path)                 # the file itself is well formed ...
    with pytest.raises(ProfileError) as e:    # ... but the event would be refused in flight
        check_events(scn, load_profile("paper"))
    assert path in str(e.value) and "t = 4 s" in str(e.value) and "QS_LP_R" in str(e.value)
    ok = write(tmp_path, extra='[[event]]\nt = 4.0\nset = { QS_LP_LIM1 = 1.5 }\n')
    check_events(load_scenario(ok), load_profile("paper"))


def test_sim_refuses_a_bad_event_before_flying(tmp_path):
    from companion.tools import sim
    scn = load_scenario(write(tmp_path, extra='[[event]]\nt = 0.9\nset = { QS_LV_LIM1 = -1.0 }\n'))
    with pytest.raises(ProfileError, match="t = 0.9 s"):
        sim.run(scn, duration=1.0)


def test_parameters_obey_the_same_bounds():
    bs = BarrierSet(load_profile("paper"))
    assert "r: must be an even integer from 2 to 12" in bs.set_param("QS_LP_R", 14.0)
    assert bs.set_param("QS_LP_R", 12.0) is None
    lo, hi = LIMIT_RANGE["lateral_velocity"]
    assert "flight envelope" in bs.set_param("QS_LV_LIM1", hi * 2)
    assert "above the ground" in bs.set_param("QS_AP_C1", 2.0)
    assert bs.get_param("QS_AP_C1") == -3.0                  # refused: the old value stays
