"""The barrier math of companion/law/barriers.py, checked independently of how it is computed.

* sympy: h is differentiated symbolically along the model (eq:lin_accel, eq:Rdot, eq:omega_accel, with
  Ḟ = 0 and constant τ) on the full state (r, ṙ, the nine entries of R, Ω), and compared numerically with the
  jets at random states, for every kind and r ∈ {2, 4, 6}.
* finite differences of a trajectory integrated here with RK4 (constant F and τ).
* hand-expanded formulas (the paper's and ours), ECBF gains, Routh–Hurwitz vs numpy roots, the centre-line
  speed limit of design §3, and input validation.
"""
from __future__ import annotations

import functools
import math
import random
import time

import numpy as np
import pytest
import sympy as sp
from hypothesis import given, settings, strategies as st
from sympy.calculus.finite_diff import finite_diff_weights

from companion.law.barriers import (
    Jet, KINDS, altitude_jet, barrier_constraint, barrier_jet, barrier_value, check_hurwitz,
    ecbf_chain, ecbf_gains, lateral_jet, rectellipse_jet, tilt_jet,
)
from companion.law.state import Model, VehicleState
from mavlink_msgs.attitude import euler_to_rotmat
from mavlink_msgs.profile import RELATIVE_DEGREE
from mavlink_msgs.scenario import BARRIER_STATES, BarrierConfig

MODEL = Model(0.45, 9.81, (0.091, 0.091, 0.182))            # paper Table I
ODD_MODEL = Model(0.7, 9.81, (0.05, 0.07, 0.11))         # asymmetric inertia: gyroscopic terms matter
ALT = ("altitude_position", "altitude_velocity", "altitude_combined")
LAT = ("lateral_position", "lateral_velocity")
ALL_KINDS = ALT + LAT + ("tilt",)


def is_close(got: float, want: float, rel: float = 1e-9) -> bool:
    return abs(got - want) <= rel * max(1.0, abs(want))


# ---------------------------------------------------------------- random states and barriers

def make_state(vals) -> VehicleState:
    x, y, z, vx, vy, vz, roll, pitch, yaw, p, q, r = vals
    return VehicleState(0.0, (x, y, z), (vx, vy, vz), euler_to_rotmat(roll, pitch, yaw), (p, q, r))


states = st.tuples(
    *[st.floats(-3, 3) for _ in range(3)],           # position, m
    *[st.floats(-3, 3) for _ in range(3)],           # velocity, m/s
    st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-math.pi, math.pi),   # roll, pitch, yaw
    *[st.floats(-3, 3) for _ in range(3)],           # body rates, rad/s
).map(make_state)
thrusts = st.floats(0.5, 30.0)
torques = st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2))


def config(kind: str, r: int = 4) -> BarrierConfig:
    return {
        "altitude_position": BarrierConfig(kind, (-0.5,), (2.0,), r),
        "altitude_velocity": BarrierConfig(kind, (0.2,), (0.75,), r),
        "altitude_combined": BarrierConfig(kind, (-0.5, 0.1), (2.0, 0.75), r),
        "lateral_position": BarrierConfig(kind, (0.4, -0.3), (2.0, 1.5), r),
        "lateral_velocity": BarrierConfig(kind, (0.1, -0.2), (4.0, 2.0), r),
        "tilt": BarrierConfig(kind, (0.0,), (0.6,), r),
    }[kind]


def jet_of(kind: str, r: int, state: VehicleState, model: Model, F: float) -> Jet:
    return barrier_jet(config(kind, r), state, model, None if kind in ALT else F)


# ---------------------------------------------------------------- sympy: L_f^k h along the model

X = sp.symbols("x y z vx vy vz R11 R12 R13 R21 R22 R23 R31 R32 R33 p q r", real=True)
F_, TX, TY, TZ, M_, G_, IX, IY, IZ = sp.symbols("F tau_x tau_y tau_z m g I_x I_y I_z", real=True)
C1, C2, P1, P2, CTH = sp.symbols("c1 c2 p1 p2 costh", real=True)


def _vector_field():
    """ẋ = f(x, u) of the paper's model on (r, ṙ, R, Ω), with F and τ constant."""
    x, y, z, vx, vy, vz = X[:6]
    R = sp.Matrix(3, 3, X[6:15])
    p, q, r = X[15:]
    Om = sp.Matrix([p, q, r])
    skew = sp.Matrix([[0, -r, q], [r, 0, -p], [-q, p, 0]])
    I = sp.diag(IX, IY, IZ)
    acc = G_ * sp.Matrix([0, 0, 1]) - F_ / M_ * R[:, 2]                     # eq:lin_accel
    Rdot = R * skew                                                         # eq:Rdot
    omdot = I.inv() * (sp.Matrix([TX, TY, TZ]) - Om.cross(I * Om))          # eq:omega_accel
    return [vx, vy, vz, *acc, *[Rdot[i, j] for i in range(3) for j in range(3)], *omdot]


FIELD = _vector_field()


def _h_symbolic(kind: str, r: int):
    x, y, z, vx, vy, vz = X[:6]
    if kind == "tilt":
        return X[14] - CTH
    sig = {"altitude_position": [z], "altitude_velocity": [vz], "altitude_combined": [z, vz],
           "lateral_position": [x, y], "lateral_velocity": [vx, vy]}[kind]
    return 1 - sum(((s - c) / p) ** r for s, c, p in zip(sig, (C1, C2), (P1, P2)))


def _is_zero(e) -> bool:
    return e == 0 or sp.expand(e) == 0


@functools.lru_cache(maxsize=None)
def symbolic_derivatives(kind: str, r: int):
    """Numeric functions for h^(k), k = 0..δ (the last one with the inputs as arguments), then ∂h^(δ)/∂u_i;
    and the checks that h^(k<δ) is input-free and h^(δ) affine in (F or τx, τy) and free of τz."""
    delta = RELATIVE_DEGREE[kind]
    exprs = [_h_symbolic(kind, r)]
    for _ in range(delta):
        e = exprs[-1]
        exprs.append(sum(sp.diff(e, xi) * fi for xi, fi in zip(X, FIELD)))   # L_f e: chain rule along the model
    inputs = (F_,) if kind in ALT else (TX, TY)
    for e in exprs[:-1]:
        assert all(_is_zero(sp.diff(e, u)) for u in (*inputs, TZ)), "input appears below the relative degree"
    top = exprs[-1]
    assert _is_zero(sp.diff(top, TZ)), "τz must not enter h^(δ)"
    gains = [sp.diff(top, u) for u in inputs]
    assert all(_is_zero(sp.diff(g, u)) for g in gains for u in inputs), "h^(δ) must be affine in the input"
    assert not all(_is_zero(g) for g in gains), "the input must appear at the relative degree"
    args = (*X, F_, TX, TY, TZ, M_, G_, IX, IY, IZ, C1, C2, P1, P2, CTH)
    return [sp.lambdify(args, e, "math") for e in exprs + gains]


def numeric_args(state, model, F, tau, cfg):
    c = tuple(cfg.center) + (0.0,) * (2 - len(cfg.center))
    p = tuple(cfg.limit) + (1.0,) * (2 - len(cfg.limit))
    flatR = [v for row in state.R for v in row]
    return (*state.pos, *state.vel, *flatR, *state.omega, F, *tau, model.mass, model.gravity,
            *model.inertia, c[0], c[1], p[0], p[1], math.cos(cfg.limit[0]))


@pytest.mark.parametrize("r", [2, 4, 6])
@pytest.mark.parametrize("kind", ALL_KINDS)
@settings(max_examples=15, deadline=None)
@given(state=states, F=thrusts, tau=torques, odd=st.booleans())
def test_jets_match_sympy_lie_derivatives(kind, r, state, F, tau, odd):
    if kind == "tilt" and r != 4:
        return                                          # tilt does not depend on r
    model = ODD_MODEL if odd else MODEL
    cfg = config(kind, r)
    fns = symbolic_derivatives(kind, r)
    args = numeric_args(state, model, F, tau, cfg)
    jet = jet_of(kind, r, state, model, F)
    delta = RELATIVE_DEGREE[kind]
    assert jet.degree == delta
    for k in range(delta):
        assert is_close(jet.derivs[k], fns[k](*args)), (k, jet.derivs[k], fns[k](*args))
    u = (F,) if kind in ALT else tau[:2]
    assert is_close(jet.top(u), fns[delta](*args)), (jet.top(u), fns[delta](*args))
    # drift = h^(δ) at u = 0 (τz arbitrary), and the gain ∂h^(δ)/∂u symbolically
    zargs = numeric_args(state, model, 0.0 if kind in ALT else F, (0.0, 0.0, tau[2]), cfg)
    assert is_close(jet.drift, fns[delta](*zargs))
    for i in range(len(u)):
        assert is_close(jet.gain[i], fns[delta + 1 + i](*args)), (i, jet.gain[i], fns[delta + 1 + i](*args))


# ---------------------------------------------------------------- finite differences of a trajectory

def _f(s, F, tau, model):
    """The model on (pos, vel, R, Ω) as a flat list — the test's own implementation."""
    pos, vel, R, om = s[0:3], s[3:6], s[6:15], s[15:18]
    p, q, r = om
    ix, iy, iz = model.inertia
    acc = [-F / model.mass * R[2], -F / model.mass * R[5], model.gravity - F / model.mass * R[8]]
    skew = [[0, -r, q], [r, 0, -p], [-q, p, 0]]
    Rd = [sum(R[3 * i + k] * skew[k][j] for k in range(3)) for i in range(3) for j in range(3)]
    Iom = (ix * p, iy * q, iz * r)
    cross = (q * Iom[2] - r * Iom[1], r * Iom[0] - p * Iom[2], p * Iom[1] - q * Iom[0])
    omd = [(tau[0] - cross[0]) / ix, (tau[1] - cross[1]) / iy, (tau[2] - cross[2]) / iz]
    return list(vel) + acc + Rd + omd


def _rk4(s, dt, F, tau, model):
    k1 = _f(s, F, tau, model)
    k2 = _f([a + dt / 2 * b for a, b in zip(s, k1)], F, tau, model)
    k3 = _f([a + dt / 2 * b for a, b in zip(s, k2)], F, tau, model)
    k4 = _f([a + dt * b for a, b in zip(s, k3)], F, tau, model)
    return [a + dt / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(s, k1, k2, k3, k4)]


def _to_state(s):
    return VehicleState(0.0, tuple(s[0:3]), tuple(s[3:6]), (tuple(s[6:9]), tuple(s[9:12]), tuple(s[12:15])),
                        tuple(s[15:18]))


def trajectory(state, F, tau, model, dt, n, sub=20):
    """States at t = k·dt for k = −n..n (integrated forward and backward from the given state)."""
    flat = [*state.pos, *state.vel, *[v for row in state.R for v in row], *state.omega]
    out = {0: flat}
    for sign in (1, -1):
        s = flat
        for k in range(1, n + 1):
            for _ in range(sub):
                s = _rk4(s, sign * dt / sub, F, tau, model)
            out[sign * k] = s
    return [_to_state(out[k]) for k in range(-n, n + 1)]


STENCIL_N = 4      # 9-point central stencils


@functools.lru_cache(maxsize=None)
def stencil(order: int):
    pts = list(range(-STENCIL_N, STENCIL_N + 1))
    return [float(w) for w in finite_diff_weights(order, pts, 0)[order][-1]]


@pytest.mark.parametrize("kind", ALL_KINDS)
@pytest.mark.parametrize("r", [2, 4, 6])
@settings(max_examples=5, deadline=None)
@given(state=states, F=thrusts, tau=st.tuples(*[st.floats(-0.3, 0.3)] * 3))
def test_jets_match_finite_differences_of_a_simulated_trajectory(kind, r, state, F, tau):
    if kind == "tilt" and r != 4:
        return
    model = ODD_MODEL
    cfg = config(kind, r)
    jet = jet_of(kind, r, state, model, F)
    delta = jet.degree
    u = (F,) if kind in ALT else tau[:2]
    want = list(jet.derivs) + [jet.top(u)]
    # (1) every derivative k = 1..δ as a central difference of h itself along the trajectory.  Two steps:
    # the 9-point stencils converge like dt⁶, so |fd(2dt) − fd(dt)| bounds fd(dt)'s own truncation error
    # (≈ 1/63 of it) on fast states, while a wrong jet would stay off by the same amount at both steps.
    dt = 0.005
    fds = {}
    for step in (dt, 2 * dt):
        traj = trajectory(state, F, tau, model, step, STENCIL_N, sub=10)
        hs = [barrier_value(cfg, s) for s in traj]
        assert hs[STENCIL_N] == pytest.approx(want[0], rel=1e-12, abs=1e-12)
        fds[step] = [math.fsum(w * h for w, h in zip(stencil(k), hs)) / step ** k for k in range(delta + 1)]
    scale = max(1.0, *map(abs, hs))      # rounding in the stencils scales with |h|, not with |h^(k)|
    for k in range(1, delta + 1):
        fd, coarse = fds[dt][k], fds[2 * dt][k]
        assert abs(fd - want[k]) <= 2e-5 * max(scale, abs(want[k])) + abs(coarse - fd), (k, fd, coarse, want[k])
    # (2) tighter: each jet level is the time derivative of the level below it along the trajectory
    dt = 1e-3
    traj = trajectory(state, F, tau, model, dt, STENCIL_N, sub=2)
    jets = [jet_of(kind, r, s, model, F) for s in traj]
    for k in range(1, delta + 1):
        lower = [(list(j.derivs) + [j.top(u)])[k - 1] for j in jets]
        fd = math.fsum(w * v for w, v in zip(stencil(1), lower)) / dt
        assert abs(fd - want[k]) <= 1e-7 * max(1.0, abs(want[k])), (k, fd, want[k])


# ---------------------------------------------------------------- hand-expanded formulas

def test_paper_dropped_square_in_Lf2h_is_fixed():
    """eq:z-barrier: L_f²h(z) = −4(z−c)³g/p⁴ − 12(z−c)²ż²/p⁴; the paper prints ż instead of ż²."""
    c, p = -0.5, 2.0
    state = make_state((0.0, 0.0, 0.7, 0.0, 0.0, 2.3, 0.1, -0.2, 0.3, 0.4, 0.5, 0.6))
    z, zd, g = state.pos[2], state.vel[2], MODEL.gravity
    assert zd not in (0.0, 1.0)
    cfg = BarrierConfig("altitude_position", (c,), (p,), 4)
    con = barrier_constraint(cfg, (4.0, 4.0), state, MODEL)
    ours = -4 * (z - c) ** 3 * g / p ** 4 - 12 * (z - c) ** 2 * zd ** 2 / p ** 4
    papers = -4 * (z - c) ** 3 * g / p ** 4 - 12 * (z - c) ** 2 * zd / p ** 4
    assert con.drift == pytest.approx(ours, rel=1e-13)
    assert abs(con.drift - papers) > 1.0
    # the paper's other two: L_f h = −4(z−c)³ż/p⁴ and L_g L_f h = 4(z−c)³R33/(p⁴ m) are right
    assert con.derivs[1] == pytest.approx(-4 * (z - c) ** 3 * zd / p ** 4, rel=1e-13)
    assert con.a[0] == pytest.approx(4 * (z - c) ** 3 * state.R[2][2] / (p ** 4 * MODEL.mass), rel=1e-13)
    sym = symbolic_derivatives("altitude_position", 4)[2]
    args = numeric_args(state, MODEL, 0.0, (0.0, 0.0, 0.0), cfg)
    assert sym(*args) == pytest.approx(ours, rel=1e-12)


def test_lateral_position_matches_paper_expansion_with_4th_derivatives():
    """eq:xy-barrier's L_f^k h (paper §IV-C, its macros expanded) agree with the generic jets.  The paper's
    L_f⁴h has the right coefficients (4, 48, 36, 144, 24) and the right sign on J (+4F/m η3ᵀJ, since
    x⁗ = −(F/m)(J + Lτ)), but its 144-term drops a square like L_f²h(z) does: it must be
    −144 η1ᵀ diag(ẋ)² ẍ, i.e. 144 (x−c)ẋ²ẍ/p⁴, not −144 η1ᵀ diag(ẋ) ẍ."""
    rng = random.Random(3)
    for _ in range(20):
        state = make_state([rng.uniform(-2, 2) for _ in range(6)] + [rng.uniform(-1, 1) for _ in range(3)]
                           + [rng.uniform(-2, 2) for _ in range(3)])
        F, tau = rng.uniform(1, 20), (rng.uniform(-1, 1), rng.uniform(-1, 1))
        cfg = config("lateral_position", 4)
        jet = barrier_jet(cfg, state, ODD_MODEL, F)
        jx = lateral_jet(state, ODD_MODEL, F, 0)
        jy = lateral_jet(state, ODD_MODEL, F, 1)
        cols = []
        for j, c in zip((jx, jy), cfg.center):
            e, d1, d2, d3 = j.derivs[0] - c, j.derivs[1], j.derivs[2], j.derivs[3]
            cols.append((e, d1, d2, d3, j.top(tau)))
        p = cfg.limit
        eta = lambda i: [cols[a][0] ** i / p[a] ** 4 for a in range(2)]             # noqa: E731
        dot = lambda u, v: u[0] * v[0] + u[1] * v[1]                                # noqa: E731
        v1 = [c[1] for c in cols]; v2 = [c[2] for c in cols]; v3 = [c[3] for c in cols]; v4 = [c[4] for c in cols]
        sq = lambda v, n: [a ** n for a in v]                                        # noqa: E731
        mul = lambda u, v: [a * b for a, b in zip(u, v)]                              # noqa: E731
        L1 = -4 * dot(eta(3), v1)
        L2 = -4 * dot(eta(3), v2) - 12 * dot(eta(2), sq(v1, 2))
        L3 = -4 * dot(eta(3), v3) - 36 * dot(eta(2), mul(v1, v2)) - 24 * dot(eta(1), sq(v1, 3))
        L4 = (-4 * dot(eta(3), v4) - 48 * dot(eta(2), mul(v1, v3)) - 36 * dot(eta(2), sq(v2, 2))
              - 144 * dot(eta(1), mul(sq(v1, 2), v2)) - 24 * dot(eta(0), sq(v1, 4)))
        for got, want in zip(list(jet.derivs[1:]) + [jet.top(tau)], (L1, L2, L3, L4)):
            assert is_close(got, want, 1e-11)
        # as printed, the paper's 144-term is −144 η1ᵀ diag(ẋ) ẍ (no square on ẋ): off wherever ẋ ∉ {0, 1}
        printed = L4 + 144 * dot(eta(1), mul(sq(v1, 2), v2)) - 144 * dot(eta(1), mul(v1, v2))
        if abs(dot(eta(1), mul(sq(v1, 2), v2)) - dot(eta(1), mul(v1, v2))) > 1e-3:
            assert not is_close(jet.top(tau), printed, 1e-6)
        # paper eq:JL / design: B = [[−R12, R11], [−R22, R21]] maps (p, q) to (Ṙ13, Ṙ23), and det B = R33
        R, (pp, qq, _) = state.R, state.omega
        m = ODD_MODEL.mass
        assert is_close(jx.derivs[3], -F / m * (-R[0][1] * pp + R[0][0] * qq), 1e-12)
        assert is_close(jy.derivs[3], -F / m * (-R[1][1] * pp + R[1][0] * qq), 1e-12)
        assert is_close(-R[0][1] * R[1][0] + R[0][0] * R[1][1], R[2][2], 1e-12)


def test_altitude_combined_has_zero_gain_on_z_and_matches_hand_formula():
    """eq:zdz-barrier, δ = 1: z's first derivative ż does not involve F (gain 0); ż's does."""
    state = make_state((0.3, 0.1, 0.4, 0.0, 0.0, -0.35, 0.2, 0.1, 0.0, 0.0, 0.0, 0.0))
    jz = altitude_jet(state, MODEL, 0, 1)
    assert jz.derivs == (0.4,) and jz.drift == -0.35 and jz.gain == (0.0,)
    cfg = config("altitude_combined", 4)
    (cz, cv), (pz, vz) = cfg.center, cfg.limit
    z, zd, R33 = state.pos[2], state.vel[2], state.R[2][2]
    con = barrier_constraint(cfg, (4.0,), state, MODEL)
    assert is_close(con.a[0], 4 * (zd - cv) ** 3 / vz ** 4 * R33 / MODEL.mass, 1e-13)
    assert is_close(con.drift, -4 * (z - cz) ** 3 * zd / pz ** 4 - 4 * (zd - cv) ** 3 * MODEL.gravity / vz ** 4, 1e-13)
    assert is_close(con.b, con.drift + 4.0 * con.h, 1e-13)


def test_taylor_arithmetic_is_exact_for_polynomials():
    """A signal with s = t (jet (0, 1, 0, 0), s⁗ = 0) gives w^r = (t/p)^r: h^(k)(0) = −k!/p^k·[k = r]."""
    for r in (2, 4, 6):
        for delta in (1, 2, 3, 4):
            jet = Jet((0.0, 1.0) + (0.0,) * (delta - 2), 0.0, (0.0,)) if delta >= 2 else Jet((0.0,), 1.0, (0.0,))
            h = rectellipse_jet([jet], (0.0,), (2.0,), r)
            vals = list(h.derivs) + [h.drift]
            for k, v in enumerate(vals):
                want = 1.0 if k == 0 else (-math.factorial(r) / 2.0 ** r if k == r else 0.0)
                assert v == want


# ---------------------------------------------------------------- ECBF

def test_ecbf_gains_from_poles():
    assert ecbf_gains([1, 1]) == (1.0, 2.0)
    assert ecbf_gains([3.0]) == (3.0,)
    assert ecbf_gains([1, 2, 3]) == (6.0, 11.0, 6.0)
    assert ecbf_gains([3] * 4) == (81.0, 108.0, 54.0, 12.0)
    for bad in ([], [0.0], [-1.0, 2.0], [math.nan, 1.0], [math.inf]):
        with pytest.raises(ValueError):
            ecbf_gains(bad)


def test_non_hurwitz_gains_rejected():
    check_hurwitz((1.0, 2.0))
    check_hurwitz(ecbf_gains([0.5, 3.0, 7.0, 10.0]))
    for bad in [(0.0,), (-1.0,), (1.0, 0.0), (1.0, -2.0), (0.0, 2.0),
                (1.0, 1.0, 1.0, 1.0),            # s⁴+s³+s²+s+1: roots e^{±2πi/5}, e^{±4πi/5}, Re > 0 for two
                (10.0, 1.0, 1.0),                # s³+s²+s+10: positive coefficients but k0 > k1·k2
                (1.0, 0.0, 2.0, 1.0)]:           # a missing coefficient
        with pytest.raises(ValueError, match="not Hurwitz"):
            check_hurwitz(bad)
    state = make_state((0.0,) * 12)
    with pytest.raises(ValueError, match="not Hurwitz"):
        barrier_constraint(config("altitude_position"), None, state, MODEL, gains=(1.0, -1.0))
    con = barrier_constraint(config("altitude_position"), None, state, MODEL, gains=(1.0, 2.0))
    assert con.chain == () and con.gains == (1.0, 2.0)
    same = barrier_constraint(config("altitude_position"), (1.0, 1.0), state, MODEL)    # poles [1, 1] ⇒ K = (1, 2)
    assert (con.a, con.b, con.derivs, con.drift) == (same.a, same.b, same.derivs, same.drift)


def test_routh_agrees_with_numpy_roots_on_random_polynomials():
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(3000):
        n = int(rng.integers(1, 7))
        gains = tuple(float(v) for v in rng.uniform(-1.0, 12.0, n))
        roots = np.roots([1.0, *reversed(gains)])
        margin = float(np.max(roots.real))
        if abs(margin) < 1e-6:
            continue
        try:
            check_hurwitz(gains)
            ok = True
        except ValueError:
            ok = False
        assert ok == (margin < 0), (gains, roots)
        checked += 1
    assert checked > 2900


@settings(max_examples=40, deadline=None)
@given(state=states, F=thrusts, tau=torques, kind=st.sampled_from(ALL_KINDS),
       poles=st.lists(st.floats(0.1, 20), min_size=4, max_size=4))
def test_constraint_is_the_last_chain_element(state, F, tau, kind, poles):
    """h_δ = (d/dt + λ_δ)…(d/dt + λ_1)h = a·u + b, with poles[0] = λ_1 applied first; chain[0] = h."""
    delta = RELATIVE_DEGREE[kind]
    poles = tuple(poles[:delta])
    cfg = config(kind)
    con = barrier_constraint(cfg, poles, state, MODEL, None if kind in ALT else F)
    u = (F,) if kind in ALT else tau[:2]
    assert con.degree == delta and len(con.a) == len(u)
    assert con.h == con.derivs[0] == con.chain[0] == pytest.approx(barrier_value(cfg, state), rel=1e-13, abs=1e-14)
    # h_{i+1} = ḣ_i + λ_{i+1} h_i, with ḣ_i from the derivatives one level up
    levels = list(con.derivs) + [con.hdelta(u)]
    chain = [levels]                       # chain[i][j] = j-th derivative of h_i
    for i in range(delta):
        prev = chain[-1]
        chain.append([prev[j + 1] + poles[i] * prev[j] for j in range(len(prev) - 1)])
    for i in range(delta):
        assert is_close(con.chain[i], chain[i][0])
    assert is_close(con.value(u), chain[delta][0])
    assert is_close(con.value(u), con.hdelta(u) + sum(k * d for k, d in zip(con.gains, con.derivs)))
    assert con.chain == ecbf_chain(con.derivs, poles)


# ---------------------------------------------------------------- design §3: centre-line speed limit

@settings(max_examples=40, deadline=None)
@given(state=states, F=thrusts, poles=st.lists(st.floats(0.5, 10), min_size=4, max_size=4))
def test_centre_line_reduces_ecbf_to_a_speed_limit_for_r4(state, F, poles):
    """At the centre of eq:xy-barrier (r = 4) the input gain vanishes and the ECBF reads k0 ≥ 24·Σ(v_i/p_i)⁴."""
    cfg = config("lateral_position", 4)
    at_centre = VehicleState(0.0, (*cfg.center, state.pos[2]), state.vel, state.R, state.omega)
    con = barrier_constraint(cfg, tuple(poles), at_centre, MODEL, F)
    k0 = con.gains[0]
    assert all(v == 0.0 for v in con.a)
    assert con.derivs == (1.0, 0.0, 0.0, 0.0)
    s = sum((v / p) ** 4 for v, p in zip(state.vel[:2], cfg.limit))
    assert is_close(con.b, k0 - 24 * s, 1e-12)
    # so crossing faster than p·(k0/24)^¼ along one axis is infeasible for every torque
    vmax = cfg.limit[0] * (k0 / 24) ** 0.25
    for factor, feasible in ((0.99, True), (1.01, False)):
        st_ = VehicleState(0.0, at_centre.pos, (factor * vmax, 0.0, 0.0), state.R, state.omega)
        assert (barrier_constraint(cfg, tuple(poles), st_, MODEL, F).b >= 0) == feasible
    # on a single centre line (x = c_x, y ≠ c_y) only that axis' share of the gain vanishes
    off = VehicleState(0.0, (cfg.center[0], cfg.center[1] + 0.5, 0.0), state.vel, state.R, state.omega)
    con = barrier_constraint(cfg, tuple(poles), off, MODEL, F)
    jy = lateral_jet(off, MODEL, F, 1)
    w = 0.5 / cfg.limit[1]
    for a, g in zip(con.a, jy.gain):
        assert is_close(a, -4 * w ** 3 * g / cfg.limit[1], 1e-12)


# ---------------------------------------------------------------- tilt

def test_tilt_barrier():
    state = make_state((0, 0, 0, 0, 0, 0, 0.3, -0.4, 1.0, 0.5, -0.7, 0.9))
    cfg = BarrierConfig("tilt", (0.0,), (0.6,))
    jet = tilt_jet(state, MODEL)
    con = barrier_constraint(cfg, (10.0, 10.0), state, MODEL, 4.0)
    assert con.h == pytest.approx(math.cos(0.3) * math.cos(0.4) - math.cos(0.6), abs=1e-15)
    assert con.derivs[1:] == jet.derivs[1:] and con.a == jet.gain and con.drift == jet.drift
    assert con.a == (-state.R[2][1] / MODEL.inertia[0], state.R[2][0] / MODEL.inertia[1])
    with pytest.raises(ValueError):
        barrier_constraint(BarrierConfig("tilt", (0.0,), (3.5,)), (1.0, 1.0), state, MODEL, 4.0)


# ---------------------------------------------------------------- validation

def test_invalid_inputs_are_clear_errors():
    state = make_state((0.0,) * 12)
    lat = config("lateral_position")
    for cfg in (BarrierConfig("lateral_position", (0, 0), (2, 2), 3),
                BarrierConfig("lateral_position", (0, 0), (2, 2), 0),
                BarrierConfig("lateral_position", (0, 0), (2, 2), True),
                BarrierConfig("lateral_position", (0, 0), (2, 0)),
                BarrierConfig("lateral_position", (0, 0), (2, -1)),
                BarrierConfig("lateral_position", (0,), (2,)),
                BarrierConfig("lateral_position", (0, math.nan), (2, 2)),
                BarrierConfig("lateral_position", (0, 0), (2, math.inf)),
                BarrierConfig("wall", (0,), (1,))):
        with pytest.raises(ValueError):
            barrier_constraint(cfg, (3.0,) * 4, state, MODEL, 4.0)
    with pytest.raises(ValueError, match="4 ECBF poles"):
        barrier_constraint(lat, (3.0,) * 3, state, MODEL, 4.0)
    with pytest.raises(ValueError, match="> 0"):
        barrier_constraint(lat, (3.0, 3.0, -3.0, 3.0), state, MODEL, 4.0)
    with pytest.raises(ValueError, match="thrust"):
        barrier_constraint(lat, (3.0,) * 4, state, MODEL)
    with pytest.raises(ValueError, match="thrust"):
        barrier_constraint(config("altitude_position"), (3.0,) * 2, state, MODEL, 4.0)
    with pytest.raises(ValueError, match="finite"):
        barrier_constraint(lat, (3.0,) * 4, state, MODEL, math.nan)
    bad = VehicleState(0.0, (0.0, math.nan, 0.0), state.vel, state.R, state.omega)
    with pytest.raises(ValueError, match="finite"):
        barrier_constraint(lat, (3.0,) * 4, bad, MODEL, 4.0)
    with pytest.raises(ValueError, match="no ECBF poles"):
        barrier_constraint(lat, None, state, MODEL, 4.0)
    with pytest.raises(ValueError, match="both"):
        barrier_constraint(lat, (3.0,) * 4, state, MODEL, 4.0, gains=(81.0, 108.0, 54.0, 12.0))
    with pytest.raises(ValueError):
        barrier_constraint(lat, (3.0,) * 4, state, Model(0.0, 9.81, (1, 1, 1)), 4.0)
    # cfg.poles is the default when poles=None
    withp = BarrierConfig("lateral_position", lat.center, lat.limit, 4, (3.0,) * 4)
    assert barrier_constraint(withp, None, state, MODEL, 4.0) == barrier_constraint(lat, (3.0,) * 4, state, MODEL, 4.0)


def test_kind_table_agrees_with_shared_vocabulary():
    assert set(KINDS) == set(RELATIVE_DEGREE) == set(BARRIER_STATES)
    state = make_state((0.1,) * 12)
    for kind in KINDS:
        jet = jet_of(kind, 4, state, MODEL, 4.0)
        assert jet.degree == RELATIVE_DEGREE[kind]
        assert len(jet.gain) == (1 if kind in ALT else 2)


def test_constraint_is_fast():
    """Plain floats: well under a millisecond per barrier (the loop runs at telemetry rate)."""
    state = make_state((0.3, -0.2, -2.5, 1.0, 0.5, 0.3, 0.1, 0.2, 0.3, 0.2, -0.1, 0.3))
    cfg = config("lateral_position")
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        barrier_constraint(cfg, (3.0,) * 4, state, MODEL, 4.4)
    per_call = (time.perf_counter() - t0) / n
    assert per_call < 1e-3
