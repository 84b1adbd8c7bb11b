"""Barrier functions and their exact time derivatives, and the ECBF constraint (paper §II-A, §IV; design.md §3).

Everything here is a pure function of (barrier configuration, state, model[, thrust]) on plain floats:
no I/O, no numpy (2- and 3-vectors): a lateral-position constraint takes ≈ 45 µs in CPython.

How the derivatives are obtained
--------------------------------
Each barrier is a polynomial in a few *signals* s_i (z, ż, x, y, ẋ, ẏ, R33).  For a signal whose relative
degree w.r.t. the QP input u ∈ R^m is δ, the model gives its **jet**: the input-free derivatives
s, ṡ, …, s^(δ−1) and the top derivative s^(δ) = drift + gain·u, affine in u (class ``Jet``).  The model is
the paper's, NED/FRD (design §2):

* eq:lin_accel    r̈ = g e3 − (F/m) R e3           ⇒ ẍ = −(F/m)R13, ÿ = −(F/m)R23, z̈ = g − (F/m)R33
* eq:Rdot         Ṙ = R[Ω]×                       ⇒ Ṙ_i3 = R_i1 q − R_i2 p
* eq:omega_accel  IΩ̇ = τ − Ω × IΩ                 ⇒ R̈ = R[Ω]×² + R[Ω̇]×, affine in (τx, τy); τz does not
                                                     enter column 3 of [Ω̇]× (= (q̇, −ṗ, 0)), so not R_i3.

Lateral jets hold F constant (Ḟ = 0; F = F* from the thrust QP, design §3), as the paper's derivation does.

A barrier's own jet (h, ḣ, …, h^(δ−1); h^(δ) = drift + gain·u) is then computed by one generic code path:
truncated Taylor-series arithmetic.  A jet is turned into Taylor coefficients c_k = s^(k)/k!, the series
w = (s − c)/p is raised to the power r by repeated squaring (series products truncated at order δ), the
powers are summed into h = 1 − Σ w_i^r (eq:barrier-region), and the coefficients are turned back into
derivatives h^(k) = k!·c_k.  Only the order-δ coefficient of any series depends on u, and in a product
truncated at order δ it can only meet an order-0 coefficient, so every product stays exactly affine in u.
This serves every row of the design table (eq:z-barrier, eq:zdz-barrier, eq:xy-barrier, eq:dxy-barrier),
any even r and any number of axes, with no hand-expanded formula; the tests check it against sympy.

ECBF (paper Def. 2, eq:ecbf)
----------------------------
With gains K = (k0, …, k_{δ−1}) from poles λ_1..λ_δ > 0 by s^δ + k_{δ−1}s^{δ−1} + … + k0 = Π(s + λ_i),
the constraint is  h^(δ) + Σ k_i h^(i) ≥ 0,  returned as ``a·u + b ≥ 0`` (a = ∂h^(δ)/∂u = L_g L_f^(δ−1) h,
b = L_f^δ h + Σ k_i h^(i)).  Pole order: ``poles[0]`` is λ_1, applied first to h itself:
h_0 = h,  h_{i+1} = ḣ_i + λ_{i+1} h_i, so h_δ = a·u + b.  The set where h_0, …, h_{δ−1} are all ≥ 0 is the
one the ECBF keeps forward invariant (h ≥ 0 alone is not enough for δ > 1); which set that is depends on the
order of distinct poles, hence the fixed convention.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

from mavlink_msgs.profile import RELATIVE_DEGREE
from mavlink_msgs.scenario import BARRIER_STATES, BarrierConfig

from .state import Model, VehicleState

__all__ = [
    "Jet", "Constraint", "KINDS", "INPUT_DIM",
    "altitude_jet", "lateral_jet", "tilt_jet", "rectellipse_jet",
    "barrier_jet", "barrier_value", "barrier_constraint", "disturbance_margin",
    "ecbf_gains", "check_hurwitz", "ecbf_chain",
]


# --------------------------------------------------------------------------------------------------
# Jets


@dataclass(frozen=True, slots=True)
class Jet:
    """Time derivatives of a signal s of relative degree δ = len(derivs) w.r.t. an input u ∈ R^m.

    ``derivs`` = (s, ṡ, …, s^(δ−1)), functions of the state alone; ``s^(δ) = drift + gain·u``.
    A signal whose δ-th derivative does not involve u has ``gain`` all zeros.
    """

    derivs: tuple[float, ...]
    drift: float
    gain: tuple[float, ...]

    @property
    def degree(self) -> int:
        return len(self.derivs)

    def top(self, u: Sequence[float]) -> float:
        """s^(δ) at input u."""
        if len(u) != len(self.gain):
            raise ValueError(f"input has {len(u)} components, the jet expects {len(self.gain)}")
        return self.drift + sum(g * x for g, x in zip(self.gain, u))


def _from_chain(vals: Sequence[float], drift: float, gain: tuple[float, ...], order: int, degree: int) -> Jet:
    """Jet of d^order s/dt^order truncated at ``degree``, from s's full chain.

    ``vals`` = (s, ṡ, …, s^(n−1)) input-free and s^(n) = drift + gain·u (n = len(vals)).  The signal
    s^(order) has relative degree n − order; a barrier of lower degree δ sees its δ-th derivative as an
    input-free value (gain 0), e.g. z in the combined (z, ż) barrier (eq:zdz-barrier, δ = 1).
    """
    n = len(vals)
    if degree < 1 or order < 0 or order + degree > n:
        raise ValueError(f"derivative {order} of a signal of relative degree {n} has no jet of degree {degree}")
    derivs = tuple(vals[order:order + degree])
    if order + degree == n:
        return Jet(derivs, drift, gain)
    return Jet(derivs, vals[order + degree], (0.0,) * len(gain))


def altitude_jet(state: VehicleState, model: Model, order: int = 0, degree: int | None = None) -> Jet:
    """Jet of z (order 0) or ż (order 1) w.r.t. the thrust F (m = 1); degree defaults to 2 − order.

    eq:lin_accel: z̈ = g − (R33/m)·F, so z has relative degree 2 and ż relative degree 1.
    """
    _check_state(state)
    _check_model(model)
    return _altitude_jet(state, model, order, 2 - order if degree is None else degree)


def _altitude_jet(state: VehicleState, model: Model, order: int, degree: int) -> Jet:
    vals = (state.pos[2], state.vel[2])
    # z̈ = g + d_z − (R33/m) F: the estimated external acceleration is part of the drift.
    return _from_chain(vals, model.gravity + state.dist[2], (-state.R[2][2] / model.mass,), order, degree)


def _omega_dot_drift(state: VehicleState, model: Model) -> tuple[float, float]:
    """(ṗ, q̇) at τ = 0.  eq:omega_accel: Ω̇ = I⁻¹(τ − Ω × IΩ) with principal I."""
    p, q, r = state.omega
    ix, iy, iz = model.inertia
    # Ω × IΩ = ((Iz − Iy) q r, (Ix − Iz) r p, (Iy − Ix) p q)
    return (-(iz - iy) * q * r / ix, -(ix - iz) * r * p / iy)


def _column3(state: VehicleState, model: Model, i: int) -> tuple[float, float, float, tuple[float, float]]:
    """(R_i3, Ṙ_i3, drift of R̈_i3, ∂R̈_i3/∂(τx, τy)) for row i of R.

    eq:Rdot: Ṙ = R[Ω]×; column 3 of [Ω]× is (q, −p, 0), so Ṙ_i3 = R_i1 q − R_i2 p (design §3: B·[p q]ᵀ).
    Differentiating again: R̈ = Ṙ[Ω]× + R[Ω̇]× = R[Ω]×² + R[Ω̇]×; column 3 of [Ω]×² is Ω × (q, −p, 0)
    = (r p, r q, −(p² + q²)), column 3 of [Ω̇]× is (q̇, −ṗ, 0), and eq:omega_accel gives
    ṗ = ṗ₀ + τx/Ix, q̇ = q̇₀ + τy/Iy.  τz only drives ṙ, which is absent from column 3.
    """
    p, q, r = state.omega
    ri1, ri2, ri3 = state.R[i]
    ix, iy, _ = model.inertia
    pd0, qd0 = _omega_dot_drift(state, model)
    d1 = ri1 * q - ri2 * p
    d2 = ri1 * (r * p + qd0) + ri2 * (r * q - pd0) - ri3 * (p * p + q * q)
    return ri3, d1, d2, (-ri2 / ix, ri1 / iy)


def lateral_jet(state: VehicleState, model: Model, F: float, axis: int, order: int = 0,
                degree: int | None = None) -> Jet:
    """Jet of x/y (axis 0/1; order 0) or ẋ/ẏ (order 1) w.r.t. (τx, τy) at constant thrust F (Ḟ = 0).

    eq:lin_accel: ẍ_i = −(F/m) R_i3, so x⃛_i = −(F/m) Ṙ_i3 and x⁗_i = −(F/m) R̈_i3 (eq:Rdot, eq:omega_accel):
    x, y have relative degree 4 and ẋ, ẏ relative degree 3.  Degree defaults to 4 − order.
    """
    if axis not in (0, 1):
        raise ValueError(f"lateral axis must be 0 (x) or 1 (y), got {axis!r}")
    _check_state(state)
    _check_model(model)
    _check_finite("thrust F", (F,))
    return _lateral_jet(state, model, F, axis, order, 4 - order if degree is None else degree)


def _lateral_jet(state: VehicleState, model: Model, F: float, axis: int, order: int, degree: int) -> Jet:
    k = -F / model.mass
    r3, d1, d2, g = _column3(state, model, axis)
    # ẍ_i = −(F/m) R_i3 + d_i with the external acceleration d held over the step (ḋ = 0, as Ḟ = 0);
    # its uncertainty is a margin (barrier_constraint's ``dist_margin``).
    vals = (state.pos[axis], state.vel[axis], k * r3 + state.dist[axis], k * d1)
    return _from_chain(vals, k * d2, (k * g[0], k * g[1]), order, degree)


def tilt_jet(state: VehicleState, model: Model) -> Jet:
    """Jet of R33 (= cos of the tilt angle between body z and world z) w.r.t. (τx, τy); δ = 2."""
    _check_state(state)
    _check_model(model)
    return _tilt_jet(state, model)


def _tilt_jet(state: VehicleState, model: Model) -> Jet:
    r33, d1, d2, g = _column3(state, model, 2)
    return Jet((r33, d1), d2, g)


# --------------------------------------------------------------------------------------------------
# Truncated Taylor-series arithmetic (the generic barrier)
#
# A series of order δ is (c, g): c = (c_0, …, c_δ) constants, g = ∂c_δ/∂u.  Only c_δ depends on u.


_FACT = tuple(math.factorial(k) for k in range(16))


def _series(jet: Jet) -> tuple[list[float], tuple[float, ...]]:
    """Taylor coefficients c_k = s^(k)/k! (the k! matters: products of series are Cauchy products)."""
    d = jet.degree
    c = [v / math.factorial(k) for k, v in enumerate(jet.derivs)]
    f = math.factorial(d)
    c.append(jet.drift / f)
    return c, tuple(x / f for x in jet.gain)


@lru_cache(maxsize=None)
def _product_code(n: int, square: bool):
    """Straight-line code of the Cauchy product of two series of n coefficients truncated at order n − 1
    (a square: each cross term once, doubled).  Generated once per length, so every degree shares the one
    code path of :func:`_mul` without its loop overhead (this runs ~20 times per control step)."""
    xs = [f"x{i}" for i in range(n)]
    ys = xs if square else [f"y{i}" for i in range(n)]
    terms = []
    for k in range(n):
        if square:
            cross = [f"x{i} * x{k - i}" for i in range((k + 1) // 2)]
            t = f"2.0 * ({' + '.join(cross)})" if cross else ""
            if k % 2 == 0:
                t = f"{t} + x{k // 2} * x{k // 2}" if t else f"x{k // 2} * x{k // 2}"
        else:
            t = " + ".join(f"x{i} * y{k - i}" for i in range(k + 1))
        terms.append(t)
    args = "xc" if square else "xc, yc"
    unpack = f"    {', '.join(xs)}, = xc\n" + ("" if square else f"    {', '.join(ys)}, = yc\n")
    src = f"def f({args}):\n{unpack}    return [{', '.join(terms)}]\n"
    ns: dict = {}
    exec(src, ns)
    return ns["f"]


def _mul(x: tuple[list[float], tuple[float, ...]], y: tuple[list[float], tuple[float, ...]]):
    """Cauchy product truncated at order δ.  Its order-δ coefficient Σ_i x_i y_{δ−i} depends on u only
    through x_0·y_δ and x_δ·y_0 (δ ≥ 1), so the result is again affine in u with gain x_0 g_y + y_0 g_x."""
    xc, xg = x
    yc, yg = y
    if xc is yc and xg is yg:                 # a square (the power's repeated squaring)
        x0 = 2.0 * xc[0]
        return _product_code(len(xc), True)(xc), tuple(x0 * a for a in xg)
    x0, y0 = xc[0], yc[0]
    return _product_code(len(xc), False)(xc, yc), tuple(x0 * b + y0 * a for a, b in zip(xg, yg))


def _pow(x, r: int):
    """x^r (r ≥ 1) by repeated squaring of truncated series."""
    result = None
    base = x
    while True:
        if r & 1:
            result = base if result is None else _mul(result, base)
        r >>= 1
        if not r:
            return result
        base = _mul(base, base)


def rectellipse_jet(jets: Sequence[Jet], centers: Sequence[float], limits: Sequence[float], r: int) -> Jet:
    """Jet of h = 1 − Σ_i ((s_i − c_i)/p_i)^r (eq:barrier-region, with the minus sign on every term) from the
    jets of its signals s_i (all of the same degree δ and input dimension m)."""
    if not jets or not (len(jets) == len(centers) == len(limits)):
        raise ValueError("rectellipse: need as many centres and limits as signals (at least one)")
    _check_r(r)
    d = len(jets[0].derivs)
    m = len(jets[0].gain)
    for j in jets:
        if len(j.derivs) != d or len(j.gain) != m:
            raise ValueError("rectellipse: every signal's jet must have the same degree and input dimension")
    fact = _FACT if d < len(_FACT) else tuple(math.factorial(k) for k in range(d + 1))
    total = tgain = None
    for jet, c, p in zip(jets, centers, limits):
        dv = jet.derivs
        # w = (s − c)/p as a series: c_k = s^(k)/k!, then shifted and scaled
        w = ([(dv[0] - c) / p] + [(dv[k] / fact[k]) / p for k in range(1, d)] + [(jet.drift / fact[d]) / p],
             tuple((g / fact[d]) / p for g in jet.gain))
        wc, wg = _pow(w, r)
        if total is None:
            total, tgain = wc, wg
        else:
            total = [t + v for t, v in zip(total, wc)]
            tgain = [t + g for t, g in zip(tgain, wg)]
    f = fact[d]
    derivs = (1.0 - total[0],) + tuple(fact[k] * -total[k] for k in range(1, d))
    hd = -total[d]
    return Jet(derivs, f * hd, tuple(-f * g for g in tgain))


def _signal_sensitivity(jet: Jet, p: float, r: int, j: int) -> tuple[float, ...]:
    """∂h^(k)/∂s^(j), k = 0..δ, of h = 1 − ((s − c)/p)^r − … for one signal s (the others do not depend on it).

    With w = (s − c)/p as a series, ∂(w^r)/∂w_j = r·w^(r−1) shifted by j, and w_j = s^(j)/(j!·p), so
    ∂h^(k)/∂s^(j) = −k!·r/(p·j!)·(w^(r−1))_(k−j): exact, no differencing.  Order k − j < δ never involves u."""
    d = jet.degree
    if j > d:
        return (0.0,) * (d + 1)
    fact = _FACT if d < len(_FACT) else tuple(math.factorial(k) for k in range(d + 1))
    dv = jet.derivs
    # (the caller has already subtracted the centre from derivs[0])
    w = ([dv[0] / p] + [(dv[k] / fact[k]) / p for k in range(1, d)] + [(jet.drift / fact[d]) / p], (0.0,))
    pc = _pow(w, r - 1)[0] if r > 1 else [1.0] + [0.0] * d
    scale = -r / (p * fact[j])
    return tuple(0.0 if k < j else fact[k] * scale * pc[k - j] for k in range(d + 1))


def disturbance_margin(cfg: BarrierConfig, state: VehicleState, model: Model, F: float | None,
                       gains: Sequence[float], eps: Sequence[float]) -> float:
    """How much the ECBF constraint's b can fall when the external acceleration is wrong by up to ``eps``
    (world axes, m/s²): Σ_i |∂b/∂d_i|·ε_i, to first order (a robust CBF, Jankovic 2018, with the
    estimator's k·σ of d as the bound).  d enters z̈ or ẍ_i, i.e. derivative 2 − order of each signal."""
    return _disturbance_margin(cfg, _barrier_jets(cfg, state, model, F)[1], gains, eps)


def _disturbance_margin(cfg: BarrierConfig, jets, gains: Sequence[float], eps: Sequence[float]) -> float:
    """disturbance_margin from the barrier's signal jets (None: tilt, which d does not enter).

    b is a polynomial in d: d_i enters signal s_i's derivative j = 2 − order (the acceleration), so in the series
    of w_i = (s_i − c_i)/p the coefficient w_j moves by δ/(j!·p), and h^(k) is a polynomial of degree ⌊k/j⌋ in it:
    b is linear in d for the altitude kinds, quadratic for lateral position (δ = 4, j = 2) and cubic for lateral
    velocity (δ = 3, j = 1).  The signals are separable (h = 1 − Σ w_i^r), so the worst case over the box
    |δ_a| ≤ ε_a is, per world axis a, the least value of that axis' polynomial on [−ε_a, ε_a]: exact, from four
    evaluations of the signal's power series (:func:`_axis_drop`).  The first-order bound Σ|∂b/∂d_i|·ε_i it
    replaces missed up to 4× of the worst drop of the lateral kinds (recorded flights, a grid over the box)."""
    if jets is None:
        return 0.0
    domain, orders = KINDS[cfg.kind]
    delta = RELATIVE_DEGREE[cfg.kind]
    fact = _FACT if delta < len(_FACT) else tuple(math.factorial(k) for k in range(delta + 1))
    if domain == "altitude":
        e = eps[2]
        if e <= 0.0:
            return 0.0
        # every signal is on the z axis (z and ż in the combined barrier), each linear in d_z
        total = 0.0
        for o, c, p, jet in zip(orders, cfg.center, cfg.limit, jets):
            jet = Jet((jet.derivs[0] - c,) + jet.derivs[1:], jet.drift, jet.gain)
            sens = _signal_sensitivity(jet, p, cfg.r, 2 - o)
            total += sum(k * sk for k, sk in zip(gains, sens)) + sens[delta]
        return abs(total) * e
    total = 0.0
    for i, (o, c, p, jet) in enumerate(zip(orders, cfg.center, cfg.limit, jets)):
        e = eps[i]
        j = 2 - o
        if e <= 0.0 or j > delta:
            continue
        total += _axis_drop(jet, c, p, cfg.r, j, delta, gains, fact, e)
    return total


def _axis_drop(jet: Jet, c: float, p: float, r: int, j: int, delta: int, gains, fact, e: float) -> float:
    """max(0, −min over |δ| ≤ e of b_i(δ) − b_i(0)), b_i the part of the ECBF b that signal i makes, with d_i
    moved by δ: b_i = −Σ_k K_k·k!·(w^r)_k − δ!·(w^r)_δ (the input's part of (w^r)_δ does not move with d).
    The polynomial (degree ≤ 3) is fitted exactly through δ = ±e, ±e/3 and its least value on the interval
    is at an end or where its derivative vanishes."""
    dv = jet.derivs
    base = [(dv[0] - c) / p] + [(dv[k] / fact[k]) / p for k in range(1, delta)] + [(jet.drift / fact[delta]) / p]
    zero = (0.0,) * len(jet.gain)

    def b_of(shift: float) -> float:
        w = list(base)
        w[j] += shift / (fact[j] * p)
        wc = _pow((w, zero), r)[0]
        return -sum(K * fact[k] * wc[k] for k, K in enumerate(gains)) - fact[delta] * wc[delta]

    xs = (-e, -e / 3.0, e / 3.0, e)
    ys = [b_of(x) for x in xs]
    b0 = b_of(0.0)
    # Newton's divided differences, then the monomial coefficients of the cubic through the four points
    c0, c1, c2, c3 = ys
    d1 = [(ys[k + 1] - ys[k]) / (xs[k + 1] - xs[k]) for k in range(3)]
    d2 = [(d1[k + 1] - d1[k]) / (xs[k + 2] - xs[k]) for k in range(2)]
    d3 = (d2[1] - d2[0]) / (xs[3] - xs[0])
    x0, x1, x2 = xs[0], xs[1], xs[2]
    a3 = d3
    a2 = d2[0] - d3 * (x0 + x1 + x2)
    a1 = d1[0] - d2[0] * (x0 + x1) + d3 * (x0 * x1 + x0 * x2 + x1 * x2)
    a0 = ys[0] - a1 * x0 - a2 * x0 * x0 - a3 * x0 ** 3
    del c0, c1, c2, c3
    cands = [-e, e]
    # a1 + 2 a2 x + 3 a3 x² = 0
    if abs(a3) > 1e-300:
        disc = 4.0 * a2 * a2 - 12.0 * a3 * a1
        if disc >= 0.0:
            sq = math.sqrt(disc)
            cands += [(-2.0 * a2 + sq) / (6.0 * a3), (-2.0 * a2 - sq) / (6.0 * a3)]
    elif abs(a2) > 1e-300:
        cands.append(-a1 / (2.0 * a2))
    least = min(a0 + x * (a1 + x * (a2 + x * a3)) for x in cands if -e <= x <= e)
    return max(0.0, b0 - least)


# The kinds whose ECBF constraint's b holds the body rates Ω (torque is their input: Ω is one integration
# below it); the altitude kinds' b does not (thrust is their input, z̈ = g − F·R33/m + d).
RATE_KINDS = frozenset(("lateral_position", "lateral_velocity", "tilt"))


def _rate_margin(cfg: BarrierConfig, jets, state: VehicleState, model: Model, F: float | None,
                 gains: Sequence[float], eps: Sequence[float]) -> float:
    """How much the ECBF constraint's b can fall when the body rates are wrong by up to ``eps`` (rad/s per
    axis): Σ_i max(0, b(Ω) − min b(Ω + δ e_i) over |δ| ≤ ε_i), a robust CBF against the estimate's error in Ω
    (Jankovic 2018; the estimator's k·σ of Ω as the bound).

    Why: the rates are the state the torque acts on, so the chain's last terms move with them; under a jittery,
    lossy link the estimator's input switches are uncertain and so is Ω (estimator.act_sigma grows P[Ω]), and
    covering only position and velocity let the chain go negative while both QPs said optimal (netsim, 100 Hz,
    10 % loss, 20 ms jitter: the lateral set left by 8–22 mm).

    Exact and cheap: Ω enters each signal only through its last two derivatives, s^(δ−1) ∝ Ṙ_i3 (linear in Ω)
    and s^(δ) ∝ the drift of R̈_i3 (quadratic: [Ω]×², Ω × IΩ), and b is linear in both (δ ≥ 3 for the
    rectellipse kinds, so s^(δ−1) never meets itself in h^(δ); tilt is R33 itself).  So
    Δb = Σ_s A_s·Δs^(δ−1) + B_s·Δs^(δ) with A_s, B_s the signal's sensitivities (those of
    :func:`_signal_sensitivity`, in closed form), and along each rate Δb is a parabola: its three values at 0, ±ε_i give its least value
    on the interval exactly."""
    delta = RELATIVE_DEGREE[cfg.kind]
    if jets is None:                               # tilt: h = R33 − cos θ, b = R̈33 + k1·Ṙ33 + k0·h
        rows = [(2, gains[1], 1.0)]
    else:
        k = -F / model.mass                        # s^(δ−1) = k·Ṙ_i3, s^(δ) drift = k·R̈_i3 (lateral_jet)
        rows = []
        r = cfg.r
        for i, (c, p, jet) in enumerate(zip(cfg.center, cfg.limit, jets)):
            # _signal_sensitivity's ∂h^(k)/∂s^(j) = −k!·r/(p·j!)·(w^(r−1))_(k−j) at j = δ−1, δ needs only the first
            # two coefficients of w^(r−1), w = (s − c)/p: w0^(r−1) and (r−1)·w0^(r−2)·w1, with w1 = ṡ/p.
            w0, w1 = (jet.derivs[0] - c) / p, jet.derivs[1] / p
            pc0 = w0 ** (r - 1)
            pc1 = (r - 1) * w0 ** (r - 2) * w1
            A = gains[delta - 1] * (-r / p) * pc0 + (-delta * r / p) * pc1     # ∂b/∂s^(δ−1)
            B = (-r / p) * pc0                                                  # ∂b/∂s^(δ)
            rows.append((i, k * A, k * B))
    base = [_column3(state, model, i)[1:3] for i, _, _ in rows]

    def change(omega) -> float:
        moved = VehicleState(state.t, state.pos, state.vel, state.R, omega, state.dist, state.dist_std)
        total = 0.0
        for (i, A, B), (d1, d2) in zip(rows, base):
            _, e1, e2, _ = _column3(moved, model, i)
            total += A * (e1 - d1) + B * (e2 - d2)
        return total

    w = state.omega
    total = 0.0
    for axis, e in enumerate(eps):
        if e <= 0.0:
            continue
        hi = change(tuple(x + e if j == axis else x for j, x in enumerate(w)))
        lo = change(tuple(x - e if j == axis else x for j, x in enumerate(w)))
        least = min(hi, lo)
        curv = hi + lo                 # the parabola through (−ε, lo), (0, 0), (ε, hi): convex, its vertex may lie inside
        if curv > 0.0 and abs(hi - lo) < 2.0 * curv:
            least = -(hi - lo) ** 2 / (8.0 * curv)
        total += max(0.0, -least)
    return total


# --------------------------------------------------------------------------------------------------
# Barrier kinds

# kind -> (domain, signal orders): altitude signals are z (order 0) and ż (order 1) with input F;
# lateral signals are (x, y) or (ẋ, ẏ) with input (τx, τy); tilt is R33 with input (τx, τy).
KINDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "altitude_position": ("altitude", (0,)),       # eq:z-barrier, δ = 2
    "altitude_velocity": ("altitude", (1,)),       # h(ż), δ = 1
    "altitude_combined": ("altitude", (0, 1)),     # eq:zdz-barrier (z, ż), δ = 1
    "lateral_position": ("lateral", (0, 0)),       # eq:xy-barrier (x, y), δ = 4
    "lateral_velocity": ("lateral", (1, 1)),       # eq:dxy-barrier (ẋ, ẏ), δ = 3
    "tilt": ("tilt", ()),                          # h = R33 − cos θ_max, δ = 2 (quadsafe's addition)
}
INPUT_DIM = {"altitude": 1, "lateral": 2, "tilt": 2}   # u = (F,) or (τx, τy)


def _check_finite(name: str, values) -> None:
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be finite numbers, got {tuple(values)!r}")


def _check_state(state: VehicleState) -> None:
    if len(state.pos) != 3 or len(state.vel) != 3 or len(state.omega) != 3 or len(state.R) != 3 \
            or any(len(row) != 3 for row in state.R):
        raise ValueError("state: pos, vel, omega must be 3-vectors and R a 3×3 matrix")
    # Fast path (this runs every control step): a sum of finite floats is finite unless it overflows,
    # and any nan or inf makes it nan or inf.  The slow per-field check then names the culprit.
    try:
        ok = math.isfinite(math.fsum((*state.pos, *state.vel, *state.R[0], *state.R[1], *state.R[2], *state.omega)))
    except TypeError:
        ok = False
    if not ok:
        _check_finite("state position", state.pos)
        _check_finite("state velocity", state.vel)
        _check_finite("state rotation R", [v for row in state.R for v in row])
        _check_finite("state body rates", state.omega)
        raise ValueError("state values too large to be physical")


def _check_model(model: Model) -> None:
    try:
        if model in _MODELS_OK:            # a Model is frozen: checked once (this runs every control step)
            return
    except TypeError:                      # unhashable fields: not a valid model anyway
        pass
    _check_model_fields(model)
    try:
        if len(_MODELS_OK) < 64:
            _MODELS_OK.add(model)
    except TypeError:
        pass


_MODELS_OK: set = set()


def _check_model_fields(model: Model) -> None:
    _check_finite("model", (model.mass, model.gravity, *model.inertia))
    if not (model.mass > 0 and len(model.inertia) == 3 and all(i > 0 for i in model.inertia)):
        raise ValueError(f"model: mass and inertia must be > 0, got mass={model.mass!r}, inertia={model.inertia!r}")


def _check_r(r) -> None:
    if not isinstance(r, int) or isinstance(r, bool) or r < 2 or r % 2:
        raise ValueError(f"barrier exponent r must be an even integer >= 2, got {r!r}")


def _check_config(cfg: BarrierConfig) -> tuple[str, tuple[int, ...]]:
    # Fast path (every control step, on limits tightened by the estimation margin): plain finite floats of
    # the right count, limits > 0, an even r; anything else takes the full check below, which names it.
    spec = KINDS.get(cfg.kind)
    if spec is not None and cfg.kind != "tilt":
        c, l, r = cfg.center, cfg.limit, cfg.r
        n = BARRIER_STATES[cfg.kind]
        if (len(c) == n and len(l) == n and type(r) is int and r >= 2 and not r % 2
                and all(type(v) is float for v in c) and all(type(v) is float and v > 0.0 for v in l)
                and math.isfinite(math.fsum(c) + math.fsum(l))):
            return spec
    return _check_config_full(cfg)


def _check_config_full(cfg: BarrierConfig) -> tuple[str, tuple[int, ...]]:
    if cfg.kind not in KINDS:
        raise ValueError(f"barrier kind {cfg.kind!r} unknown; expected one of {sorted(KINDS)}")
    n = BARRIER_STATES[cfg.kind]
    if len(cfg.center) != n or len(cfg.limit) != n:
        raise ValueError(f"{cfg.kind}: centre and limit need {n} value(s) each, got {cfg.center!r}, {cfg.limit!r}")
    _check_finite(f"{cfg.kind} centre", cfg.center)
    _check_finite(f"{cfg.kind} limit", cfg.limit)
    if not all(p > 0 for p in cfg.limit):
        raise ValueError(f"{cfg.kind}: limits must be > 0, got {cfg.limit!r}")
    if cfg.kind == "tilt":
        if not cfg.limit[0] < math.pi:
            raise ValueError(f"tilt: limit θ_max must be in (0, π) rad, got {cfg.limit[0]!r}")
    else:
        _check_r(cfg.r)
    return KINDS[cfg.kind]


def barrier_jet(cfg: BarrierConfig, state: VehicleState, model: Model, F: float | None = None) -> Jet:
    """The barrier's jet: (h, ḣ, …, h^(δ−1)) and h^(δ) = drift + gain·u, δ = RELATIVE_DEGREE[kind].

    Altitude kinds: u = (F,), and ``F`` must be None (it is the input).  Lateral kinds and tilt:
    u = (τx, τy), and ``F`` (the thrust QP's F*) is required.  ``cfg.enabled`` is the caller's business.
    """
    return _barrier_jets(cfg, state, model, F)[0]


def _barrier_jets(cfg: BarrierConfig, state: VehicleState, model: Model, F: float | None):
    """(the barrier's jet, its signals' jets) — the signals' jets (None for tilt) also serve
    :func:`disturbance_margin`, so a constraint computes them once."""
    domain, orders = _check_config(cfg)
    _check_state(state)
    _check_model(model)
    delta = RELATIVE_DEGREE[cfg.kind]
    if domain == "altitude":
        if F is not None:
            raise ValueError(f"{cfg.kind}: thrust is this barrier's input; pass F=None")
        jets = [_altitude_jet(state, model, o, delta) for o in orders]
    else:
        if F is None:
            raise ValueError(f"{cfg.kind}: the torque-level barriers need the thrust F (= F* of the thrust QP)")
        _check_finite("thrust F", (F,))
        if domain == "tilt":
            # h = R33 − cos θ_max: linear in R33, so h's jet is R33's shifted by a constant.
            j = _tilt_jet(state, model)
            return Jet((j.derivs[0] - math.cos(cfg.limit[0]),) + j.derivs[1:], j.drift, j.gain), None
        jets = [_lateral_jet(state, model, F, axis, o, delta) for axis, o in enumerate(orders)]
    return rectellipse_jet(jets, cfg.center, cfg.limit, cfg.r), jets


def barrier_value(cfg: BarrierConfig, state: VehicleState) -> float:
    """h on a state, directly from its definition (for truth checks and logs); h ≥ 0 is the safe set."""
    domain, orders = _check_config(cfg)
    _check_state(state)
    if domain == "tilt":
        return state.R[2][2] - math.cos(cfg.limit[0])
    if domain == "altitude":
        sig = [(state.pos, state.vel)[o][2] for o in orders]
    else:
        sig = [(state.pos, state.vel)[o][axis] for axis, o in enumerate(orders)]
    return 1.0 - math.fsum(((s - c) / p) ** cfg.r for s, c, p in zip(sig, cfg.center, cfg.limit))


# --------------------------------------------------------------------------------------------------
# ECBF (paper Def. 2, eq:ecbf)


def _check_poles(poles) -> tuple[float, ...]:
    return _pole_data(tuple(poles))[0]


def _pole_data(poles: tuple) -> tuple[tuple[float, ...], tuple[float, ...], tuple[tuple[float, ...], ...]]:
    """(poles as floats, ECBF gains, chain coefficients) — validated and computed once per pole tuple."""
    try:
        return _POLE_CACHE[poles]
    except KeyError:
        pass
    except TypeError:                      # unhashable entries: let the check below say what is wrong
        return _pole_data_uncached(poles)
    out = _pole_data_uncached(poles)
    if len(_POLE_CACHE) < 256:
        _POLE_CACHE[poles] = out
    return out


_POLE_CACHE: dict = {}


def _pole_data_uncached(poles: tuple):
    p = _check_poles_uncached(poles)
    coeffs, c = [], [1.0]              # h_i = Σ_j c[j] h^(j), c = coefficients of Π_{k ≤ i}(s + λ_k)
    for lam in p:
        coeffs.append(tuple(c))
        c = _times_s_plus(c, lam)
    return p, tuple(c[:-1]), tuple(coeffs)


def _check_poles_uncached(poles: tuple) -> tuple[float, ...]:
    if not poles:
        raise ValueError("ECBF: need at least one pole")
    _check_finite("ECBF poles", poles)
    if not all(p > 0 for p in poles):
        raise ValueError(f"ECBF poles must be real and > 0 (roots −λ_i in the open left half-plane), got {poles!r}")
    return tuple(float(p) for p in poles)


def ecbf_gains(poles: Sequence[float]) -> tuple[float, ...]:
    """K = (k0, …, k_{δ−1}) with s^δ + k_{δ−1}s^{δ−1} + … + k0 = Π(s + λ_i) (pole placement, paper Def. 2)."""
    return _pole_data(tuple(poles))[1]


def _times_s_plus(c: list[float], lam: float) -> list[float]:
    """Ascending coefficients of (s + λ)·Σ c_k s^k."""
    return [lam * c[0]] + [lam * c[k] + c[k - 1] for k in range(1, len(c))] + [c[-1]]


def _gains(poles: tuple[float, ...]) -> tuple[float, ...]:
    c = [1.0]                       # ascending coefficients of the product so far
    for lam in poles:
        c = _times_s_plus(c, lam)
    return tuple(c[:-1])


def check_hurwitz(gains: Sequence[float]) -> None:
    """Raise ValueError unless s^δ + k_{δ−1}s^{δ−1} + … + k0 (gains = (k0, …, k_{δ−1})) is Hurwitz.

    Routh–Hurwitz: all roots are in the open left half-plane iff every entry of the Routh array's first
    column is > 0 (the leading coefficient is 1).  A zero entry means roots on or right of the imaginary axis.
    """
    gains = tuple(gains)
    if not gains:
        raise ValueError("ECBF gains: need at least one")
    _check_finite("ECBF gains", gains)
    desc = [1.0] + [float(k) for k in reversed(gains)]      # s^δ, s^{δ−1}, …, s^0
    n = len(desc) - 1
    width = n // 2 + 1
    rows = [desc[0::2] + [0.0] * (width - len(desc[0::2])), desc[1::2] + [0.0] * (width - len(desc[1::2]))]
    for _ in range(n - 1):
        a, b = rows[-2], rows[-1]
        if not b[0] > 0:
            break
        rows.append([(b[0] * a[j + 1] - a[0] * b[j + 1]) / b[0] for j in range(width - 1)] + [0.0])
    first = [row[0] for row in rows[:n + 1]]
    if len(first) < n + 1 or not all(v > 0 for v in first):
        raise ValueError(f"ECBF gains K={list(gains)} are not Hurwitz: the Routh array's first column of "
                         f"s^{n} + … + k0 is {first} (all {n + 1} entries must be > 0); the ECBF would not make "
                         f"the safe set forward invariant (paper Def. 2). Choose poles λ_i > 0 instead.")


def ecbf_chain(derivs: Sequence[float], poles: Sequence[float]) -> tuple[float, ...]:
    """h_0 = h, h_{i+1} = ḣ_i + λ_{i+1} h_i for i < δ − 1, from derivs = (h, …, h^(δ−1)); poles[0] = λ_1.

    h_i = Π_{k ≤ i}(d/dt + λ_k) h involves h^(0..i) only, so h_0..h_{δ−1} are input-free; h_δ is the ECBF
    constraint a·u + b.  Forward invariance (paper Def. 2) holds on {h_i ≥ 0 for every i < δ}.
    """
    poles, _, coeffs = _pole_data(tuple(poles))
    if len(poles) != len(derivs):
        raise ValueError(f"ECBF chain: {len(poles)} poles for relative degree {len(derivs)}")
    return _chain(tuple(derivs), coeffs)


def _chain(derivs: tuple[float, ...], coeffs: tuple[tuple[float, ...], ...]) -> tuple[float, ...]:
    """h_i = Σ_j c_ij h^(j) with c_i the coefficients of Π_{k ≤ i}(s + λ_k) (see _pole_data)."""
    return tuple(sum(cj * dj for cj, dj in zip(c, derivs)) for c in coeffs)


@dataclass(frozen=True, slots=True)
class Constraint:
    """The ECBF constraint of one barrier as ``a·u + b ≥ 0`` on the QP input u (paper eq:ecbf).

    u = (F,) for altitude kinds (thrust QP), u = (τx, τy) for lateral kinds and tilt (torque QP).
    """

    name: str                    # barrier kind
    a: tuple[float, ...]         # ∂h^(δ)/∂u = L_g L_f^(δ−1) h
    b: float                     # L_f^δ h + Σ k_i h^(i)
    h: float                     # barrier value now (≥ 0 inside the safe set)
    derivs: tuple[float, ...]    # h, ḣ, …, h^(δ−1): input-free
    chain: tuple[float, ...]     # ECBF chain h_0..h_{δ−1} (() when built from raw gains)
    drift: float                 # L_f^δ h: h^(δ) = drift + a·u
    gains: tuple[float, ...]     # K = (k0, …, k_{δ−1})

    @property
    def degree(self) -> int:
        return len(self.derivs)

    def hdelta(self, u: Sequence[float]) -> float:
        """h^(δ) at input u."""
        if len(u) != len(self.a):
            raise ValueError(f"{self.name}: input has {len(u)} components, expected {len(self.a)}")
        return self.drift + sum(x * y for x, y in zip(self.a, u))

    def value(self, u: Sequence[float]) -> float:
        """The ECBF left-hand side h^(δ) + Σ k_i h^(i) = a·u + b = h_δ at input u (must be ≥ 0)."""
        return self.hdelta(u) - self.drift + self.b


def barrier_constraint(cfg: BarrierConfig, poles: Sequence[float] | None, state: VehicleState, model: Model,
                       F: float | None = None, *, gains: Sequence[float] | None = None,
                       dist_margin: Sequence[float] | None = None,
                       rate_margin: Sequence[float] | None = None) -> Constraint:
    """The ECBF constraint of barrier ``cfg`` at ``state``.

    ``dist_margin`` (m/s², world axes): a bound on the error of ``state.dist``; the constraint is tightened
    by what that error can take from it (:func:`disturbance_margin`).  ``rate_margin`` (rad/s, body axes): the
    same for an error of ``state.omega`` (:func:`_rate_margin`; lateral kinds and tilt, whose b holds Ω).
    ``poles`` (λ_1..λ_δ > 0, poles[0] applied first, see ``ecbf_chain``); None means ``cfg.poles``.  Instead,
    raw ``gains`` K = (k0..k_{δ−1}) may be given (poles=None); they are checked with ``check_hurwitz`` and the
    chain is then left empty.  ``F``: None for altitude kinds (F is their input), the thrust F* otherwise.
    """
    jet, signal_jets = _barrier_jets(cfg, state, model, F)
    delta = jet.degree
    if gains is not None:
        if poles is not None:
            raise ValueError(f"{cfg.kind}: give ECBF poles or gains, not both")
        gains = tuple(float(k) for k in gains)
        if len(gains) != delta:
            raise ValueError(f"{cfg.kind}: relative degree {delta} needs {delta} ECBF gains, got {len(gains)}")
        check_hurwitz(gains)
        chain: tuple[float, ...] = ()
    else:
        poles = cfg.poles if poles is None else poles
        if poles is None:
            raise ValueError(f"{cfg.kind}: no ECBF poles given (and none in the barrier's configuration)")
        poles, gains, coeffs = _pole_data(poles if type(poles) is tuple else tuple(poles))
        if len(poles) != delta:
            raise ValueError(f"{cfg.kind}: relative degree {delta} needs {delta} ECBF poles, got {len(poles)}")
        chain = _chain(jet.derivs, coeffs)
    b = jet.drift + sum(k * d for k, d in zip(gains, jet.derivs))
    if dist_margin is not None and cfg.kind != "tilt" and any(e > 0.0 for e in dist_margin):
        b -= _disturbance_margin(cfg, signal_jets, gains, dist_margin)
    if rate_margin is not None and cfg.kind in RATE_KINDS and any(e > 0.0 for e in rate_margin):
        b -= _rate_margin(cfg, signal_jets, state, model, F, gains, rate_margin)
    return Constraint(cfg.kind, jet.gain, b, jet.derivs[0], jet.derivs, chain, jet.drift, gains)
