//! Barrier functions, their exact time derivatives and the ECBF constraint: a port of
//! `companion/law/barriers.py` (the pole path of `barrier_constraint`; paper §II-A, §IV; design.md §3).
//!
//! Pure Rust, no external crates, no allocation: every array is fixed-size (relative degree δ ≤ 4, so a
//! truncated Taylor series has at most 5 coefficients; input dimension m ≤ 2; at most 2 signals).
//! Self-contained so that it can be dropped into a bigger crate as `mod barriers;`.
//!
//! # What is computed (see the Python module's docstrings for the derivations)
//!
//! Each barrier is a polynomial in a few *signals* (z, ż, x, y, ẋ, ẏ, R33).  A signal of relative degree δ
//! has a *jet*: the input-free derivatives s, ṡ, …, s^(δ−1) and s^(δ) = drift + gain·u.  The model is
//! NED/FRD: r̈ = g e3 − (F/m) R e3 + d, Ṙ = R[Ω]×, IΩ̇ = τ − Ω × IΩ (principal I).  Lateral jets hold F
//! constant.  The barrier h = 1 − Σ ((s_i − c_i)/p_i)^r is differentiated by truncated Taylor-series
//! arithmetic (repeated squaring, products truncated at order δ; every product stays affine in u).
//! Tilt is h = R33 − cos θ_max.  The ECBF constraint is a·u + b ≥ 0 with gains K from the poles
//! (Π (s + λ_i), `poles[0]` applied first) and the chain h_0 = h, h_{i+1} = ḣ_i + λ_{i+1} h_i.
//!
//! # Fidelity to the Python reference
//!
//! Every floating-point operation is done in the same order as in the Python (including Python 3.11's
//! plain left-to-right `sum()`, the generated straight-line product code of `_product_code`, and
//! `x ** n` through libm `pow`), so on the same platform the results normally agree to the last bit.
//! (Python ≥ 3.12's `sum()` of floats is compensated (Neumaier); under 3.12 the Python results
//! themselves may move by an ULP or so in cancelling sums — this port follows 3.11, the project's venv.)
//!
//! # What is not checked here (the caller validates), and where Python would raise instead
//!
//! Validated once by the caller, *not* here (Python raises `ValueError`; this code would compute
//! garbage, inf or NaN): unknown kind / wrong signal count (`Cfg::n` must equal `Kind::n_signals`),
//! non-finite centre or limit, limit ≤ 0 (division by zero → inf/NaN), tilt θ_max ∉ (0, π), r odd or
//! < 2 (r = 0 would panic: no power), non-finite or non-positive poles, non-finite model, mass ≤ 0 or
//! inertia ≤ 0 (division by zero).
//!
//! Checked per call, mirroring Python's per-call raises, as [`BarrierError`]:
//! * non-finite pos, vel, R, Ω or F → [`BarrierError::NonFinite`] (Python: `ValueError`).  Python also
//!   raises ("state values too large to be physical") when every entry is finite but their `math.fsum`
//!   overflows (|entries| ~ 1e308); that case is *not* reproduced.  `dist` is checked by neither
//!   (Python's `_check_state` does not look at it: a NaN disturbance estimate gives a NaN b in both).
//! * F given for an altitude kind, or missing for a lateral kind / tilt → [`BarrierError::Thrust`].
//! * `poles.len() != δ` → [`BarrierError::PoleCount`].
//! * `_rate_margin`'s `w0 ** (r − 1)`, `w0 ** (r − 2)` and `(hi − lo) ** 2` raise `OverflowError` in
//!   Python when a finite base gives an infinite power (far outside the set); here
//!   [`BarrierError::Overflow`].  Everything else that overflows (products, sums) gives inf/NaN silently
//!   in Python too, and does so here identically.
//! * NaN entries of `dist_margin` / `rate_margin` propagate to b silently, as in Python (its `e <= 0.0`
//!   skip test is false for NaN); this port uses the same comparisons.

// Plain index loops on purpose: they spell out the Python's operation order.
#![allow(clippy::needless_range_loop, clippy::manual_div_ceil, clippy::explicit_counter_loop)]

/// Factorials 0!..4! as f64 (exact).
const FACT: [f64; 5] = [1.0, 1.0, 2.0, 6.0, 24.0];

/// Vehicle state x = [r, R, ṙ, Ω] (NED position and velocity, body-to-world R, FRD body rates) and the
/// estimated external acceleration `dist` (world, m/s²).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct State {
    pub t: f64,
    pub pos: [f64; 3],
    pub vel: [f64; 3],
    pub r: [[f64; 3]; 3],
    pub omega: [f64; 3],
    pub dist: [f64; 3],
}

/// Rigid-body parameters: mass (kg), gravity (m/s², NED: +down), principal inertia (Ix, Iy, Iz).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Model {
    pub mass: f64,
    pub gravity: f64,
    pub inertia: [f64; 3],
}

/// Barrier kind (Python's `KINDS`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kind {
    /// h(z), δ = 2, u = (F,)
    AltitudePosition,
    /// h(ż), δ = 1, u = (F,)
    AltitudeVelocity,
    /// h(z, ż), δ = 1, u = (F,)
    AltitudeCombined,
    /// h(x, y), δ = 4, u = (τx, τy)
    LateralPosition,
    /// h(ẋ, ẏ), δ = 3, u = (τx, τy)
    LateralVelocity,
    /// h = R33 − cos θ_max, δ = 2, u = (τx, τy)
    Tilt,
}

impl Kind {
    pub const ALL: [Kind; 6] = [
        Kind::AltitudePosition,
        Kind::AltitudeVelocity,
        Kind::AltitudeCombined,
        Kind::LateralPosition,
        Kind::LateralVelocity,
        Kind::Tilt,
    ];

    /// The Python name (`BarrierConfig.kind`).
    pub fn name(self) -> &'static str {
        match self {
            Kind::AltitudePosition => "altitude_position",
            Kind::AltitudeVelocity => "altitude_velocity",
            Kind::AltitudeCombined => "altitude_combined",
            Kind::LateralPosition => "lateral_position",
            Kind::LateralVelocity => "lateral_velocity",
            Kind::Tilt => "tilt",
        }
    }

    pub fn from_name(name: &str) -> Option<Kind> {
        Kind::ALL.iter().copied().find(|k| k.name() == name)
    }

    /// δ (`RELATIVE_DEGREE`): also the number of poles.
    pub fn relative_degree(self) -> usize {
        match self {
            Kind::AltitudePosition => 2,
            Kind::AltitudeVelocity => 1,
            Kind::AltitudeCombined => 1,
            Kind::LateralPosition => 4,
            Kind::LateralVelocity => 3,
            Kind::Tilt => 2,
        }
    }

    /// Number of centre/limit entries (`BARRIER_STATES`); tilt has one (θ_max; its centre is unused).
    pub fn n_signals(self) -> usize {
        match self {
            Kind::AltitudeCombined | Kind::LateralPosition | Kind::LateralVelocity => 2,
            _ => 1,
        }
    }

    /// Altitude kinds take F = None (thrust is their input); the others need the thrust F*.
    pub fn is_altitude(self) -> bool {
        matches!(self, Kind::AltitudePosition | Kind::AltitudeVelocity | Kind::AltitudeCombined)
    }

    /// Python's `RATE_KINDS`: the kinds whose b holds Ω, to which `rate_margin` applies.
    pub fn is_rate_kind(self) -> bool {
        matches!(self, Kind::LateralPosition | Kind::LateralVelocity | Kind::Tilt)
    }

    /// Signal orders (0: position, 1: velocity), one per signal; `None` for tilt.
    fn orders(self) -> &'static [usize] {
        match self {
            Kind::AltitudePosition => &[0],
            Kind::AltitudeVelocity => &[1],
            Kind::AltitudeCombined => &[0, 1],
            Kind::LateralPosition => &[0, 0],
            Kind::LateralVelocity => &[1, 1],
            Kind::Tilt => &[],
        }
    }
}

/// A barrier configuration (validated by the caller, see the module docs).
///
/// `center`/`limit`: the first `n` entries are used (`n` must equal `kind.n_signals()`; the signals are
/// those of `Kind::orders`: (z), (ż), (z, ż), (x, y), (ẋ, ẏ)).  Tilt: `limit[0]` = θ_max (rad), `center`
/// and `r` unused.  `r`: even, 2..=12 (any even r ≥ 2 works).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cfg {
    pub kind: Kind,
    pub center: [f64; 2],
    pub limit: [f64; 2],
    pub n: usize,
    pub r: u32,
}

/// The ECBF constraint `a·u + b ≥ 0` (Python's `Constraint` without `name`).  Only the first `m`
/// entries of `a` and the first `delta` entries of `derivs`, `chain`, `gains` are meaningful (the rest
/// are 0); the accessor methods return those slices.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Constraint {
    /// ∂h^(δ)/∂u = L_g L_f^(δ−1) h
    pub a: [f64; 2],
    /// input dimension (1: F; 2: τx, τy)
    pub m: usize,
    /// L_f^δ h + Σ k_i h^(i), less the disturbance and rate margins
    pub b: f64,
    /// h now (≥ 0 inside the safe set)
    pub h: f64,
    /// h, ḣ, …, h^(δ−1)
    pub derivs: [f64; 4],
    /// δ, the relative degree
    pub delta: usize,
    /// ECBF chain h_0..h_{δ−1}
    pub chain: [f64; 4],
    /// L_f^δ h: h^(δ) = drift + a·u
    pub drift: f64,
    /// K = (k0, …, k_{δ−1})
    pub gains: [f64; 4],
}


/// Where Python's `barrier_constraint` would raise on a per-call input (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BarrierError {
    /// pos, vel, R, Ω or F not finite (Python: `ValueError`)
    NonFinite,
    /// F given for an altitude kind or missing for a lateral kind / tilt (Python: `ValueError`)
    Thrust,
    /// `poles.len()` is not the kind's relative degree (Python: `ValueError`)
    PoleCount { expected: usize, got: usize },
    /// a `**` in the rate margin overflowed (Python: `OverflowError: (34, 'Numerical result out of range')`)
    Overflow,
}

impl core::fmt::Display for BarrierError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            BarrierError::NonFinite => write!(f, "state (pos, vel, R, omega) and thrust F must be finite numbers"),
            BarrierError::Thrust => write!(
                f,
                "altitude kinds take F=None (thrust is their input); lateral kinds and tilt need the thrust F"
            ),
            BarrierError::PoleCount { expected, got } => {
                write!(f, "relative degree {expected} needs {expected} ECBF poles, got {got}")
            }
            BarrierError::Overflow => write!(f, "(34, 'Numerical result out of range')"),
        }
    }
}

impl std::error::Error for BarrierError {}

// --------------------------------------------------------------------------------------------------
// Jets

/// s, ṡ, …, s^(d−1) (`derivs[..d]`) and s^(d) = drift + gain·u (`gain[..m]`).
#[derive(Clone, Copy, Debug)]
struct Jet {
    derivs: [f64; 4],
    d: usize,
    drift: f64,
    gain: [f64; 2],
    m: usize,
}

/// `_from_chain`: the jet of d^order s/dt^order truncated at `degree`, from s's full chain `vals[..n]`
/// (input-free) and s^(n) = drift + gain·u.
fn from_chain(vals: &[f64], drift: f64, gain: [f64; 2], m: usize, order: usize, degree: usize) -> Jet {
    let n = vals.len();
    debug_assert!(degree >= 1 && order + degree <= n);
    let mut derivs = [0.0; 4];
    derivs[..degree].copy_from_slice(&vals[order..order + degree]);
    if order + degree == n {
        Jet { derivs, d: degree, drift, gain, m }
    } else {
        Jet { derivs, d: degree, drift: vals[order + degree], gain: [0.0; 2], m }
    }
}

/// `_altitude_jet`: z (order 0) or ż (order 1) w.r.t. F: z̈ = g + d_z − (R33/m) F.
fn altitude_jet(st: &State, model: &Model, order: usize, degree: usize) -> Jet {
    let vals = [st.pos[2], st.vel[2]];
    from_chain(&vals, model.gravity + st.dist[2], [-st.r[2][2] / model.mass, 0.0], 1, order, degree)
}

/// `_omega_dot_drift`: (ṗ, q̇) at τ = 0, Ω̇ = I⁻¹(τ − Ω × IΩ).
#[inline]
fn omega_dot_drift(omega: &[f64; 3], model: &Model) -> (f64, f64) {
    let [p, q, r] = *omega;
    let [ix, iy, iz] = model.inertia;
    // Python: -(iz - iy) * q * r / ix  ==  (((-(iz - iy)) * q) * r) / ix
    ((-(iz - iy)) * q * r / ix, (-(ix - iz)) * r * p / iy)
}

/// `_column3`: (R_i3, Ṙ_i3, drift of R̈_i3, ∂R̈_i3/∂(τx, τy)) for row i of R, at body rates `omega`.
#[inline]
fn column3(st: &State, omega: &[f64; 3], model: &Model, i: usize) -> (f64, f64, f64, [f64; 2]) {
    let [p, q, r] = *omega;
    let [ri1, ri2, ri3] = st.r[i];
    let ix = model.inertia[0];
    let iy = model.inertia[1];
    let (pd0, qd0) = omega_dot_drift(omega, model);
    let d1 = ri1 * q - ri2 * p;
    let d2 = ri1 * (r * p + qd0) + ri2 * (r * q - pd0) - ri3 * (p * p + q * q);
    (ri3, d1, d2, [-ri2 / ix, ri1 / iy])
}

/// `_lateral_jet`: x/y (axis 0/1; order 0) or ẋ/ẏ (order 1) w.r.t. (τx, τy) at constant thrust F.
fn lateral_jet(st: &State, model: &Model, f: f64, axis: usize, order: usize, degree: usize) -> Jet {
    let k = -f / model.mass;
    let (r3, d1, d2, g) = column3(st, &st.omega, model, axis);
    let vals = [st.pos[axis], st.vel[axis], k * r3 + st.dist[axis], k * d1];
    from_chain(&vals, k * d2, [k * g[0], k * g[1]], 2, order, degree)
}

// --------------------------------------------------------------------------------------------------
// Truncated Taylor-series arithmetic
//
// A series of order δ: coefficients c[..n] (n = δ + 1), only c[δ] depends on u, with gain g[..m].

#[derive(Clone, Copy, Debug)]
struct Series {
    c: [f64; 5],
    g: [f64; 2],
}

/// The square of a series truncated at order n − 1, in the exact operation order of
/// `_product_code(n, square=True)`: coefficient k is `2.0 * (x0*xk + x1*x(k−1) + …) + x(k/2)*x(k/2)`.
#[inline]
fn square(x: &Series, n: usize, m: usize) -> Series {
    let xc = &x.c;
    let mut c = [0.0; 5];
    for k in 0..n {
        let half = (k + 1) / 2;
        let mut t = if half > 0 {
            let mut s = xc[0] * xc[k];
            for i in 1..half {
                s += xc[i] * xc[k - i];
            }
            2.0 * s
        } else {
            0.0
        };
        if k % 2 == 0 {
            let sq = xc[k / 2] * xc[k / 2];
            t = if half > 0 { t + sq } else { sq };
        }
        c[k] = t;
    }
    let x0 = 2.0 * xc[0];
    let mut g = [0.0; 2];
    for j in 0..m {
        g[j] = x0 * x.g[j];
    }
    Series { c, g }
}

/// The Cauchy product truncated at order n − 1 (`_product_code(n, square=False)`): coefficient k is
/// `x0*yk + x1*y(k−1) + … + xk*y0`; the gain is x0·g_y + y0·g_x.
#[inline]
fn mul(x: &Series, y: &Series, n: usize, m: usize) -> Series {
    let mut c = [0.0; 5];
    for k in 0..n {
        let mut s = x.c[0] * y.c[k];
        for i in 1..=k {
            s += x.c[i] * y.c[k - i];
        }
        c[k] = s;
    }
    let (x0, y0) = (x.c[0], y.c[0]);
    let mut g = [0.0; 2];
    for j in 0..m {
        g[j] = x0 * y.g[j] + y0 * x.g[j];
    }
    Series { c, g }
}

/// `_pow`: x^r (r ≥ 1) by repeated squaring, with the Python's exact sequence of products.
fn pow_series(x: &Series, mut r: u32, n: usize, m: usize) -> Series {
    debug_assert!(r >= 1);
    let mut result: Option<Series> = None;
    let mut base = *x;
    loop {
        if r & 1 == 1 {
            result = Some(match result {
                None => base,
                Some(res) => mul(&res, &base, n, m),
            });
        }
        r >>= 1;
        if r == 0 {
            return result.expect("pow_series: r must be >= 1");
        }
        base = square(&base, n, m);
    }
}

/// `rectellipse_jet`: the jet of h = 1 − Σ_i ((s_i − c_i)/p_i)^r from its signals' jets (same d and m).
fn rectellipse_jet(jets: &[Jet], centers: &[f64], limits: &[f64], r: u32) -> Jet {
    let d = jets[0].d;
    let m = jets[0].m;
    let n = d + 1;
    let mut total = [0.0; 5];
    let mut tgain = [0.0; 2];
    for (idx, ((jet, &c), &p)) in jets.iter().zip(centers).zip(limits).enumerate() {
        let dv = &jet.derivs;
        let mut w = Series { c: [0.0; 5], g: [0.0; 2] };
        w.c[0] = (dv[0] - c) / p;
        for k in 1..d {
            w.c[k] = (dv[k] / FACT[k]) / p;
        }
        w.c[d] = (jet.drift / FACT[d]) / p;
        for j in 0..m {
            w.g[j] = (jet.gain[j] / FACT[d]) / p;
        }
        let wr = pow_series(&w, r, n, m);
        if idx == 0 {
            total = wr.c;
            tgain = wr.g;
        } else {
            for k in 0..n {
                total[k] += wr.c[k];
            }
            for j in 0..m {
                tgain[j] += wr.g[j];
            }
        }
    }
    let f = FACT[d];
    let mut derivs = [0.0; 4];
    derivs[0] = 1.0 - total[0];
    for k in 1..d {
        derivs[k] = FACT[k] * -total[k];
    }
    let hd = -total[d];
    let mut gain = [0.0; 2];
    for j in 0..m {
        gain[j] = -f * tgain[j];
    }
    Jet { derivs, d, drift: f * hd, gain, m }
}

/// `_signal_sensitivity`: ∂h^(k)/∂s^(j), k = 0..=d, for one signal of a rectellipse; `jet.derivs[0]`
/// already has the centre subtracted.
fn signal_sensitivity(jet: &Jet, p: f64, r: u32, j: usize) -> [f64; 5] {
    let d = jet.d;
    let mut out = [0.0; 5];
    if j > d {
        return out;
    }
    let n = d + 1;
    let dv = &jet.derivs;
    let mut w = Series { c: [0.0; 5], g: [0.0; 2] };
    w.c[0] = dv[0] / p;
    for k in 1..d {
        w.c[k] = (dv[k] / FACT[k]) / p;
    }
    w.c[d] = (jet.drift / FACT[d]) / p;
    let pc = if r > 1 {
        pow_series(&w, r - 1, n, 0).c
    } else {
        let mut one = [0.0; 5];
        one[0] = 1.0;
        one
    };
    let scale = -(r as f64) / (p * FACT[j]);
    for k in j..=d {
        out[k] = FACT[k] * scale * pc[k - j];
    }
    out
}

/// `_disturbance_margin`: the worst drop of b over the box |δd_a| ≤ ε_a — linear in d for the altitude kinds
/// (Σ ∂b/∂d_z over the signals, times ε_z), a per-axis polynomial of degree ≤ 3 for the lateral kinds
/// (`axis_drop`).
fn disturbance_margin_of(cfg: &Cfg, jets: &[Jet], gains: &[f64], eps: &[f64; 3]) -> f64 {
    let kind = cfg.kind;
    let delta = kind.relative_degree();
    if kind.is_altitude() {
        let e = eps[2];
        if e <= 0.0 {
            return 0.0;
        }
        let mut total = 0.0;
        for ((&o, jet), (&c, &p)) in kind.orders().iter().zip(jets).zip(cfg.center.iter().zip(cfg.limit.iter())) {
            let mut shifted = *jet;
            shifted.derivs[0] = jet.derivs[0] - c;
            let sens = signal_sensitivity(&shifted, p, cfg.r, 2 - o);
            let mut s = 0.0; // Python 3.11 sum(): 0 + x0 + x1 + … left to right
            for (k, sk) in gains.iter().zip(sens.iter()) {
                s += k * sk;
            }
            total += s + sens[delta];
        }
        return total.abs() * e;
    }
    let mut total = 0.0;
    for (i, ((&o, jet), (&c, &p))) in
        kind.orders().iter().zip(jets).zip(cfg.center.iter().zip(cfg.limit.iter())).enumerate()
    {
        let e = eps[i];
        let j = 2 - o;
        if e <= 0.0 || j > delta {
            continue;
        }
        total += axis_drop(jet, c, p, cfg.r, j, delta, gains, e);
    }
    total
}

/// `_axis_drop`: max(0, −min over |δ| ≤ e of b_i(δ) − b_i(0)), the cubic through δ = ±e, ±e/3.
#[allow(clippy::too_many_arguments)]
fn axis_drop(jet: &Jet, c: f64, p: f64, r: u32, j: usize, delta: usize, gains: &[f64], e: f64) -> f64 {
    let n = delta + 1;
    let dv = &jet.derivs;
    let mut base = Series { c: [0.0; 5], g: [0.0; 2] };
    base.c[0] = (dv[0] - c) / p;
    for k in 1..delta {
        base.c[k] = (dv[k] / FACT[k]) / p;
    }
    base.c[delta] = (jet.drift / FACT[delta]) / p;
    let b_of = |shift: f64| -> f64 {
        let mut w = base;
        w.c[j] += shift / (FACT[j] * p);
        let wc = pow_series(&w, r, n, 0).c;
        let mut s = 0.0;
        for (k, kk) in gains.iter().enumerate() {
            s += kk * FACT[k] * wc[k];
        }
        -s - FACT[delta] * wc[delta]
    };
    let xs = [-e, -e / 3.0, e / 3.0, e];
    let ys = [b_of(xs[0]), b_of(xs[1]), b_of(xs[2]), b_of(xs[3])];
    let b0 = b_of(0.0);
    let d1 = [(ys[1] - ys[0]) / (xs[1] - xs[0]), (ys[2] - ys[1]) / (xs[2] - xs[1]), (ys[3] - ys[2]) / (xs[3] - xs[2])];
    let d2 = [(d1[1] - d1[0]) / (xs[2] - xs[0]), (d1[2] - d1[1]) / (xs[3] - xs[1])];
    let d3 = (d2[1] - d2[0]) / (xs[3] - xs[0]);
    let (x0, x1, x2) = (xs[0], xs[1], xs[2]);
    let a3 = d3;
    let a2 = d2[0] - d3 * (x0 + x1 + x2);
    let a1 = d1[0] - d2[0] * (x0 + x1) + d3 * (x0 * x1 + x0 * x2 + x1 * x2);
    let a0 = ys[0] - a1 * x0 - a2 * x0 * x0 - a3 * x0.powf(3.0);
    let mut cands = [-e, e, f64::NAN, f64::NAN];
    if a3.abs() > 1e-300 {
        let disc = 4.0 * a2 * a2 - 12.0 * a3 * a1;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            cands[2] = (-2.0 * a2 + sq) / (6.0 * a3);
            cands[3] = (-2.0 * a2 - sq) / (6.0 * a3);
        }
    } else if a2.abs() > 1e-300 {
        cands[2] = -a1 / (2.0 * a2);
    }
    let mut least = f64::INFINITY;
    for &x in cands.iter() {
        if -e <= x && x <= e {
            let v = a0 + x * (a1 + x * (a2 + x * a3));
            if v < least {
                least = v;
            }
        }
    }
    f64::max(0.0, b0 - least)
}

/// Python's `x ** n` for a float x and a small non-negative int n: libm pow, `OverflowError` when a
/// finite base gives an infinite result.
#[inline]
fn py_pow(x: f64, n: u32) -> Result<f64, BarrierError> {
    if n == 0 {
        return Ok(1.0);
    }
    let v = x.powf(n as f64);
    if x.is_finite() && v.is_infinite() {
        return Err(BarrierError::Overflow);
    }
    Ok(v)
}

/// `_rate_margin`: Σ_axis max(0, −min over |δ| ≤ ε of Δb(Ω + δ e_axis)), Δb along an axis a parabola
/// through (−ε, lo), (0, 0), (ε, hi).  `jets` empty for tilt.
fn rate_margin_of(
    cfg: &Cfg,
    jets: &[Jet],
    st: &State,
    model: &Model,
    f: f64,
    gains: &[f64],
    eps: &[f64; 3],
) -> Result<f64, BarrierError> {
    let delta = cfg.kind.relative_degree();
    // rows: (row i of R, A = ∂b/∂Ṙ_i3, B = ∂b/∂(drift of R̈_i3))
    let mut rows = [(0usize, 0.0f64, 0.0f64); 2];
    let nrows;
    if cfg.kind == Kind::Tilt {
        rows[0] = (2, gains[1], 1.0);
        nrows = 1;
    } else {
        let k = -f / model.mass;
        let r = cfg.r;
        let rf = r as f64;
        for (i, ((&c, &p), jet)) in cfg.center.iter().zip(cfg.limit.iter()).zip(jets).enumerate() {
            let w0 = (jet.derivs[0] - c) / p;
            let w1 = jet.derivs[1] / p;
            let pc0 = py_pow(w0, r - 1)?;
            let pc1 = (r - 1) as f64 * py_pow(w0, r - 2)? * w1;
            let a = gains[delta - 1] * (-rf / p) * pc0 + (-((delta as u32 * r) as f64) / p) * pc1;
            let b = (-rf / p) * pc0;
            rows[i] = (i, k * a, k * b);
        }
        nrows = jets.len();
    }
    let rows = &rows[..nrows];
    let mut base = [(0.0f64, 0.0f64); 2];
    for (slot, &(i, _, _)) in base.iter_mut().zip(rows) {
        let (_, d1, d2, _) = column3(st, &st.omega, model, i);
        *slot = (d1, d2);
    }
    let change = |omega: &[f64; 3]| -> f64 {
        let mut total = 0.0;
        for (&(i, a, b), &(d1, d2)) in rows.iter().zip(base.iter()) {
            let (_, e1, e2, _) = column3(st, omega, model, i);
            total += a * (e1 - d1) + b * (e2 - d2);
        }
        total
    };
    let w = st.omega;
    let mut total = 0.0;
    for (axis, &e) in eps.iter().enumerate() {
        if e <= 0.0 {
            continue;
        }
        let mut up = w;
        up[axis] = w[axis] + e;
        let mut down = w;
        down[axis] = w[axis] - e;
        let hi = change(&up);
        let lo = change(&down);
        // Python's min(hi, lo): hi unless lo < hi
        let mut least = if lo < hi { lo } else { hi };
        let curv = hi + lo;
        if curv > 0.0 && (hi - lo).abs() < 2.0 * curv {
            least = -py_pow(hi - lo, 2)? / (8.0 * curv);
        }
        // Python's max(0.0, -least): 0.0 unless -least > 0.0
        let neg = -least;
        total += if neg > 0.0 { neg } else { 0.0 };
    }
    Ok(total)
}

// --------------------------------------------------------------------------------------------------
// ECBF

/// `_pole_data`: (gains K, chain coefficients): coeffs[i] = ascending coefficients of Π_{k≤i−1}(s + λ_k)
/// (i + 1 of them), K = the first δ coefficients of Π_{k≤δ}(s + λ_k).
fn pole_data(poles: &[f64]) -> ([f64; 4], [[f64; 4]; 4]) {
    let mut coeffs = [[0.0; 4]; 4];
    let mut c = [0.0; 5];
    c[0] = 1.0;
    let mut len = 1;
    for (i, &lam) in poles.iter().enumerate() {
        coeffs[i][..len].copy_from_slice(&c[..len]);
        // _times_s_plus: [λ c0] + [λ c_k + c_{k−1}] + [c_last]
        let mut nc = [0.0; 5];
        nc[0] = lam * c[0];
        for k in 1..len {
            nc[k] = lam * c[k] + c[k - 1];
        }
        nc[len] = c[len - 1];
        c = nc;
        len += 1;
    }
    let mut gains = [0.0; 4];
    let delta = poles.len();
    gains[..delta].copy_from_slice(&c[..delta]);
    (gains, coeffs)
}

fn all_finite(st: &State, f: Option<f64>) -> bool {
    let mut ok = st.pos.iter().chain(st.vel.iter()).chain(st.omega.iter()).all(|v| v.is_finite());
    ok &= st.r.iter().flatten().all(|v| v.is_finite());
    ok && f.is_none_or(f64::is_finite)
}

/// The ECBF constraint of barrier `cfg` at `st` (Python's `barrier_constraint(cfg, poles, state, model, F,
/// dist_margin=..., rate_margin=...)` on its pole path).
///
/// * `poles`: λ_1..λ_δ > 0, `poles[0]` applied first (δ = `cfg.kind.relative_degree()`).
/// * `f`: `None` for altitude kinds (F is their input), the thrust F* otherwise.
/// * `dist_margin` (m/s², world axes; altitude kinds use entry 2 for every signal, lateral kinds entries
///   0, 1): applied when some entry is > 0 and the kind is not tilt.
/// * `rate_margin` (rad/s, body axes): applied for lateral_position, lateral_velocity and tilt when some
///   entry is > 0.
///
/// Allocation-free.  Errors: see [`BarrierError`] and the module docs (what is deliberately unchecked).
pub fn barrier_constraint(
    cfg: &Cfg,
    poles: &[f64],
    st: &State,
    model: &Model,
    f: Option<f64>,
    dist_margin: Option<[f64; 3]>,
    rate_margin: Option<[f64; 3]>,
) -> Result<Constraint, BarrierError> {
    let kind = cfg.kind;
    debug_assert_eq!(cfg.n, kind.n_signals());
    let delta = kind.relative_degree();
    // (Python's order: state, then F's presence, then F's finiteness)
    if !all_finite(st, None) {
        return Err(BarrierError::NonFinite);
    }
    if kind.is_altitude() != f.is_none() {
        return Err(BarrierError::Thrust);
    }
    if !f.is_none_or(f64::is_finite) {
        return Err(BarrierError::NonFinite);
    }
    let fv = f.unwrap_or(0.0);
    let orders = kind.orders();
    let nsig = orders.len();
    let dummy = Jet { derivs: [0.0; 4], d: 0, drift: 0.0, gain: [0.0; 2], m: 0 };
    let mut sig = [dummy; 2];
    let jet = if kind == Kind::Tilt {
        // h = R33 − cos θ_max: R33's jet shifted by a constant
        let (r33, d1, d2, g) = column3(st, &st.omega, model, 2);
        Jet { derivs: [r33 - cfg.limit[0].cos(), d1, 0.0, 0.0], d: 2, drift: d2, gain: g, m: 2 }
    } else {
        for (axis, &o) in orders.iter().enumerate() {
            sig[axis] = if kind.is_altitude() {
                altitude_jet(st, model, o, delta)
            } else {
                lateral_jet(st, model, fv, axis, o, delta)
            };
        }
        rectellipse_jet(&sig[..nsig], &cfg.center[..nsig], &cfg.limit[..nsig], cfg.r)
    };
    let sig = &sig[..nsig];

    if poles.len() != delta {
        return Err(BarrierError::PoleCount { expected: delta, got: poles.len() });
    }
    let (gains, coeffs) = pole_data(poles);
    let mut chain = [0.0; 4];
    for i in 0..delta {
        let mut s = 0.0;
        for j in 0..=i {
            s += coeffs[i][j] * jet.derivs[j];
        }
        chain[i] = s;
    }
    let mut s = 0.0;
    for i in 0..delta {
        s += gains[i] * jet.derivs[i];
    }
    let mut b = jet.drift + s;
    if let Some(eps) = dist_margin {
        if kind != Kind::Tilt && eps.iter().any(|&e| e > 0.0) {
            b -= disturbance_margin_of(cfg, sig, &gains[..delta], &eps);
        }
    }
    if let Some(eps) = rate_margin {
        if kind.is_rate_kind() && eps.iter().any(|&e| e > 0.0) {
            b -= rate_margin_of(cfg, sig, st, model, fv, &gains[..delta], &eps)?;
        }
    }
    let mut derivs = [0.0; 4];
    derivs[..delta].copy_from_slice(&jet.derivs[..delta]);
    Ok(Constraint {
        a: jet.gain,
        m: jet.m,
        b,
        h: jet.derivs[0],
        derivs,
        delta,
        chain,
        drift: jet.drift,
        gains,
    })
}

// --------------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;

    fn hover() -> (State, Model) {
        let st = State {
            t: 0.0,
            pos: [0.3, -0.2, -2.5],
            vel: [0.1, 0.2, -0.3],
            r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            omega: [0.1, -0.2, 0.05],
            dist: [0.0, 0.0, 0.0],
        };
        (st, Model { mass: 1.5, gravity: 9.81, inertia: [0.02, 0.025, 0.04] })
    }

    #[test]
    fn altitude_position_r2_closed_form() {
        let (st, model) = hover();
        let cfg = Cfg { kind: Kind::AltitudePosition, center: [-3.0, 0.0], limit: [2.0, 0.0], n: 1, r: 2 };
        let c = barrier_constraint(&cfg, &[2.0, 3.0], &st, &model, None, None, None).unwrap();
        // h = 1 − ((z − c)/p)², ḣ = −2(z − c)ż/p², ḧ = −2(ż² + (z − c) z̈)/p², z̈ = g − F R33/m
        let (z, vz, p) = (st.pos[2] + 3.0, st.vel[2], 2.0);
        assert!((c.h - (1.0 - (z / p) * (z / p))).abs() < 1e-15);
        assert!((c.derivs[1] - (-2.0 * z * vz / (p * p))).abs() < 1e-15);
        assert!((c.drift - (-2.0 * (vz * vz + z * 9.81) / (p * p))).abs() < 1e-14);
        assert!((c.a[0] - (2.0 * z / (model.mass * p * p))).abs() < 1e-15);
        assert_eq!(&c.gains[..c.delta], &[6.0, 5.0]);
        assert!((c.chain[1] - (c.derivs[1] + 2.0 * c.h)).abs() < 1e-15);
    }

    #[test]
    fn tilt_value() {
        let (st, model) = hover();
        let cfg = Cfg { kind: Kind::Tilt, center: [0.0, 0.0], limit: [0.6, 0.0], n: 1, r: 4 };
        let c = barrier_constraint(&cfg, &[2.0, 3.0], &st, &model, Some(14.7), None, Some([0.1; 3])).unwrap();
        assert!((c.h - (1.0 - 0.6f64.cos())).abs() < 1e-15);
        assert_eq!(c.m, 2);
        assert!(barrier_constraint(&cfg, &[2.0, 3.0], &st, &model, None, None, None).is_err());
    }
}
