"""The paper's two small QPs (Alg. 1 and 2), solved exactly, and the infeasibility policy.

Both QPs are Euclidean projections of a nominal input û onto a convex set given by half-planes
``a·u + b ≥ 0`` (identity Hessian):

* thrust QP, eq:u1-qp-control: ``min ½(F − F̂)²``  s.t. altitude barriers, ``0 ≤ F ≤ F_max`` (n = 1);
* torque QP, eq:u2-qp-control: ``min ½‖M − M̂‖²`` s.t. lateral barriers and the input set (n = 2).

A safety filter that is approximately right is not a safety filter (issue 3): OSQP at its default
tolerances leaves barrier constraints violated by ~1e-3.  So n = 1 and n = 2 are solved **exactly**
(closed form / finite active-set enumeration in plain Python floats, which beat numpy at these sizes);
a constraint is satisfied when ``ã·u + b̃ ≥ −1e-12·(1 + |b̃| + ‖u‖₁)`` with the row normalised to
``‖ã‖ = 1`` — i.e. to rounding, in input units (N, N·m).  ``backend="osqp"`` solves any n with tight
settings and is the cross-check (tests/test_qp.py proves the two agree).

Degenerate rows.  A row with ``‖a‖ ≤ 1e-12·|b|`` (its line lies more than 1e12 input units from the
origin, far beyond any physical input; this includes ``a = 0``) is judged by the sign of ``b`` alone:
``b ≥ 0`` is always satisfied and dropped; ``b < 0`` can never be met — it is reported as relaxed
with slack ``−b`` (or makes the inputs inconsistent if it is a hard row).  With r = 4 barriers this
is the centre-line case of design §3, where the input gain vanishes.

Infeasibility policy (the paper's open problem, §VI).  The QP never falls back to the nominal.
Each constraint carries a priority: 0 = hard (actuator limits, never relaxed), then 1, 2, 3, …
(the caller's convention: 1 safety-critical e.g. tilt, 2 position, 3 velocity barriers; larger =
less important).  If the full problem is infeasible:

1. Find the least-important classes that must give way: the smallest set ``{c ≥ c0}`` such that the
   hard rows plus every class ``< c0`` are feasible.  Those classes stay exact.
2. Relax the classes ``c0, c0+1, …`` lexicographically: class ``c`` is shifted by the **smallest
   common margin** ``t_c ≥ 0`` (input units, rows normalised) that makes it consistent with
   everything more important (hard rows, exact classes, already-shifted classes):
   ``t_c = min t  s.t.  hard ∧ exact ∧ shifted-so-far ∧ {ã_i·u + b̃_i ≥ −t, i ∈ c}``.
   That is an LP in (u, t), solved exactly by vertex enumeration.  Hence no constraint of a relaxed
   class is violated by more than ``t_c``, and no smaller bound was possible.
3. Project û exactly onto the resulting (non-empty) set.  Hard rows hold exactly.

Why a min-max margin rather than weighted squared slacks (Σ w s²): it is the W → ∞ limit made
exact — the bound on every relaxed constraint is the least achievable, strictly lexicographic in
priority, and step 3 is the same exact projection, so hard rows are exact, not exact-to-1/W.
If even the hard rows are inconsistent (e.g. inconsistent limits), they are shifted the same way
by their least margin t_0 and the caller's ``safe_default`` (default: û) is projected onto that
minimally inflated input set; barriers are then only reported (status ``"infeasible_inputs"``).
"""
from __future__ import annotations

import contextlib
import itertools
import math
import os
import sys
import time
from dataclasses import dataclass

REL_TOL = 1e-12          # feasibility tolerance, relative (see module docstring)
DEGENERATE = 1e-12       # ‖a‖ ≤ DEGENERATE·|b|: row judged by the sign of b alone
PARALLEL = 1e-14         # |sin angle| between unit normals below which two lines are parallel


@dataclass(frozen=True, slots=True)
class LinearConstraint:
    """``a·u + b ≥ 0``; priority 0 = hard (never relaxed), larger = relaxed earlier."""

    a: tuple[float, ...]
    b: float
    priority: int = 2
    name: str = ""


@dataclass(frozen=True, slots=True)
class QPResult:
    u: tuple[float, ...]
    status: str                          # "optimal" | "relaxed" | "infeasible_inputs"
    active: tuple[int, ...]              # indices binding at u (a·u + b = 0 to tolerance)
    slack: tuple[float, ...]             # per constraint: max(0, −(a·u + b)), 0 if satisfied
    relaxed: tuple[int, ...]             # indices of constraints in relaxed classes (or never-satisfiable rows)
    multipliers: tuple[float, ...] = ()  # KKT μ_i ≥ 0 with u − û = Σ μ_i a_i (raw rows; "optimal" only)
    margins: tuple[tuple[int, float], ...] = ()   # (priority, t_c) per relaxed class, input units
    candidates: int = 0                  # exact: candidate points examined; osqp: iterations
    solve_time: float = 0.0              # s, wall clock
    backend: str = "exact"

    @property
    def feasible(self) -> bool:
        return self.status == "optimal"


# ----------------------------------------------------------------------------------------------
# Rows: internal normalised form (ã, b̃, index) with ‖ã‖ = 1.

def _tol(b: float, u) -> float:
    if len(u) == 2:                      # the torque QP (the hot path): no generator
        return REL_TOL * (1.0 + abs(b) + (abs(u[0]) + abs(u[1])))
    return REL_TOL * (1.0 + abs(b) + sum(abs(x) for x in u))


def _normalise(constraints, n):
    """Split into normalised rows and degenerate rows; validate shapes and finiteness."""
    rows, degenerate = [], []
    for k, c in enumerate(constraints):
        a = tuple(map(float, c.a))
        b = float(c.b)
        if len(a) != n:
            raise ValueError(f"constraint {k} ({c.name!r}): a has {len(a)} entries, u has {n}")
        # fast path: a sum of finite floats is finite unless it overflows (then the slow check decides)
        if not math.isfinite(math.fsum(a) + b) and not (all(math.isfinite(x) for x in a) and math.isfinite(b)):
            raise ValueError(f"constraint {k} ({c.name!r}): non-finite data a={a}, b={b}")
        na = math.sqrt(a[0] * a[0] + a[1] * a[1]) if n == 2 else math.sqrt(sum(x * x for x in a))
        if na <= DEGENERATE * abs(b) or na == 0.0:
            degenerate.append((k, b))
        else:
            rows.append((tuple(x / na for x in a), b / na, k))
    return rows, degenerate


def _satisfied(row, u) -> bool:
    a, b, _ = row
    if len(u) == 2:
        return a[0] * u[0] + a[1] * u[1] + b >= -REL_TOL * (1.0 + abs(b) + (abs(u[0]) + abs(u[1])))
    return sum(ai * ui for ai, ui in zip(a, u)) + b >= -_tol(b, u)


# ----------------------------------------------------------------------------------------------
# Exact projections.  Each returns (u, [(row index k, μ̃)], candidates) or None if the set is empty.

def _project1(u0: float, rows):
    """n = 1: the rows are bounds u ≥ −b̃ (ã = +1) or u ≤ b̃ (ã = −1); clip to their intersection."""
    lo, hi, klo, khi = -math.inf, math.inf, -1, -1
    for (a,), b, k in rows:
        if a > 0.0:
            if -b > lo:
                lo, klo = -b, k
        elif b < hi:
            hi, khi = b, k
    if lo > hi + REL_TOL * (1.0 + abs(lo) + abs(hi)):
        return None
    if u0 < lo:                     # pushed up by the binding lower bound: μ̃ = lo − û
        return (lo,), [(klo, lo - u0)], 1
    if u0 > hi:
        return (hi,), [(khi, u0 - hi)], 1
    return (u0,), [], 1             # every row slack: û returned bit-identical


def _project2(ux: float, uy: float, rows):
    """n = 2: exact active-set search over the candidates of a 2-variable projection.

    The minimiser is unique.  If û is infeasible its active set is non-empty and (shown in the tests'
    docstring) contains a row that û violates, so the candidates are: the projection onto each
    violated line (optimal as soon as it is feasible, since every feasible point lies beyond that
    line), else the vertices of a violated line with any other line; the cheapest feasible one wins.
    """
    viol = [r for r in rows if r[0][0] * ux + r[0][1] * uy + r[1] < -_tol(r[1], (ux, uy))]
    if not viol:
        return (ux, uy), [], 1      # bit-identical nominal
    ncand = 1
    for (ax, ay), b, k in viol:
        g = ax * ux + ay * uy + b                     # < 0
        p = (ux - g * ax, uy - g * ay)
        ncand += 1
        if all(_satisfied(r, p) for r in rows):
            return p, [(k, -g)], ncand
    best, best_cost, best_mu = None, math.inf, None
    vk = {r[2] for r in viol}
    for ri in viol:
        (aix, aiy), bi, ki = ri
        for rj in rows:
            (ajx, ajy), bj, kj = rj
            if kj == ki or (kj in vk and kj < ki):    # each unordered pair once
                continue
            det = aix * ajy - aiy * ajx
            if abs(det) <= PARALLEL:                  # parallel or duplicate lines: no vertex
                continue
            x = (-bi * ajy + bj * aiy) / det
            y = (-aix * bj + ajx * bi) / det
            ncand += 1
            cost = (x - ux) ** 2 + (y - uy) ** 2
            if cost >= best_cost:
                continue
            p = (x, y)
            if all(_satisfied(r, p) for r in rows):
                # μ̃ from u − û = μi ãi + μj ãj (Cramer on the same 2×2)
                dx, dy = x - ux, y - uy
                mi = (dx * ajy - dy * ajx) / det
                mj = (aix * dy - aiy * dx) / det
                best, best_cost, best_mu = p, cost, [(ki, mi), (kj, mj)]
    if best is None:
        return None
    if min(m for _, m in best_mu) < 0.0:
        best_mu = _conic_multipliers(ux, uy, best, rows, best_mu)
    return best, best_mu, ncand


def _conic_multipliers(ux, uy, p, rows, fallback):
    """Degenerate vertex (≥ 3 lines through it): the pair that found it may give a μ < 0, yet some pair
    (or single) of the binding rows gives μ ≥ 0 (KKT holds for linear rows; Carathéodory in 2-D)."""
    dx, dy = p[0] - ux, p[1] - uy
    binding = [r for r in rows if abs(r[0][0] * p[0] + r[0][1] * p[1] + r[1]) <= _tol(r[1], p)]
    for (ax, ay), _, k in binding:          # single row: u − û parallel to ã, pointing along it
        m = dx * ax + dy * ay
        if m >= 0.0 and abs(dx * ay - dy * ax) <= REL_TOL * (1.0 + abs(dx) + abs(dy)):
            return [(k, m)]
    for ((aix, aiy), _, ki), ((ajx, ajy), _, kj) in itertools.combinations(binding, 2):
        det = aix * ajy - aiy * ajx
        if abs(det) <= PARALLEL:
            continue
        mi = (dx * ajy - dy * ajx) / det
        mj = (aix * dy - aiy * dx) / det
        if mi >= 0.0 and mj >= 0.0:
            return [(ki, mi), (kj, mj)]
    return fallback


def _project(u0, rows):
    if len(u0) == 1:
        return _project1(u0[0], rows)
    return _project2(u0[0], u0[1], rows)


# ----------------------------------------------------------------------------------------------
# Least common margin t (the policy's LP), exact by vertex enumeration in (u, t).

def _det3(a, b, c):
    return (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))


def _vertex(M, r):
    """Solve the (n+1)×(n+1) system M·x = r (n ≤ 2) by Cramer's rule; None if (near) singular.

    Rows of M are unit normals lifted by 0 or 1 in t, so |det| is a meaningful scale-free test."""
    if len(r) == 2:
        (a, b), (c, d) = M
        det = a * d - b * c
        if abs(det) <= PARALLEL:
            return None
        return ((r[0] * d - b * r[1]) / det, (a * r[1] - c * r[0]) / det)
    det = _det3(*M)
    if abs(det) <= PARALLEL:
        return None
    out = []
    for j in range(3):
        cj = [list(row) for row in M]
        for i in range(3):
            cj[i][j] = r[i]
        out.append(_det3(*cj) / det)
    return tuple(out)


def _bounded(rows, n) -> bool:
    """Is {ã·u + b̃ ≥ 0} bounded?  Iff the normals positively span Rⁿ (no open half-space gap)."""
    if n == 1:
        return any(r[0][0] > 0 for r in rows) and any(r[0][0] < 0 for r in rows)
    ang = sorted(math.atan2(r[0][1], r[0][0]) for r in rows)
    if len(ang) < 3:
        return False
    gaps = [b - a for a, b in zip(ang, ang[1:])] + [ang[0] + 2 * math.pi - ang[-1]]
    return max(gaps) < math.pi - 1e-9


def _least_margin(hard, soft, n, scale):
    """min t ≥ 0 s.t. hard rows hold and soft rows hold shifted by t; None if hard rows are empty.

    An optimal vertex of {(u, t)} has n + 1 tight rows, at least one soft (a vertex of hard rows only
    carries no t).  If the hard rows are unbounded a far box (|u_i| ≤ 1e9·scale) makes the polyhedron
    pointed, so an optimal vertex exists.  Soft rows first: the tuples with a soft row are exactly the
    combinations whose first index is < len(soft).
    """
    if not soft:
        return 0.0
    box = []
    if not _bounded(hard, n):
        big = 1e9 * scale
        for i in range(n):
            e = tuple(1.0 if j == i else 0.0 for j in range(n))
            box += [(e, big, -1), (tuple(-x for x in e), big, -1)]
    H = hard + box
    lifted = [(a + (1.0,), b) for a, b, _ in soft] + [(a + (0.0,), b) for a, b, _ in H]
    ns = len(soft)
    if len(_combos(len(lifted), n + 1, ns)) >= VECTOR_MIN_VERTICES:
        return _least_margin_vectorised(lifted, ns, H, soft, n)
    best = math.inf
    for combo in itertools.combinations(range(len(lifted)), n + 1):
        if combo[0] >= ns:
            break                                   # combinations are lexicographic: no soft row left
        sol = _vertex([lifted[i][0] for i in combo], [-lifted[i][1] for i in combo])
        if sol is None or sol[-1] >= best:
            continue
        u, t = sol[:-1], max(sol[-1], 0.0)
        if all(_satisfied(r, u) for r in H) and \
                all(sum(x * y for x, y in zip(a, u)) + b + t >= -_tol(b, u) for a, b, _ in soft):
            best = t
    return None if best == math.inf else best


# Above this many candidate vertices numpy's batch beats the loop (a relaxed torque QP against the mixer
# polygon has ~300; measured: 0.9 ms -> ~0.1 ms); below it numpy's per-call overhead dominates.
VECTOR_MIN_VERTICES = 48
_COMBOS: dict = {}


def _combos(m: int, k: int, ns: int):
    """The k-subsets of range(m) whose first index is a soft row (< ns), as an int array (cached)."""
    key = (m, k, ns)
    c = _COMBOS.get(key)
    if c is None:
        import numpy as np
        c = np.array([t for t in itertools.combinations(range(m), k) if t[0] < ns], dtype=np.intp).reshape(-1, k)
        _COMBOS[key] = c
    return c


def _least_margin_vectorised(lifted, ns, H, soft, n):
    """_least_margin's vertex enumeration as one numpy batch: the same vertices (Cramer's rule, the same
    singularity test), the same tolerances, the least t over the feasible ones."""
    import numpy as np
    idx = _combos(len(lifted), n + 1, ns)
    A = np.array([a for a, _ in lifted])
    r = -np.array([b for _, b in lifted])
    M, R = A[idx], r[idx]                                    # (k, n+1, n+1), (k, n+1)
    if n == 1:
        a, b, c, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 0], M[:, 1, 1]
        det = a * d - b * c
        with np.errstate(divide="ignore", invalid="ignore"):
            sol = np.stack([(R[:, 0] * d - b * R[:, 1]) / det, (a * R[:, 1] - c * R[:, 0]) / det], axis=1)
    else:
        def det3(X):
            return (X[:, 0, 0] * (X[:, 1, 1] * X[:, 2, 2] - X[:, 1, 2] * X[:, 2, 1])
                    - X[:, 0, 1] * (X[:, 1, 0] * X[:, 2, 2] - X[:, 1, 2] * X[:, 2, 0])
                    + X[:, 0, 2] * (X[:, 1, 0] * X[:, 2, 1] - X[:, 1, 1] * X[:, 2, 0]))
        det = det3(M)
        cols = []
        with np.errstate(divide="ignore", invalid="ignore"):
            for j in range(3):
                Mj = M.copy()
                Mj[:, :, j] = R
                cols.append(det3(Mj) / det)
        sol = np.stack(cols, axis=1)
    ok = np.abs(det) > PARALLEL
    u, t = sol[:, :n], np.maximum(sol[:, n], 0.0)
    su = np.abs(u).sum(axis=1)[:, None]
    Ha, Hb = np.array([a for a, _, _ in H]).reshape(-1, n), np.array([b for _, b, _ in H])
    Sa, Sb = np.array([a for a, _, _ in soft]).reshape(-1, n), np.array([b for _, b, _ in soft])
    with np.errstate(invalid="ignore"):
        ok &= (u @ Ha.T + Hb >= -REL_TOL * (1.0 + np.abs(Hb) + su)).all(axis=1)
        ok &= (u @ Sa.T + Sb + t[:, None] >= -REL_TOL * (1.0 + np.abs(Sb) + su)).all(axis=1)
    return float(t[ok].min()) if ok.any() else None


def _shift(rows, t):
    return [(a, b + t, k) for a, b, k in rows]


# ----------------------------------------------------------------------------------------------

def solve_projection(u_nom, constraints, *, backend: str = "exact", safe_default=None) -> QPResult:
    """argmin ½‖u − û‖² s.t. a_i·u + b_i ≥ 0, with the module's infeasibility policy.

    ``backend="exact"`` for n ∈ {1, 2} (eq:u1-qp-control, eq:u2-qp-control); ``"osqp"`` for any n.
    ``safe_default`` is used only if the hard (priority-0) rows themselves are inconsistent.
    """
    t0 = time.perf_counter()
    u0 = tuple(float(x) for x in u_nom)
    n = len(u0)
    if not all(math.isfinite(x) for x in u0):
        raise ValueError(f"non-finite nominal {u0}")
    cons = list(constraints)
    if backend not in ("exact", "osqp"):
        raise ValueError(f"unknown backend {backend!r}")
    if backend == "osqp":
        res = _solve_osqp(u0, cons, safe_default)
    else:
        if n not in (1, 2):
            raise ValueError(f"exact backend handles n = 1 or 2, got n = {n}; use backend='osqp'")
        res = _solve_exact(u0, cons, safe_default)
    return _finish(res, u0, cons, time.perf_counter() - t0)


def _solve_exact(u0, cons, safe_default):
    n = len(u0)
    rows, degenerate = _normalise(cons, n)
    bad = {k for k, b in degenerate if b < -REL_TOL * (1.0 + abs(b))} if degenerate else set()  # never satisfiable
    if not bad:                                      # the usual case: feasible, no policy needed
        sol = _project(u0, rows)
        if sol is not None:
            return dict(u=sol[0], status="optimal", mu=sol[1], cand=sol[2], relaxed=(), margins=())
    hard_bad = [k for k in bad if cons[k].priority <= 0]
    by_class: dict[int, list] = {}
    for r in rows:
        by_class.setdefault(max(cons[r[2]].priority, 0), []).append(r)
    hard = by_class.pop(0, [])
    classes = sorted(by_class)                       # most important first

    scale = 1.0 + max([abs(x) for x in u0] + [abs(b) for _, b, _ in rows])
    t_hard = _least_margin([], hard, n, scale) if hard else 0.0
    if hard_bad or t_hard > 0.0:
        # Inconsistent input set: least inflation of the hard rows, then the point of it closest to
        # the caller's safe default.  Barriers are not enforced, only reported.
        target = u0 if safe_default is None else tuple(float(x) for x in safe_default)
        sol = None
        for hair in (0.0, REL_TOL * scale, 1e3 * REL_TOL * scale):
            sol = sol or _project(target, _shift(hard, t_hard + hair))
        relaxed = tuple(sorted({r[2] for r in rows} | bad | ({r[2] for r in hard} if t_hard > 0 else set())))
        return dict(u=sol[0], status="infeasible_inputs", mu=[], cand=sol[2], relaxed=relaxed,
                    margins=((0, t_hard),))

    # Step 1: the most important classes that can all be kept exact together with the hard rows.
    exact = list(hard)
    keep = 0
    for c in classes:
        if any(cons[k].priority == c for k in bad) or _project(u0, exact + by_class[c]) is None:
            break
        exact += by_class[c]
        keep += 1
    # Steps 2 and 3.  The LP optimum is a vertex computed in floating point, so the set shifted by
    # exactly t_c can be (by rounding) a hair too small to contain it; then retry with a hair more.
    for hair in (0.0, REL_TOL * scale, 1e3 * REL_TOL * scale):
        out = _relax(u0, exact, [(c, by_class[c]) for c in classes[keep:]], n, scale, hair)
        if out is not None:
            sol, margins, relaxed = out
            break
    else:                    # cannot happen in exact arithmetic; keep the hard rows whatever happens
        sol, margins, relaxed = _project(u0, hard), (), {r[2] for c in classes[keep:] for r in by_class[c]}
    return dict(u=sol[0], status="relaxed", mu=[], cand=sol[2], relaxed=tuple(sorted(relaxed | bad)),
                margins=tuple(margins))


def _relax(u0, exact, soft_classes, n, scale, hair):
    """Step 2 (least common margin per class, lexicographic) and step 3 (exact projection)."""
    fixed, margins, relaxed = list(exact), [], set()
    for c, rows in soft_classes:
        t = _least_margin(fixed, rows, n, scale)
        if t is None:
            return None
        if t > 0.0:
            margins.append((c, t))
            relaxed |= {r[2] for r in rows}
            fixed += _shift(rows, t + hair)
        else:
            fixed += rows
    sol = _project(u0, fixed)
    if sol is None:
        return None
    return sol, margins, relaxed


def _clip_to_hard_bounds(u, cons) -> tuple[float, ...]:
    """Hard rows that bound one coordinate (actuator boxes, 0 ≤ F ≤ F_max) hold bit-exactly:
    the solvers meet them to round-off (~1e-15 relative), and an actuator limit is a promise."""
    u = list(u)
    for c in cons:
        if c.priority != 0:
            continue
        nz = [i for i, a in enumerate(c.a) if a != 0.0]
        if len(nz) != 1:
            continue
        i = nz[0]
        bound = -c.b / c.a[i]
        if c.a[i] > 0 and u[i] < bound:
            u[i] = bound
        elif c.a[i] < 0 and u[i] > bound:
            u[i] = bound
    return tuple(u)


def _finish(res, u0, cons, dt) -> QPResult:
    # (Not when the hard rows contradict each other: then no point meets them all.)
    u = tuple(res["u"]) if res["status"] == "infeasible_inputs" else _clip_to_hard_bounds(res["u"], cons)
    slack, active = [], []
    two = len(u) == 2
    for k, c in enumerate(cons):
        ca = c.a
        if two:                                      # the torque QP: no generators
            g = ca[0] * u[0] + ca[1] * u[1] + c.b
            na = math.sqrt(ca[0] * ca[0] + ca[1] * ca[1])
        else:
            g = sum(a * x for a, x in zip(ca, u)) + c.b
            na = math.sqrt(sum(a * a for a in ca))
        slack.append(max(0.0, -g))
        # binding: |ã·u + b̃| within the feasibility tolerance (OSQP: within its 1e-10 eps, so 1e-9)
        tol = 1e-9 if res.get("backend") == "osqp" else _tol(c.b / na, u) if na > 0 else 0.0
        if na > 0 and abs(g) / na <= tol:
            active.append(k)
    mu = [0.0] * len(cons)
    for k, m in res.get("mu", []):
        na = math.sqrt(sum(a * a for a in cons[k].a))
        mu[k] += m / na                              # μ̃ on the unit row → μ on the raw row
    return QPResult(u=u, status=res["status"], active=tuple(active), slack=tuple(slack),
                    relaxed=tuple(res["relaxed"]), multipliers=tuple(mu) if res["status"] == "optimal" else (),
                    margins=tuple(res["margins"]), candidates=res["cand"], solve_time=dt,
                    backend=res.get("backend", "exact"))


# ----------------------------------------------------------------------------------------------
# OSQP backend: any n; the general backend and the cross-check of the exact one.

OSQP_TIGHT = dict(eps_abs=1e-10, eps_rel=1e-10, eps_prim_inf=1e-12, eps_dual_inf=1e-12, polishing=True,
                  max_iter=20000, polish_refine_iter=10, verbose=False)
OSQP_DEFAULT = dict(verbose=False)
RELAX_WEIGHT = 1e6       # OSQP policy: penalty on each squared slack (rows normalised); 1e8 stalls OSQP


@contextlib.contextmanager
def _quiet_stdout():
    """OSQP's C core prints "Polishing not needed ..." to fd 1 even with verbose=False; silence it.

    (The OSQP backend is the cross-check and general backend, not the flight path's n ≤ 2 solve.)"""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def osqp_solve(u0, rows_a, rows_b, settings=None):
    """Raw OSQP projection (no policy): returns (x, status_value, iterations). Rows a·u + b ≥ 0."""
    import numpy as np
    import osqp
    import scipy.sparse as sp
    n = len(u0)
    A = sp.csc_matrix(np.asarray(rows_a, dtype=float).reshape(-1, n)) if rows_a else sp.csc_matrix((0, n))
    l = -np.asarray(rows_b, dtype=float)
    m = osqp.OSQP()
    with _quiet_stdout():
        m.setup(P=sp.identity(n, format="csc"), q=-np.asarray(u0, dtype=float), A=A, l=l,
                u=np.full(len(rows_b), np.inf), **(OSQP_TIGHT if settings is None else settings))
        r = m.solve(raise_error=False)
    return tuple(float(x) for x in r.x), r.info.status_val, r.info.iter


def _solve_osqp(u0, cons, safe_default):
    """Tight-tolerance OSQP; on infeasibility the same class order as the exact policy, with penalised
    squared slacks (weight RELAX_WEIGHT, one per relaxed row) instead of the exact min-max margin."""
    import numpy as np
    import osqp
    import scipy.sparse as sp
    SOLVED = (osqp.SolverStatus.OSQP_SOLVED.value, osqp.SolverStatus.OSQP_SOLVED_INACCURATE.value)
    n = len(u0)
    rows, degenerate = _normalise(cons, n)
    bad = {k for k, b in degenerate if b < 0}

    def feasible(sel):
        if not sel:
            return True
        _, st, _ = osqp_solve(u0, [r[0] for r in sel], [r[1] for r in sel])
        return st in SOLVED

    if not bad:
        x, st, it = osqp_solve(u0, [r[0] for r in rows], [r[1] for r in rows])
        if st in SOLVED:
            return dict(u=x, status="optimal", cand=it, relaxed=(), margins=(), backend="osqp")
    hard = [r for r in rows if cons[r[2]].priority <= 0]
    classes = sorted({max(cons[r[2]].priority, 0) for r in rows} - {0})
    if any(cons[k].priority <= 0 for k in bad) or not feasible(hard):
        target = u0 if safe_default is None else tuple(float(x) for x in safe_default)
        soft, exact, status = hard, [], "infeasible_inputs"
    else:
        exact, keep = list(hard), 0
        for c in classes:
            cls = [r for r in rows if cons[r[2]].priority == c]
            if any(cons[k].priority == c for k in bad) or not feasible(exact + cls):
                break
            exact += cls
            keep += 1
        soft = [r for r in rows if cons[r[2]].priority in classes[keep:]]
        target, status = u0, "relaxed"
    # variables [u, s]; min ½‖u − target‖² + ½ W ‖s‖²; exact rows: ã·u ≥ −b̃; soft: ã·u + s ≥ −b̃
    ns = len(soft)
    P = sp.block_diag([sp.identity(n), RELAX_WEIGHT * sp.identity(ns)], format="csc")
    q = np.concatenate([-np.asarray(target), np.zeros(ns)])
    A_rows = [list(r[0]) + [0.0] * ns for r in exact] + \
             [list(r[0]) + [1.0 if j == i else 0.0 for j in range(ns)] for i, r in enumerate(soft)]
    A = sp.csc_matrix(np.asarray(A_rows, dtype=float).reshape(-1, n + ns))
    l = -np.asarray([r[1] for r in exact] + [r[1] for r in soft], dtype=float)
    m = osqp.OSQP()
    with _quiet_stdout():
        m.setup(P=P, q=q, A=A, l=l, u=np.full(len(l), np.inf), **OSQP_TIGHT)
        r = m.solve(raise_error=False)
    relaxed = tuple(sorted({s[2] for s in soft} | bad))
    return dict(u=tuple(float(x) for x in r.x[:n]), status=status, cand=r.info.iter, relaxed=relaxed,
                margins=(), backend="osqp")


# ----------------------------------------------------------------------------------------------

def thrust_input_constraints(F_max: float) -> list[LinearConstraint]:
    """0 ≤ F ≤ F_max (eq:u1-qp-control), hard."""
    return [LinearConstraint((1.0,), 0.0, 0, "F>=0"), LinearConstraint((-1.0,), float(F_max), 0, "F<=F_max")]


def _bench(n_inst: int = 2000) -> None:
    """Median wall-clock per solve (incl. result assembly), by outcome; random instances like the tests'."""
    import random
    import statistics
    rng = random.Random(1)
    box = [LinearConstraint((1.0, 0.0), 20.0, 0), LinearConstraint((-1.0, 0.0), 20.0, 0),
           LinearConstraint((0.0, 1.0), 20.0, 0), LinearConstraint((0.0, -1.0), 20.0, 0)]
    for label, n in (("thrust QP (n=1, 0..36 N + 1-3 barriers)", 1), ("torque QP (n=2, box + 1-4 barriers)", 2)):
        times: dict[tuple[str, str], list[float]] = {}
        for _ in range(n_inst):
            if n == 1:
                cons = thrust_input_constraints(36.0) + [
                    LinearConstraint((rng.uniform(-2, 2),), rng.uniform(-20, 40), rng.choice([2, 3]))
                    for _ in range(rng.randint(1, 3))]
                u = (rng.uniform(-5, 45),)
            else:
                cons = box + [LinearConstraint((rng.gauss(0, 1), rng.gauss(0, 1)), rng.uniform(-5, 20), rng.choice([2, 3]))
                              for _ in range(rng.randint(1, 4))]
                u = (rng.uniform(-30, 30), rng.uniform(-30, 30))
            for be in ("exact", "osqp"):
                t = time.perf_counter()
                r = solve_projection(u, cons, backend=be)
                times.setdefault((be, r.status), []).append(time.perf_counter() - t)
        print(label)
        for (be, st), v in sorted(times.items()):
            print(f"  {be:5s} {st:17s} n={len(v):5d}  median {statistics.median(v) * 1e6:8.1f} µs  "
                  f"max {max(v) * 1e6:8.1f} µs")


if __name__ == "__main__":
    _bench()
