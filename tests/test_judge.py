"""The judge (companion/tools/metrics.py, design.md §9): the signed Euclidean distance to a barrier's set and
the figures of a flight.  Expected values come from closed forms or an independent brute-force search, never
from the code under test."""
import math

import numpy as np
import pytest

from companion.tools.metrics import TRUTH_HEADER, barrier_figures, set_distance, set_distances
from mavlink_msgs.profile import load_profile
from mavlink_msgs.scenario import BarrierConfig, Event, Initial, Reference, Scenario

PROFILE = load_profile("paper")


def test_diagonal_corner_of_an_r4_set_is_outside_though_no_axis_is():
    p = 2.0
    # (p, p): per-axis excess 0; the boundary's corner is (p, p)·2^(−1/4), √2·p·(1 − 2^(−1/4)) away.
    assert set_distance("lateral_position", (p, p), (0.0, 0.0), (p, p), 4) == pytest.approx(
        math.sqrt(2) * p * (1 - 2 ** -0.25), abs=1e-9)
    assert set_distance("lateral_position", (1.0 + p, -3.0 + p), (1.0, -3.0), (p, p), 4) == pytest.approx(0.45001289, abs=1e-8)


def test_straight_outside_an_edge_is_the_per_axis_excess():
    assert set_distance("lateral_position", (0.0, 2.7), (0.0, 0.0), (2.0, 2.0), 4) == pytest.approx(0.7, abs=1e-9)
    assert set_distance("lateral_velocity", (-1.25 - 0.3, 0.0), (0.0, 0.0), (1.25, 0.9), 4) == pytest.approx(0.3, abs=1e-9)


@pytest.mark.parametrize("s", [(0.3, -0.4), (1.0, 1.0), (3.0, 4.0), (-6.0, 8.0), (0.0, 0.0)])
def test_r2_circle_is_the_radial_distance(s):
    c, p = (0.5, -0.25), 2.0
    rho = math.hypot(s[0] - c[0], s[1] - c[1])
    assert set_distance("lateral_position", s, c, (p, p), 2) == pytest.approx(rho - p, abs=1e-9)


def test_one_dimensional_limit():
    assert set_distance("altitude_position", (-5.5,), (-3.0,), (2.0,), 4) == pytest.approx(0.5)
    assert set_distance("altitude_position", (-2.0,), (-3.0,), (2.0,), 4) == pytest.approx(-1.0)
    d = set_distances("altitude_velocity", np.array([[0.9], [-0.5]]), (0.0,), (0.75,), 4)
    assert d == pytest.approx([0.15, -0.25])


def test_tilt_is_the_angle_beyond_its_limit():
    assert set_distance("tilt", (0.7,), (0.0,), (0.6,), 4) == pytest.approx(0.1)
    assert set_distance("tilt", (0.2,), (0.0,), (0.6,), 4) == pytest.approx(-0.4)


@pytest.mark.parametrize("r, limit", [(4, (3.0, 0.7)), (12, (0.5, 4.0)), (6, (1.25, 0.9))])
def test_unequal_semi_axes_match_a_brute_force_search(r, limit):
    # 2 × 200,000 boundary points as graphs y(x) = p2·(1 − (x/p1)^r)^(1/r) and x(y), mirrored into all four
    # quadrants (not the judge's parametrisation): between them every stretch of the curve is sampled finely.
    u = np.linspace(0.0, 1.0, 200_000)
    w = (1.0 - u ** r) ** (1.0 / r)
    qx = np.concatenate([limit[0] * u, limit[0] * w])
    qy = np.concatenate([limit[1] * w, limit[1] * u])
    bx = np.concatenate([qx, -qx, qx, -qx])
    by = np.concatenate([qy, qy, -qy, -qy])
    rng = np.random.default_rng(7)
    S = rng.uniform(-1.6, 1.6, (60, 2)) * limit
    d = set_distances("lateral_position", S + (1.0, 2.0), (1.0, 2.0), limit, r)
    for (x, y), di in zip(S, d):
        brute = np.hypot(bx - x, by - y).min()
        inside = (abs(x) / limit[0]) ** r + (abs(y) / limit[1]) ** r <= 1
        assert di == pytest.approx(-brute if inside else brute, abs=1e-6)


def scenario(barriers, events=()):
    return Scenario("judge", "", "paper", 10.0, 1, 0.0, Initial(), Reference((0, 0, 0), (0, 0, 0), (0, 0, 0)),
                    tuple(barriers), tuple(events))


def columns(n, dt, **given):
    """Truth columns of a level hover at the origin, with the given columns replaced."""
    cols = {k: [0.0] * n for k in TRUTH_HEADER}
    cols["t"] = [i * dt for i in range(n)]
    cols["qw"] = [1.0] * n
    for k, v in given.items():
        cols[k] = list(v)
    return cols


def test_a_flight_that_starts_outside_enters_then_leaves():
    # ẋ limit ±1: starts at 1.5 (outside), 1.0 from row 100 (t = 1.00, on the boundary: inside), then
    # 1.2 on rows 300..349 (t = 3.00..3.49: 0.2 m/s outside for 0.50 s), then 0.5.
    n, dt = 600, 0.01
    vx = [1.5] * 100 + [1.0] * 200 + [1.2] * 50 + [0.5] * 250
    scn = scenario([BarrierConfig("lateral_velocity", (0.0, 0.0), (1.0, 1.0), 4)])
    (f,) = barrier_figures(scn, PROFILE, columns(n, dt, vx=vx))
    assert not f.started_inside
    assert f.entry_times == pytest.approx([1.0])
    assert f.rows_after_entry == 500
    assert f.excess == pytest.approx(0.2, abs=1e-9)
    assert f.worst_t == pytest.approx(3.0)
    assert f.time_outside == pytest.approx(0.5)
    assert f.min_h == pytest.approx(1 - 1.2 ** 4)
    assert f.unavoidable == pytest.approx(0.5, abs=1e-9)      # no braking model: the distance outside at start
    assert f.unavoidable_inside == 0.0                         # started outside: no credit after entry


def test_a_limit_change_starts_a_new_stretch():
    # x, y ±2 m; the vehicle hovers at x = 1.5 (0.5 m inside); at t = 2 the limit tightens to ±1 (0.5 m outside);
    # it is back at x = 0.8 from t = 3: entry 1.0 s after the change, then 0.2 m inside.
    n, dt = 500, 0.01
    x = [1.5] * 300 + [0.8] * 200
    scn = scenario([BarrierConfig("lateral_position", (0.0, 0.0), (2.0, 2.0), 4)],
                   [Event(2.0, {"QS_LP_LIM1": 1.0, "QS_LP_LIM2": 1.0})])
    (f,) = barrier_figures(scn, PROFILE, columns(n, dt, x=x))
    assert f.started_inside and f.entry_times == pytest.approx([1.0])
    assert f.rows_after_entry == 200 + 200
    assert f.excess == pytest.approx(-0.2, abs=1e-9) and f.time_outside == 0.0
    assert f.unavoidable == pytest.approx(0.5, abs=1e-9)      # at rest, 0.5 m outside the new set
    assert f.unavoidable_inside == 0.0


def test_unavoidable_overshoot_on_the_x_limit_moving_outward():
    # On x = +2 (the limit) at 1 m/s outward, no tilt barrier: the thrust range allows a tilt acos(m·g/F_max),
    # braking at g·tan of it after one rate-loop time constant 1/Kω.
    m, g, fmax, kw = 0.45, 9.81, 36.0, 20.0
    assert (PROFILE.frame.mass, PROFILE.frame.gravity, PROFILE.actuator.thrust_max, PROFILE.rate_gain[0]) == (m, g, fmax, kw)
    c = m * g / fmax
    a = g * math.sqrt(1 - c * c) / c
    expected = 1.0 / (2 * a) + 1.0 / kw
    scn = scenario([BarrierConfig("lateral_position", (0.0, 0.0), (2.0, 2.0), 4)])
    n, dt = 10, 0.01
    (f,) = barrier_figures(scn, PROFILE, columns(n, dt, x=[2.0] * n, vx=[1.0] * n))
    assert f.unavoidable == pytest.approx(expected, rel=1e-9)
    assert f.unavoidable_inside == f.unavoidable              # on the boundary (inside): the excess may reach it
    # With a tilt barrier of 0.3 rad the braking is g·tan 0.3; moving inward nothing is unavoidable.
    scn = scenario([BarrierConfig("lateral_position", (0.0, 0.0), (2.0, 2.0), 4), BarrierConfig("tilt", (0.0,), (0.3,), 4)])
    lp = barrier_figures(scn, PROFILE, columns(n, dt, x=[2.0] * n, vx=[1.0] * n))[0]
    assert lp.unavoidable == pytest.approx(1.0 / (2 * g * math.tan(0.3)) + 1.0 / kw, rel=1e-9)
    lp = barrier_figures(scn, PROFILE, columns(n, dt, x=[2.0] * n, vx=[-1.0] * n))[0]
    assert lp.unavoidable == 0.0


def test_unavoidable_altitude_overshoot_brakes_down_with_thrust_and_up_with_gravity():
    # z ±2 about −3 (NED): 0.02 m above the lower edge (z = −1.02) moving down at 2 m/s: braking F_max/m − g.
    m, g, fmax = 0.45, 9.81, 36.0
    scn = scenario([BarrierConfig("altitude_position", (-3.0,), (2.0,), 4)])
    n, dt = 10, 0.01
    (f,) = barrier_figures(scn, PROFILE, columns(n, dt, z=[-1.02] * n, vz=[2.0] * n))
    assert f.unavoidable == pytest.approx(4.0 / (2 * (fmax / m - g)) - 0.02, rel=1e-9)
    # 0.1 m below the upper edge (z = −4.9) moving up at 2 m/s: only gravity brakes.
    (f,) = barrier_figures(scn, PROFILE, columns(n, dt, z=[-4.9] * n, vz=[-2.0] * n))
    assert f.unavoidable == pytest.approx(4.0 / (2 * g) - 0.1, rel=1e-9)
