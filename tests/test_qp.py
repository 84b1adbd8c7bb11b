"""The two QPs (paper eq:u1-qp-control, eq:u2-qp-control), their input sets and the infeasibility policy.

Why the exact 2-D search is complete (companion/law/qp.py `_project2`): the projection u* of û onto a
non-empty polygon is unique.  If û is infeasible, u* − û = Σ μ_i a_i with μ ≥ 0 over the binding rows,
and at least one binding row is violated by û — otherwise μᵀGμ = Σ μ_i (a_i·u* − a_i·û) ≤ 0 with G the
Gram matrix forces μ = 0.  So u* is the projection onto a violated line, or the vertex of a violated line
with another line.  The brute force here knows none of that: all subsets of ≤ n rows, numpy algebra.
"""
from __future__ import annotations

import itertools
import math
import random
from pathlib import Path

import numpy as np
import pytest

from companion.law.actuation import (mixer_inverse, rotor_thrusts, thrust_constraints_for, torque_input_constraints,
                                 yaw_torque_range, delivered_yaw)
from companion.law.qp import (OSQP_DEFAULT, LinearConstraint, osqp_solve, solve_projection,
                          thrust_input_constraints)
from mavlink_msgs.profile import load_profile
from companion.law import qp as qp_mod

N_RANDOM = 1200


# ---------------------------------------------------------------------------------------------- helpers

def rotor_profile(tmp: Path, arm=0.17, fmax=4.0, k=0.016):
    src = (Path(__file__).resolve().parents[1] / "mavlink_msgs" / "profiles" / "paper.toml").read_text()
    head, rest = src.split("[actuator]", 1)
    rest = rest.split("[thrust_curve]", 1)[1]
    head = head.replace("arm_length = 0.24", f"arm_length = {arm}")
    text = (head + f'[actuator]\nmodel = "rotors"\nrotor_thrust_max = {fmax}\nyaw_moment_ratio = {k}\n\n'
            + "[thrust_curve]" + rest)
    p = tmp / "rotors.toml"
    p.write_text(text)
    return load_profile(str(p))


@pytest.fixture(scope="module")
def rotors(tmp_path_factory):
    return rotor_profile(tmp_path_factory.mktemp("prof"))


def g(c, u):
    return float(np.dot(c.a, u) + c.b)


def viol_scale(c, u):
    return 1.0 + abs(c.b) + float(np.dot(np.abs(c.a), np.abs(u)))


def brute_force(u_hat, cons, tol=1e-9):
    """Best feasible point over all equality-constrained projections on ≤ n rows (numpy, no cleverness)."""
    u_hat = np.asarray(u_hat, float)
    n = len(u_hat)
    best, best_cost = None, math.inf
    for size in range(n + 1):
        for S in itertools.combinations(range(len(cons)), size):
            if size == 0:
                u = u_hat.copy()
            else:
                A = np.array([cons[i].a for i in S], float)
                b = np.array([cons[i].b for i in S], float)
                G = A @ A.T
                if np.linalg.cond(G) > 1e12:
                    continue
                lam = np.linalg.solve(G, -(A @ u_hat + b))
                u = u_hat + A.T @ lam
            if all(g(c, u) >= -tol * viol_scale(c, u) for c in cons):
                cost = float(np.sum((u - u_hat) ** 2))
                if cost < best_cost:
                    best, best_cost = u, cost
    return best


def satisfied(c, u, rel=1e-12):
    """The module's stated guarantee: ã·u + b̃ ≥ −rel·(1 + |b̃| + ‖u‖₁) on the unit-normalised row."""
    na = float(np.linalg.norm(c.a))
    return g(c, u) / na >= -rel * (1 + abs(c.b) / na + float(np.sum(np.abs(u))))


def check_kkt(u_hat, cons, r, tol=1e-9):
    u, u_hat = np.asarray(r.u), np.asarray(u_hat, float)
    mu = np.asarray(r.multipliers)
    scale = 1.0 + float(np.max(np.abs(u_hat)))
    # primal feasibility: exact to rounding (1e-12 relative), not to a solver tolerance
    for c in cons:
        assert np.linalg.norm(c.a) == 0 or satisfied(c, u), (c, g(c, u))
    assert np.all(mu >= 0.0)
    A = np.array([c.a for c in cons], float)
    assert np.linalg.norm(u - u_hat - A.T @ mu) <= tol * scale              # stationarity
    for c, m in zip(cons, mu):                                               # complementary slackness
        assert abs(m * g(c, u)) <= tol * scale * (1 + np.linalg.norm(c.a) * m)


def random_barrier(rng, n, centre, spread):
    """A half-plane through a random point near the input set, with occasional degeneracies."""
    kind = rng.random()
    if n == 1:
        a = (rng.choice([-1, 1]) * 10 ** rng.uniform(-3, 2),)
    else:
        th = rng.uniform(0, 2 * math.pi)
        s = 10 ** rng.uniform(-3, 2)
        a = (s * math.cos(th), s * math.sin(th))
        if kind < 0.08:                                   # parallel to an axis (box edge)
            a = (s, 0.0) if rng.random() < 0.5 else (0.0, -s)
    p = [centre + rng.uniform(-spread, spread) for _ in range(n)]
    b = -sum(ai * pi for ai, pi in zip(a, p))
    if 0.08 <= kind < 0.12:                               # vanishing input gain (r = 4 centre line)
        a = tuple(x * 1e-14 for x in a)
        b = rng.uniform(-1, 1)
    elif 0.12 <= kind < 0.14:
        a, b = tuple(0.0 for _ in a), abs(b)
    return LinearConstraint(a, b, 2)


def thrust_instance(rng):
    F_max = rng.uniform(10, 50)
    cons = thrust_input_constraints(F_max) + [random_barrier(rng, 1, F_max / 2, F_max * 0.7)
                                              for _ in range(rng.randint(1, 4))]
    if rng.random() < 0.1:
        cons.append(cons[-1])                             # duplicate row
    return (rng.uniform(-10, F_max + 10),), cons


def torque_instance(rng, ideal, rotors):
    if rng.random() < 0.5:
        cons, _ = torque_input_constraints(ideal, 0.0, 0.0)
        spread = 20.0
    else:
        fmax = rotors.actuator.rotor_thrust_max
        F = rng.choice([rng.uniform(0, 4 * fmax), 0.0, 4 * fmax, 2 * fmax]) if rng.random() < 0.2 \
            else rng.uniform(0, 4 * fmax)
        cons, _ = torque_input_constraints(rotors, F, rng.uniform(-0.1, 0.1))
        spread = rotors.actuator.torque_max[0]
    bars = [random_barrier(rng, 2, 0.0, spread) for _ in range(rng.randint(1, 4))]
    if rng.random() < 0.1:                                # nearly parallel pair through one point
        a = bars[0].a
        e = 1e-10
        bars.append(LinearConstraint((a[0] * math.cos(e) - a[1] * math.sin(e), a[0] * math.sin(e) + a[1] * math.cos(e)),
                                     bars[0].b, 2))
    if rng.random() < 0.1:                                # barrier through a vertex of the input set
        v = brute_force((spread * 3, spread * 3), cons)
        if v is not None:
            th = rng.uniform(0, 2 * math.pi)
            a = (math.cos(th), math.sin(th))
            bars.append(LinearConstraint(a, -float(np.dot(a, v)), 2))
    cons = cons + bars
    u = (rng.uniform(-2, 2) * spread, rng.uniform(-2, 2) * spread)
    return u, cons


def compare_with_brute_force(u_hat, cons):
    r = solve_projection(u_hat, cons)
    bf = brute_force(u_hat, cons)
    if r.status == "optimal":
        assert bf is not None
        check_kkt(u_hat, cons, r)
        assert np.linalg.norm(np.asarray(r.u) - bf) <= 1e-8 * (1 + np.linalg.norm(u_hat))
        return True
    # the exact solver says infeasible: the (strict) brute force must agree
    assert brute_force(u_hat, cons, tol=1e-13) is None, (u_hat, cons)
    return False


# ---------------------------------------------------------------------------------------------- QPs

def test_thrust_qp_matches_brute_force_and_kkt():
    rng = random.Random(11)
    n_opt = sum(compare_with_brute_force(*thrust_instance(rng)) for _ in range(N_RANDOM))
    assert n_opt >= 500, n_opt       # enough feasible instances for the KKT check to mean something


def test_torque_qp_matches_brute_force_and_kkt(rotors):
    rng = random.Random(12)
    ideal = load_profile("paper")
    n_opt = sum(compare_with_brute_force(*torque_instance(rng, ideal, rotors)) for _ in range(N_RANDOM))
    assert n_opt >= 500, n_opt


def test_slack_constraints_return_nominal_bit_identical(rotors):
    rng = random.Random(13)
    ideal = load_profile("paper")
    for _ in range(500):
        cons, _ = torque_input_constraints(ideal if rng.random() < 0.5 else rotors, rng.uniform(2, 14), 0.0)
        u = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5))
        cons = cons + [LinearConstraint((rng.gauss(0, 1), rng.gauss(0, 1)), rng.uniform(5, 50), 2) for _ in range(3)]
        if min(g(c, u) for c in cons) <= 0:
            continue
        r = solve_projection(u, cons)
        assert r.status == "optimal" and r.u == u and r.active == () and all(s == 0 for s in r.slack)
        F = (rng.uniform(1, 35),)
        r = solve_projection(F, thrust_input_constraints(36.0) + [LinearConstraint((1.0,), 1.0 - F[0] + 0.5, 2)])
        assert r.u == F


def test_degenerate_rows():
    box = thrust_input_constraints(36.0)
    # a = 0, b >= 0: always satisfied, nominal untouched
    r = solve_projection((12.0,), box + [LinearConstraint((0.0,), 0.0, 2), LinearConstraint((1e-20,), 3.0, 2)])
    assert r.status == "optimal" and r.u == (12.0,)
    # a = 0, b < 0: can never hold -> relaxed (reported), input unchanged by it, never a crash
    r = solve_projection((12.0,), box + [LinearConstraint((0.0,), -2.0, 3)])
    assert r.status == "relaxed" and r.relaxed == (2,) and r.slack[2] == 2.0 and r.u == (12.0,)
    # parallel and duplicate lines in 2-D
    sq = [LinearConstraint(a, 1.0, 0) for a in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))]
    dup = [LinearConstraint((1.0, 1.0), -1.0, 2)] * 3 + [LinearConstraint((2.0, 2.0), -2.0, 2)]
    r = solve_projection((-3.0, 0.2), sq + dup)
    assert r.status == "optimal"
    assert r.u == pytest.approx((0.0, 1.0), abs=1e-14)        # corner of the segment x + y = 1 in the box
    assert np.allclose(brute_force((-3.0, 0.2), sq + dup), r.u, atol=1e-12)
    r = solve_projection((0.2, 0.1), sq + dup)
    assert r.u == pytest.approx((0.55, 0.45), abs=1e-14)


# ---------------------------------------------------------------------------------------------- OSQP

def max_violation(u, cons):
    return max(0.0, max(-g(c, u) / np.linalg.norm(c.a) for c in cons if np.linalg.norm(c.a) > 0))


def test_osqp_agrees_with_exact_and_defaults_are_not_exact(rotors, capsys):
    rng = random.Random(14)
    ideal = load_profile("paper")
    worst_tight = worst_default = worst_diff = 0.0
    count = 0
    while count < 300:
        u, cons = thrust_instance(rng) if count % 2 else torque_instance(rng, ideal, rotors)
        cons = [c for c in cons if np.linalg.norm(c.a) > 1e-6]
        ex = solve_projection(u, cons)
        if ex.status != "optimal":
            continue
        count += 1
        tight = solve_projection(u, cons, backend="osqp")
        assert tight.status == "optimal"
        worst_diff = max(worst_diff, float(np.linalg.norm(np.subtract(tight.u, ex.u))) / (1 + np.linalg.norm(u)))
        worst_tight = max(worst_tight, max_violation(tight.u, cons))
        x, _, _ = osqp_solve(u, [c.a for c in cons], [c.b for c in cons], OSQP_DEFAULT)
        worst_default = max(worst_default, max_violation(x, cons))
    assert worst_diff <= 1e-7
    assert worst_tight <= 1e-8
    assert worst_default > 10 * worst_tight
    with capsys.disabled():
        print(f"\n[qp] OSQP max constraint violation (input units) over {count} instances: "
              f"defaults {worst_default:.2e}, tight {worst_tight:.2e}; |u_osqp - u_exact| <= {worst_diff:.1e}")


# ---------------------------------------------------------------------------------------------- policy

def test_policy_thrust_lowest_priority_relaxed_first():
    box = thrust_input_constraints(36.0)
    up = LinearConstraint((1.0,), -20.0, 3, "F>=20")          # velocity barrier wants F >= 20
    down = LinearConstraint((-1.0,), 10.0, 2, "F<=10")        # position barrier wants F <= 10
    r = solve_projection((15.0,), box + [up, down])
    assert r.status == "relaxed" and r.u == (10.0,) and r.relaxed == (2,)
    assert r.slack[2] == pytest.approx(10.0) and r.margins == ((3, pytest.approx(10.0)),)
    # swap priorities: now the other gives way
    r = solve_projection((15.0,), box + [LinearConstraint(up.a, up.b, 2), LinearConstraint(down.a, down.b, 3)])
    assert r.status == "relaxed" and r.u == (20.0,) and r.relaxed == (3,)


def test_policy_hard_limits_exact_and_cascade_of_classes():
    box = thrust_input_constraints(36.0)
    cons = box + [LinearConstraint((1.0,), -40.0, 2), LinearConstraint((-1.0,), 30.0, 3)]
    r = solve_projection((35.0,), cons)
    # class 2 cannot hold even alone (F >= 40 > F_max): relaxed to the limit; class 3 then gives way too
    assert r.status == "relaxed" and r.u == (36.0,)
    assert r.margins == ((2, pytest.approx(4.0)), (3, pytest.approx(6.0))) and r.relaxed == (2, 3)


def test_policy_torque_box():
    cons, _ = torque_input_constraints(load_profile("paper"), 4.4, 0.0)
    cons = cons + [LinearConstraint((1.0, 0.0), -25.0, 2, "needs tau_x >= 25"),
                   LinearConstraint((0.0, -1.0), 3.0, 1, "tilt: tau_y <= 3")]
    r = solve_projection((0.0, 10.0), cons)
    assert r.status == "relaxed" and r.relaxed == (4,)
    assert r.u == pytest.approx((20.0, 3.0), abs=1e-12) and r.u[0] <= 20.0 and r.u[1] <= 3.0
    assert r.slack[4] == pytest.approx(5.0)


def test_policy_infeasible_inputs_uses_safe_default():
    cons = [LinearConstraint((1.0,), 0.0, 0), LinearConstraint((-1.0,), -2.0, 0), LinearConstraint((1.0,), -5.0, 2)]
    r = solve_projection((3.0,), cons, safe_default=(0.0,))
    assert r.status == "infeasible_inputs" and r.u[0] == pytest.approx(-1.0)  # F >= 0, F <= -2: met half-way
    r = solve_projection((3.0, 3.0), [LinearConstraint((0.0, 0.0), -1.0, 0), LinearConstraint((1.0, 0.0), 1.0, 0)],
                         safe_default=(-4.0, 0.5))
    assert r.status == "infeasible_inputs" and r.u == pytest.approx((-1.0, 0.5))


def least_margin_lp(hard, soft, n):
    from scipy.optimize import linprog
    A, ub = [], []
    for c in hard:
        na = np.linalg.norm(c.a)
        A.append([-x / na for x in c.a] + [0.0]); ub.append(c.b / na)
    for c in soft:
        na = np.linalg.norm(c.a)
        A.append([-x / na for x in c.a] + [-1.0]); ub.append(c.b / na)
    res = linprog([0.0] * n + [1.0], A_ub=A, b_ub=ub, bounds=[(None, None)] * n + [(0, None)], method="highs",
                  options=dict(primal_feasibility_tolerance=1e-10, dual_feasibility_tolerance=1e-10))
    return res.fun


def test_policy_random_infeasible(rotors):
    """Random instances with conflicting barriers: hard rows exact, every relaxed class within its margin,
    each margin the least possible (scipy LP), classes above kept exact, the nominal never returned."""
    rng = random.Random(15)
    ideal = load_profile("paper")
    seen = 0
    for _ in range(3000):
        u, cons = torque_instance(rng, ideal, rotors) if rng.random() < 0.7 else thrust_instance(rng)
        n = len(u)
        cons = [LinearConstraint(c.a, c.b, rng.choice([1, 2, 3]) if c.priority else 0) for c in cons
                if np.linalg.norm(c.a) > 1e-6]
        r = solve_projection(u, cons)
        if r.status != "relaxed":
            continue
        seen += 1
        hard = [c for c in cons if c.priority == 0]
        for c in hard:
            assert satisfied(c, r.u), (c, g(c, r.u))
        margins = dict(r.margins)
        relaxed_classes = sorted(margins)
        exact_classes = [p for p in (1, 2, 3) if p < relaxed_classes[0]]
        for c in cons:
            if c.priority in exact_classes:
                assert satisfied(c, r.u)
        fixed = hard + [c for c in cons if c.priority in exact_classes]
        # the first relaxed class really could not be kept (with everything above it)
        first = [c for c in cons if c.priority == relaxed_classes[0]]
        assert least_margin_lp(fixed, first, n) > 1e-9
        for p in sorted({c.priority for c in cons} - {0} - set(exact_classes)):
            cls = [c for c in cons if c.priority == p]
            t = margins.get(p, 0.0)
            assert t == pytest.approx(least_margin_lp(fixed, cls, n), abs=1e-7, rel=1e-7)
            for c in cls:
                assert -g(c, r.u) / np.linalg.norm(c.a) <= t * (1 + 1e-9) + 1e-9
            fixed += [LinearConstraint(c.a, c.b + (t * (1 + 1e-12) + 1e-12) * np.linalg.norm(c.a), 0) for c in cls]
        # the nominal is returned only if it is itself the solution of the relaxed problem
        if r.u == u:
            assert all(g(c, u) >= -1e-9 for c in fixed)
        # the OSQP backend follows the same class order with penalised slacks (W = 1e6): its hard rows
        # hold only to its convergence (measured worst ~4e-8), which is why the exact policy is the reference
        ro = solve_projection(u, cons, backend="osqp")
        assert ro.status == "relaxed"
        if ro.candidates < qp_mod.OSQP_TIGHT["max_iter"]:    # (not when OSQP ran out of iterations)
            for c in hard:
                assert satisfied(c, ro.u, rel=1e-6)
        if seen >= 150:
            break
    assert seen >= 100, seen


# ---------------------------------------------------------------------------------------------- rotors

def test_rotor_polygon_maps_to_rotor_limits(rotors):
    """The polygon is the (τx, τy) the rotors reach at F* with no yaw; the plant's mixer (roll/pitch, then
    thrust, then yaw in the headroom) delivers every point of it with F* exactly, whatever yaw is asked,
    and the yaw it delivers is delivered_yaw's."""
    from plant.actuators import RotorModel
    mixer = RotorModel(rotors.mixer(), rotors.actuator.rotor_thrust_max)
    rng = random.Random(16)
    fmax = rotors.actuator.rotor_thrust_max
    tmax = rotors.actuator.torque_max[0]
    A = np.array(rotors.mixer())
    assert np.allclose(np.array(mixer_inverse(rotors)) @ A, np.eye(4), atol=1e-12)
    for _ in range(300):
        F = rng.uniform(0, 4 * fmax)
        tz = rng.uniform(-0.2, 0.2)
        cons, tz_clipped = torque_input_constraints(rotors, F, tz)
        lo, hi = yaw_torque_range(rotors, F)
        assert lo <= tz_clipped <= hi
        # every vertex of the polygon is a rotor split within [0, fmax] with no yaw
        verts = []
        for c1, c2 in itertools.combinations(cons, 2):
            M = np.array([c1.a, c2.a])
            if abs(np.linalg.det(M)) < 1e-12:
                continue
            v = np.linalg.solve(M, [-c1.b, -c2.b])
            if all(g(c, v) >= -1e-12 for c in cons):
                verts.append(v)
        assert verts
        for v in verts:
            f = rotor_thrusts(rotors, F, v[0], v[1], 0.0)
            assert all(-1e-12 <= fi <= fmax + 1e-12 for fi in f)
        # random points: accepted <=> rotor thrusts in range (away from the boundary by 1e-9)
        for _ in range(20):
            p = (rng.uniform(-tmax, tmax), rng.uniform(-tmax, tmax))
            f = rotor_thrusts(rotors, F, p[0], p[1], 0.0)
            inside = all(1e-9 < fi < fmax - 1e-9 for fi in f)
            outside = any(fi < -1e-9 or fi > fmax + 1e-9 for fi in f)
            acc = all(g(c, p) >= 0 for c in cons)
            assert (inside and acc) or (outside and not acc) or not (inside or outside)
        # the QP's output at that thrust is what the plant's mixer delivers, with F* exact
        u = (rng.uniform(-2, 2) * tmax, rng.uniform(-2, 2) * tmax)
        r = solve_projection(u, cons)
        assert r.status == "optimal"
        F_out, tau_out = mixer.apply(F, (r.u[0], r.u[1], tz))
        assert F_out == pytest.approx(F, abs=1e-9)
        assert tau_out[:2] == pytest.approx(r.u, abs=1e-9)
        assert tau_out[2] == pytest.approx(delivered_yaw(rotors, F, r.u[0], r.u[1], tz), abs=1e-9)
        assert abs(tau_out[2]) <= abs(tz) + 1e-12


def test_yaw_relaxation(rotors):
    from scipy.optimize import linprog
    fmax = rotors.actuator.rotor_thrust_max
    k = rotors.actuator.yaw_moment_ratio
    yaw_row = rotors.mixer()[3]
    for F in (0.0, 1.0, 5.0, 8.0, 11.0, 16.0):
        lo, hi = yaw_torque_range(rotors, F)
        assert hi == pytest.approx(k * min(F, 4 * fmax - F), abs=1e-15) and lo == pytest.approx(-hi, abs=1e-15)
        lp = linprog(-np.array(yaw_row), A_eq=[[1, 1, 1, 1]], b_eq=[F], bounds=[(0, fmax)] * 4, method="highs")
        assert -lp.fun == pytest.approx(hi, abs=1e-12)
        # within range: unchanged; beyond: clipped toward 0 to the bound, never past 0
        _, t = torque_input_constraints(rotors, F, 0.5 * hi)
        assert t == 0.5 * hi
        _, t = torque_input_constraints(rotors, F, hi + 1.0)
        assert t == hi
        _, t = torque_input_constraints(rotors, F, lo - 1.0)
        assert t == lo
        # the polygon is never empty (at 0 or 4 f_max a point), and the yaw the mixer then has room for
        # keeps every rotor in range
        cons, t = torque_input_constraints(rotors, F, 10.0)
        r = solve_projection((0.3, -0.2), cons)
        assert r.status == "optimal"
        yaw = delivered_yaw(rotors, F, *r.u, t)
        assert 0.0 <= yaw <= t
        assert all(-1e-12 <= f <= fmax + 1e-12 for f in rotor_thrusts(rotors, F, *r.u, yaw))
    # F* = 0: the only reachable torque is zero
    cons, t = torque_input_constraints(rotors, 0.0, 0.3)
    r = solve_projection((1.0, -1.0), cons)
    assert t == 0.0 and r.status == "optimal" and r.u == pytest.approx((0.0, 0.0), abs=1e-12)


def test_ideal_profile_sets():
    p = load_profile("paper")
    assert [c.b for c in thrust_constraints_for(p)] == [0.0, 36.0]
    cons, tz = torque_input_constraints(p, 4.4, 25.0)
    assert tz == 20.0 and len(cons) == 4 and all(c.priority == 0 for c in cons)
    r = solve_projection((30.0, -30.0), cons)
    assert r.u == (20.0, -20.0) and r.status == "optimal"


@pytest.mark.parametrize("n", [1, 2])
def test_least_margin_numpy_batch_equals_the_vertex_loop(n, monkeypatch):
    """The relaxation LP's two implementations (loop for few vertices, numpy batch for many) agree."""
    rng = random.Random(7 + n)

    def rows(k):
        out = []
        for i in range(k):
            a = [rng.gauss(0, 1) for _ in range(n)]
            na = math.sqrt(sum(x * x for x in a))
            out.append((tuple(x / na for x in a), rng.uniform(-3, 3), i))
        return out
    checked = 0
    for _ in range(150):
        hard, soft = rows(rng.randint(0, 9)), rows(rng.randint(1, 6))
        monkeypatch.setattr(qp_mod, "VECTOR_MIN_VERTICES", 10**9)
        loop = qp_mod._least_margin(hard, soft, n, 10.0)
        monkeypatch.setattr(qp_mod, "VECTOR_MIN_VERTICES", 0)
        batch = qp_mod._least_margin(hard, soft, n, 10.0)
        assert (loop is None) == (batch is None)
        if loop is not None:
            assert batch == pytest.approx(loop, rel=1e-12, abs=1e-12)
            checked += 1
    assert checked > 40          # instances whose hard rows are feasible (the rest agree on None)
