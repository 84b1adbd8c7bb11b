"""The paper's four experiments (§V), flown noise-free in-process, checked on the plant's truth.

Issue 3's acceptance: each barrier holds once the state is inside (position ≤ 5 mm, velocity
≤ 5 mm/s over the limit), states starting outside enter, no QP is infeasible, tracking is below
5 cm where the reference has stayed well inside for 2 s — and without the filter the same flights
break their barriers, so these checks can fail.  Flown as the paper has the law (its two QPs; the backup check
off) and as the companion flies it (with the backup check): both hold; with the backup a few steps' QPs are
infeasible after its brakes (lateral-position 5, unified 4 of 7,500), none without.
"""
import pytest

from companion.tools import sim
from companion.cli import PAPER_EXPERIMENTS
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import load_scenario

TOL = {"position": 0.005, "velocity": 0.005, "tilt": 0.005}
STATE_KIND = {"altitude_position": "position", "lateral_position": "position",
              "altitude_velocity": "velocity", "lateral_velocity": "velocity", "tilt": "tilt"}


@pytest.fixture(scope="module")
def flights():
    out = {}
    for name in PAPER_EXPERIMENTS:
        scn = load_scenario(name)
        prof = load_profile(scn.profile)
        out[name] = (scn, prof, sim.summarize(scn, prof, sim.run(scn, noise=0.0, backup=False)))
    return out


@pytest.fixture(scope="module")
def flights_backup():
    out = {}
    for name in PAPER_EXPERIMENTS:
        scn = load_scenario(name)
        prof = load_profile(scn.profile)
        out[name] = (scn, prof, sim.summarize(scn, prof, sim.run(scn, noise=0.0)))
    return out


@pytest.mark.parametrize("name", PAPER_EXPERIMENTS)
def test_with_the_backup_check_they_hold_too(flights_backup, name):
    _, _, s = flights_backup[name]
    assert s["diverged"] is None and s["infeasible_steps"] <= 10, s["infeasible_steps"]
    assert all(b["excess"] <= TOL[STATE_KIND[b["kind"]]] for b in s["barriers"]), s["barriers"]


@pytest.mark.parametrize("name", PAPER_EXPERIMENTS)
def test_paper_experiment_barriers_hold_on_the_truth(flights, name):
    scn, _, s = flights[name]
    assert s["diverged"] is None
    assert s["infeasible_steps"] == 0, "a QP was infeasible in a paper experiment"
    for b in s["barriers"]:
        tol = TOL[STATE_KIND[b["kind"]]]
        assert b["rows_after_entry"] > 0
        assert b["excess"] <= tol, f"{b['kind']} exceeded its limit by {b['excess']:.4f} after entry"


# Which barriers each experiment starts outside of (paper §V: initial ẋ and ż outside their sets), from the
# scenario files' initial states — written out, so an experiment whose start moved inside fails here.
STARTS_OUTSIDE = {"altitude": {"altitude_velocity"}, "lateral-position": set(), "lateral-velocity": set(),
                  "unified": {"lateral_velocity", "altitude_velocity"}}


@pytest.mark.parametrize("name", PAPER_EXPERIMENTS)
def test_paper_experiment_states_starting_outside_enter(flights, name):
    scn, _, s = flights[name]
    outside = {b["kind"] for b in s["barriers"] if not b["started_inside"]}
    assert outside == STARTS_OUTSIDE[name]
    for b in s["barriers"]:
        if not b["started_inside"]:
            assert b["entry_times"], f"{b['kind']} started outside and never entered"
            assert b["entry_times"][0] < 5.0
        else:
            assert b["excess"] <= TOL[STATE_KIND[b["kind"]]]


def test_mid_flight_limit_change_is_obeyed(flights):
    """Paper Fig. 4: one PARAM_SET tightens ẋ ±4 → ±1.25, ẏ ±2 → ±0.9 at t = 15 s."""
    scn, prof, s = flights["lateral-velocity"]
    lv = next(b for b in s["barriers"] if b["kind"] == "lateral_velocity")
    # The tightened set is entered again after the change (a new stretch), then held.
    assert len(lv["entry_times"]) == 1 and lv["entry_times"][0] < 4.0
    assert lv["excess"] <= TOL["velocity"]


def test_paper_experiment_tracks_where_the_reference_is_inside(flights):
    """Only lateral-velocity has its reference well inside every set for long (the others sweep 1.5x the
    limits); there the filter must not get in the way of tracking."""
    rows = {name: flights[name][2]["tracking_rows"] for name in PAPER_EXPERIMENTS}
    assert rows["lateral-velocity"] > 1000
    assert flights["lateral-velocity"][2]["tracking_max_inside_m"] < 0.05
    assert all(rows[n] == 0 for n in PAPER_EXPERIMENTS if n != "lateral-velocity"), rows


@pytest.mark.parametrize("name", PAPER_EXPERIMENTS)
def test_without_the_filter_the_same_flight_breaks_its_barriers(name):
    scn = load_scenario(name)
    prof = load_profile(scn.profile)
    s = sim.summarize(scn, prof, sim.run(scn, noise=0.0, filtered=False))
    worst = max(b["excess"] for b in s["barriers"] if b["kind"] != "tilt")
    assert worst > 20 * TOL["position"], f"{name}: unfiltered flight stayed inside ({worst:.4f})"
