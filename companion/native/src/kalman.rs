//! Numeric kernels of quadsafe's `StateEstimator` (companion/law/estimator.py): the EKF prediction
//! sub-step and the selection (Joseph-form) measurement update, on an 18-state vector and its
//! 18×18 covariance, in place.
//!
//! Pure Rust, no dependencies, no `unsafe`: this file is meant to be dropped into a bigger crate as a
//! module.  Every scalar expression follows the Python's operation order (so the mean of a prediction
//! is bit-for-bit the Python's, `sin`/`cos`/`pow` being the platform libm's in both); the matrix
//! products sum in a different order than OpenBLAS does, so P agrees to rounding (diff_test.py: ≤ 2e-15
//! relative over whole flights, ≤ 8e-13 on random ill-scaled inputs).
//!
//! State x = [r (0..3), η = (φ, θ, ψ) (3..6), ṙ (6..9), Ω (9..12), d (12..15), δ (15..18)].

// Index loops mirror the Python's algebra; `!(d > 0.0)` is LAPACK's NaN-catching pivot test.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments, clippy::neg_cmp_op_on_partial_ord)]

pub const N: usize = 18;
pub type Vec18 = [f64; N];
pub type Mat18 = [[f64; N]; N];

/// The vehicle constants the model uses (`StateEstimator.m`, `.g`, `.kw`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Model {
    pub m: f64,
    pub g: f64,
    pub kw: [f64; 3],
}

/// The model's input for a step (`F_cmd`, `rates_cmd`, `input_known`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Input {
    pub f_cmd: f64,
    pub rates_cmd: [f64; 3],
    pub known: bool,
}

/// What a sub-step of length h needs that depends on h (and the noise model) alone:
/// `_step_constants(h)` = (Q, (aⁿ, c) per axis).
/// (The estimator makes its own, sparse, per sub-step; these dense ones are the tests' oracle.)
#[cfg(test)]
#[derive(Clone, Debug, PartialEq)]
pub struct StepConstants {
    pub q: Mat18,
    pub an: [f64; 3],
    pub c: [f64; 3],
}

/// The estimator's `RATE_LOOP_HZ` (companion/law/bridge.py; the estimator is given it, the tests use this).
#[cfg(test)]
pub const RATE_LOOP_HZ: f64 = 1000.0;

/// `mavlink_msgs.attitude.wrap_pi`: `(a + π) % 2π − π` with Python's float modulo (result has the
/// divisor's sign), and the `+π` that rounding can produce mapped to `−π`.
pub fn wrap_pi(angle: f64) -> f64 {
    let w = py_mod(angle + std::f64::consts::PI, 2.0 * std::f64::consts::PI) - std::f64::consts::PI;
    if w < std::f64::consts::PI {
        w
    } else {
        -std::f64::consts::PI
    }
}

/// Python's `float % float` (CPython float_rem).
fn py_mod(v: f64, w: f64) -> f64 {
    let mut m = v % w; // C fmod
    if m != 0.0 {
        if (w < 0.0) != (m < 0.0) {
            m += w;
        }
    } else {
        m = 0.0f64.copysign(w);
    }
    m
}

/// Python's `max(a, b)` for floats: `b` only if `b > a` (so a NaN `a` is kept).
#[inline]
fn py_max(a: f64, b: f64) -> f64 {
    if b > a {
        b
    } else {
        a
    }
}

/// The attitude-independent part of the Jacobian at level hover (`StateEstimator._A0`).
pub fn hover_jacobian(kw: &[f64; 3]) -> Mat18 {
    let mut a = base_jacobian(kw);
    for i in 0..3 {
        a[3 + i][9 + i] = 1.0;
    }
    a
}

/// The constant entries of the Jacobian (`StateEstimator._A` before any step fills its η-dependent ones).
fn base_jacobian(kw: &[f64; 3]) -> Mat18 {
    let mut a = [[0.0; N]; N];
    for i in 0..3 {
        a[i][6 + i] = 1.0; // ṙ
        a[6 + i][12 + i] = 1.0; // d
        a[9 + i][9 + i] = -kw[i]; // rate loop
        a[9 + i][15 + i] = 1.0; // δ
    }
    a[3][9] = 1.0;
    a
}

/// `_step_constants(h)` for a diagonal PSD matrix `qc_diag` (Qc, Qc_gust or Qc_unknown):
/// Q = Qc h + (A0 Qc + Qc A0ᵀ) h²/2 + A0 Qc A0ᵀ h³/3 and, per axis of the discrete rate loop,
/// aⁿ and (1 + a)/2·(1 − aⁿ)/(n (1 − a)) with a = 1 − Kω/RATE_LOOP_HZ, n = h·RATE_LOOP_HZ.
/// (The Python keeps these in a cache keyed by (h, input_known, gusty); so can the caller.)
#[cfg(test)]
pub fn step_constants(h: f64, kw: &[f64; 3], qc_diag: &Vec18) -> StepConstants {
    let a0 = hover_jacobian(kw);
    // AQ = A0 Qc (Qc diagonal: column j scaled by qc_j, as the dense product gives it exactly)
    let mut aq = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..N {
            aq[i][j] = a0[i][j] * qc_diag[j];
        }
    }
    let h2 = 0.5 * h * h;
    let h3 = h.powf(3.0) / 3.0;
    let mut q = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..N {
            // (AQ @ A0.T)[i][j]
            let mut s = 0.0;
            for k in 0..N {
                s += aq[i][k] * a0[j][k];
            }
            let qc = if i == j { qc_diag[i] } else { 0.0 };
            q[i][j] = qc * h + (aq[i][j] + aq[j][i]) * h2 + s * h3;
        }
    }
    let hr = 1.0 / RATE_LOOP_HZ;
    let nr = h / hr;
    let mut an = [0.0; 3];
    let mut c = [0.0; 3];
    for i in 0..3 {
        let a = 1.0 - kw[i] * hr;
        an[i] = a.powf(nr);
        c[i] = 0.5 * (1.0 + a) * (1.0 - an[i]) / (nr * (1.0 - a));
    }
    StepConstants { q, an, c }
}

/// One sub-step of length `h` of the EKF prediction (`StateEstimator._predict_step`), in place.
///
/// Mean: Ω in closed form for the discrete rate loop (constants `an`, `c` of `step_constants(h)`),
/// η by the midpoint rule with the step's mean rates, ṙ by Simpson and r by h²(a0 + 2 a_m)/6 on the
/// three stage attitudes; ψ wrapped to [−π, π).  With `input.known == false`: rates held, thrust
/// balancing gravity (k = (g + d_z)/max(cφ cθ, 0.5)).
/// Covariance: P ← Φ P Φᵀ + Q, Φ = I + A h + (A h)²/2 with A the Jacobian at the start of the step.
pub fn predict_step(
    x: &mut Vec18,
    p: &mut Mat18,
    h: f64,
    model: &Model,
    input: &Input,
    q: &Mat18,
    an: &[f64; 3],
    c: &[f64; 3],
) {
    let (phi, th, psi) = (x[3], x[4], x[5]);
    let known = input.known;
    let k_m = if known {
        input.f_cmd / model.m
    } else {
        (model.g + x[14]) / py_max(phi.cos() * th.cos(), 0.5)
    };
    let [kw0, kw1, kw2] = model.kw;
    let (rc0, rc1, rc2) = if known {
        (input.rates_cmd[0], input.rates_cmd[1], input.rates_cmd[2])
    } else {
        (x[9] - x[15] / kw0, x[10] - x[16] / kw1, x[11] - x[17] / kw2)
    };
    let (tg0, tg1, tg2) = (rc0 + x[15] / kw0, rc1 + x[16] / kw1, rc2 + x[17] / kw2);
    let (p0, q0, r0) = (x[9], x[10], x[11]);
    let (d0, d1, d2) = (p0 - tg0, q0 - tg1, r0 - tg2);
    let (pr, qr, rr) = (tg0 + d0 * c[0], tg1 + d1 * c[1], tg2 + d2 * c[2]);

    let (sf, cf, st, ct0) = (phi.sin(), phi.cos(), th.sin(), th.cos());
    let (sp, cp) = (psi.sin(), psi.cos());
    let ct = if ct0.abs() > 1e-3 { ct0 } else { 1e-3f64.copysign(ct0) };
    let tt = st / ct;
    let w = sf * qr + cf * rr;
    let fm = phi + 0.5 * h * (pr + w * tt);
    let tm = th + 0.5 * h * (cf * qr - sf * rr);
    let pm = psi + 0.5 * h * (w / ct);
    let (sfm, cfm, stm, ctm0) = (fm.sin(), fm.cos(), tm.sin(), tm.cos());
    let ctm = if ctm0.abs() > 1e-3 { ctm0 } else { 1e-3f64.copysign(ctm0) };
    let wm = sfm * qr + cfm * rr;
    let f1 = phi + h * (pr + wm * (stm / ctm));
    let t1 = th + h * (cfm * qr - sfm * rr);
    let p1 = psi + h * (wm / ctm);
    let (spm, cpm) = (pm.sin(), pm.cos());
    let (sf1, cf1, st1, ct1) = (f1.sin(), f1.cos(), t1.sin(), t1.cos());
    let (sp1, cp1) = (p1.sin(), p1.cos());

    let (dx, dy, dz) = (x[12], x[13], x[14] + model.g);
    let ax0 = dx - k_m * (cf * st * cp + sf * sp);
    let ay0 = dy - k_m * (cf * st * sp - sf * cp);
    let az0 = dz - k_m * (cf * ct0);
    let axm = dx - k_m * (cfm * stm * cpm + sfm * spm);
    let aym = dy - k_m * (cfm * stm * spm - sfm * cpm);
    let azm = dz - k_m * (cfm * ctm0);
    let ax1 = dx - k_m * (cf1 * st1 * cp1 + sf1 * sp1);
    let ay1 = dy - k_m * (cf1 * st1 * sp1 - sf1 * cp1);
    let az1 = dz - k_m * (cf1 * ct1);
    let (vx, vy, vz) = (x[6], x[7], x[8]);
    let hh = h * h;

    // Jacobian at the start of the step (before x changes): the constant part plus the η-dependent
    // entries, in _JR/_JC order.
    let sec2 = 1.0 / (ct * ct);
    let mut a = base_jacobian(&model.kw);
    a[3][10] = sf * tt;
    a[3][11] = cf * tt;
    a[4][10] = cf;
    a[4][11] = -sf;
    a[5][10] = sf / ct;
    a[5][11] = cf / ct;
    a[3][3] = (cf * q0 - sf * r0) * tt;
    a[4][3] = -sf * q0 - cf * r0;
    a[5][3] = (cf * q0 - sf * r0) / ct;
    a[3][4] = (sf * q0 + cf * r0) * sec2;
    a[5][4] = (sf * q0 + cf * r0) * st * sec2;
    a[6][3] = k_m * (sf * st * cp - cf * sp);
    a[6][4] = -k_m * cf * ct * cp;
    a[6][5] = k_m * (cf * st * sp - sf * cp);
    a[7][3] = k_m * (sf * st * sp + cf * cp);
    a[7][4] = -k_m * cf * ct * sp;
    a[7][5] = -k_m * (cf * st * cp + sf * sp);
    a[8][3] = k_m * sf * ct;
    a[8][4] = k_m * cf * st;

    x[0] += h * vx + hh * (ax0 + 2.0 * axm) / 6.0;
    x[1] += h * vy + hh * (ay0 + 2.0 * aym) / 6.0;
    x[2] += h * vz + hh * (az0 + 2.0 * azm) / 6.0;
    x[3] = f1;
    x[4] = t1;
    x[5] = wrap_pi(p1);
    x[6] = vx + h * (ax0 + 4.0 * axm + ax1) / 6.0;
    x[7] = vy + h * (ay0 + 4.0 * aym + ay1) / 6.0;
    x[8] = vz + h * (az0 + 4.0 * azm + az1) / 6.0;
    x[9] = tg0 + d0 * an[0];
    x[10] = tg1 + d1 * an[1];
    x[11] = tg2 + d2 * an[2];

    propagate_covariance(p, &a, h, q);
}

/// Structural pattern of the Jacobian A as `predict_step` builds it (constant entries and the
/// η-dependent ones): per row, its possibly nonzero columns.
const A_COLS: [&[usize]; N] = [
    &[6],
    &[7],
    &[8],
    &[3, 4, 9, 10, 11],
    &[3, 10, 11],
    &[3, 4, 10, 11],
    &[3, 4, 5, 12],
    &[3, 4, 5, 13],
    &[3, 4, 14],
    &[9, 15],
    &[10, 16],
    &[11, 17],
    &[],
    &[],
    &[],
    &[],
    &[],
    &[],
];

/// Per row, the possibly nonzero columns of Φ = I + A h + ½ (A h)² (the pattern of I ∪ A ∪ A²),
/// worked out at compile time from `A_COLS`.
struct Pattern {
    len: [usize; N],
    col: [[u8; N]; N],
}

const PHI: Pattern = phi_pattern();

const fn phi_pattern() -> Pattern {
    let mut nz = [[false; N]; N];
    let mut i = 0;
    while i < N {
        nz[i][i] = true;
        let mut a = 0;
        while a < A_COLS[i].len() {
            let k = A_COLS[i][a];
            nz[i][k] = true;
            let mut b = 0;
            while b < A_COLS[k].len() {
                nz[i][A_COLS[k][b]] = true;
                b += 1;
            }
            a += 1;
        }
        i += 1;
    }
    let mut p = Pattern { len: [0; N], col: [[0; N]; N] };
    let mut i = 0;
    while i < N {
        let mut j = 0;
        while j < N {
            if nz[i][j] {
                p.col[i][p.len[i]] = j as u8;
                p.len[i] += 1;
            }
            j += 1;
        }
        i += 1;
    }
    p
}

/// P ← Φ P Φᵀ + Q with Φ = I + A h + ½ (A h)², A the Jacobian built by `predict_step` (its nonzeros
/// within `A_COLS`): sparse products over Φ's pattern — the terms left out are the exact zeros of the
/// dense products the Python computes.
fn propagate_covariance(p: &mut Mat18, a: &Mat18, h: f64, q: &Mat18) {
    debug_assert!((0..N).all(|i| (0..N).all(|j| a[i][j] == 0.0 || A_COLS[i].contains(&j))));
    // Φ's pattern entries, row by row: (I + Ah)[i][j] + 0.5·(Ah Ah)[i][j]
    let mut phi = [[0.0; N]; N]; // phi[i][n]: the value at column PHI.col[i][n]
    for i in 0..N {
        let mut sq = [0.0; N];
        for &k in A_COLS[i] {
            let v = a[i][k] * h;
            for &j in A_COLS[k] {
                sq[j] += v * (a[k][j] * h);
            }
        }
        for n in 0..PHI.len[i] {
            let j = PHI.col[i][n] as usize;
            let id = if i == j { 1.0 } else { 0.0 };
            phi[i][n] = (id + a[i][j] * h) + 0.5 * sq[j];
        }
    }
    // T = Φ P (axpy on whole rows of P), then U = Φ Tᵀ = (Φ P Φᵀ)ᵀ the same way; P = Uᵀ + Q.
    let mut t = [[0.0; N]; N];
    rows_times(&phi, p, &mut t);
    let mut tt = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..N {
            tt[j][i] = t[i][j];
        }
    }
    rows_times(&phi, &tt, &mut t);
    for i in 0..N {
        for j in 0..N {
            p[i][j] = t[j][i] + q[i][j];
        }
    }
}

/// out = Φ M, Φ given by its values on `PHI`'s pattern.
#[inline]
fn rows_times(phi: &Mat18, m: &Mat18, out: &mut Mat18) {
    for i in 0..N {
        let mut row = [0.0; N];
        for n in 0..PHI.len[i] {
            let (k, v) = (PHI.col[i][n] as usize, phi[i][n]);
            let mk = &m[k];
            for j in 0..N {
                row[j] += v * mk[j];
            }
        }
        out[i] = row;
    }
}

/// Why an update could not be made.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UpdateError {
    /// Bad sizes: rows, z, r or R disagree, more than 18 rows, or a row index ≥ 18.
    Shape,
    /// S was not positive definite and its LU factorisation met an exact zero pivot (numpy's
    /// `LinAlgError("Singular matrix")`).
    Singular,
}

/// The measurement update of `StateEstimator._update` for z = H x + v, v ~ N(0, R), H selecting
/// `rows` of the state (filterpy's Joseph form, on the selected blocks), in place:
///
///   S = P[rows][:, rows] + R,  Kᵀ = S⁻¹ (P Hᵀ)ᵀ by Cholesky of S's lower triangle (LAPACK dposv on
///   Sᵀ with uplo 'U'); if S is not numerically positive definite, Kᵀ = S⁻¹ H P by LU with partial
///   pivoting (numpy.linalg.solve);
///   x ← x + K (z − x[rows]);
///   A = P − K (H P),  P ← A − (A Hᵀ − K diag(r)) Kᵀ.
///
/// `r` is R's diagonal (used in the Joseph term, as the Python does), `r_mat` R itself, row-major
/// k×k (used in S).  Returns the normalised velocity innovation squared (per component, on the
/// prior P) when `rows[3] == 6` (a position message, alone or first of a fused pair), else `None`.
/// On an error x and P are left unchanged.
pub fn update(
    x: &mut Vec18,
    p: &mut Mat18,
    z: &[f64],
    rows: &[usize],
    r: &[f64],
    r_mat: &[f64],
) -> Result<Option<f64>, UpdateError> {
    let k = rows.len();
    if k > N || z.len() != k || r.len() != k || r_mat.len() != k * k || rows.iter().any(|&i| i >= N) {
        return Err(UpdateError::Shape);
    }
    // S = H P Hᵀ + R, and the right-hand side (P Hᵀ)ᵀ: the columns `rows` of P, as rows.
    let mut s = [[0.0; N]; N];
    for a in 0..k {
        for b in 0..k {
            s[a][b] = p[rows[a]][rows[b]] + r_mat[a * k + b];
        }
    }
    let mut kt = [[0.0; N]; N]; // Kᵀ, k×18
    for a in 0..k {
        let c = rows[a];
        for j in 0..N {
            kt[a][j] = p[j][c];
        }
    }
    if !cholesky_solve(&mut s, &mut kt, k) {
        // LU fallback on S afresh, right-hand side H P (rows of P), as numpy.linalg.solve.
        for a in 0..k {
            for b in 0..k {
                s[a][b] = p[rows[a]][rows[b]] + r_mat[a * k + b];
            }
            kt[a] = p[rows[a]];
        }
        if !lu_solve(&mut s, &mut kt, k) {
            return Err(UpdateError::Singular);
        }
    }
    // x ← x + νᵀ Kᵀ
    let mut nu = [0.0; N];
    for a in 0..k {
        nu[a] = z[a] - x[rows[a]];
    }
    let mut dx = [0.0; N];
    for a in 0..k {
        let v = nu[a];
        for j in 0..N {
            dx[j] += v * kt[a][j];
        }
    }
    for j in 0..N {
        x[j] += dx[j];
    }
    // Normalised innovation squared of the velocity rows, on the prior P.
    let nis = if k >= 6 && rows[3] == 6 {
        let sv = |i: usize| p[rows[i]][rows[i]] + r[i];
        let (s0, s1, s2) = (sv(3), sv(4), sv(5));
        Some((nu[3] * nu[3] / s0 + nu[4] * nu[4] / s1 + nu[5] * nu[5] / s2) / 3.0)
    } else {
        None
    };
    // A = P − K (H P):  A[i][j] = P[i][j] − Σ_a Kᵀ[a][i] P[rows[a]][j]
    let mut am = [[0.0; N]; N];
    for i in 0..N {
        let mut acc = [0.0; N];
        for a in 0..k {
            let v = kt[a][i];
            let hp = &p[rows[a]];
            for j in 0..N {
                acc[j] += v * hp[j];
            }
        }
        for j in 0..N {
            am[i][j] = p[i][j] - acc[j];
        }
    }
    // P ← A − (A Hᵀ − K r) Kᵀ:  P[i][j] = A[i][j] − Σ_a (A[i][rows[a]] − Kᵀ[a][i] r[a]) Kᵀ[a][j]
    for i in 0..N {
        let mut acc = [0.0; N];
        for a in 0..k {
            let v = am[i][rows[a]] - kt[a][i] * r[a];
            let ka = &kt[a];
            for j in 0..N {
                acc[j] += v * ka[j];
            }
        }
        for j in 0..N {
            p[i][j] = am[i][j] - acc[j];
        }
    }
    Ok(nis)
}

/// Solve M X = B in place (B: k rows of 18), M the symmetric matrix of S's lower triangle (n = k),
/// by Cholesky M = L Lᵀ.  False, as LAPACK's dpotrf (info > 0), when a pivot is ≤ 0 or NaN.
fn cholesky_solve(s: &mut Mat18, b: &mut Mat18, k: usize) -> bool {
    // L overwrites S's lower triangle.
    for j in 0..k {
        let mut d = s[j][j];
        for m in 0..j {
            d -= s[j][m] * s[j][m];
        }
        if !(d > 0.0) {
            return false;
        }
        let ljj = d.sqrt();
        s[j][j] = ljj;
        for i in j + 1..k {
            let mut v = s[i][j];
            for m in 0..j {
                v -= s[i][m] * s[j][m];
            }
            s[i][j] = v / ljj;
        }
    }
    // L Y = B
    for i in 0..k {
        for m in 0..i {
            let l = s[i][m];
            let (lo, hi) = b.split_at_mut(i);
            let (bm, bi) = (&lo[m], &mut hi[0]);
            for j in 0..N {
                bi[j] -= l * bm[j];
            }
        }
        let inv = s[i][i];
        for j in 0..N {
            b[i][j] /= inv;
        }
    }
    // Lᵀ X = Y
    for i in (0..k).rev() {
        for m in i + 1..k {
            let l = s[m][i];
            let (lo, hi) = b.split_at_mut(m);
            let (bi, bm) = (&mut lo[i], &hi[0]);
            for j in 0..N {
                bi[j] -= l * bm[j];
            }
        }
        let inv = s[i][i];
        for j in 0..N {
            b[i][j] /= inv;
        }
    }
    true
}

/// Solve S X = B in place (n = k) by LU with partial pivoting (LAPACK dgesv: the first largest
/// |pivot|).  False on an exact zero pivot.
fn lu_solve(s: &mut Mat18, b: &mut Mat18, k: usize) -> bool {
    for c in 0..k {
        let mut piv = c;
        let mut best = s[c][c].abs();
        for i in c + 1..k {
            if s[i][c].abs() > best {
                best = s[i][c].abs();
                piv = i;
            }
        }
        if s[piv][c] == 0.0 {
            return false;
        }
        if piv != c {
            s.swap(piv, c);
            b.swap(piv, c);
        }
        let d = s[c][c];
        for i in c + 1..k {
            let f = s[i][c] / d;
            if f != 0.0 {
                for j in c..k {
                    s[i][j] -= f * s[c][j];
                }
                let (lo, hi) = b.split_at_mut(i);
                let (bc, bi) = (&lo[c], &mut hi[0]);
                for j in 0..N {
                    bi[j] -= f * bc[j];
                }
            }
        }
    }
    for i in (0..k).rev() {
        for m in i + 1..k {
            let f = s[i][m];
            let (lo, hi) = b.split_at_mut(m);
            let (bi, bm) = (&mut lo[i], &hi[0]);
            for j in 0..N {
                bi[j] -= f * bm[j];
            }
        }
        let d = s[i][i];
        for j in 0..N {
            b[i][j] /= d;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spd(seed: u64) -> Mat18 {
        let mut st = seed;
        let mut rnd = || {
            st = st.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((st >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let mut m = [[0.0; N]; N];
        for row in m.iter_mut() {
            for v in row.iter_mut() {
                *v = rnd() * 0.1;
            }
        }
        let mut p = [[0.0; N]; N];
        for i in 0..N {
            for j in 0..N {
                let mut s = 0.0;
                for k in 0..N {
                    s += m[i][k] * m[j][k];
                }
                p[i][j] = s + if i == j { 1e-4 } else { 0.0 };
            }
        }
        p
    }

    #[test]
    fn wrap_pi_matches_python() {
        use std::f64::consts::PI;
        assert_eq!(wrap_pi(PI), -PI);
        assert_eq!(wrap_pi(-PI), -PI);
        assert_eq!(wrap_pi(0.0), 0.0);
        assert!((wrap_pi(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-15);
        assert!((wrap_pi(-7.0) - (-7.0 + 2.0 * PI)).abs() < 1e-15);
    }

    #[test]
    fn cholesky_and_lu_agree() {
        let p = spd(3);
        let rows = [0usize, 1, 2, 6, 7, 8, 3, 4, 5, 9, 10, 11];
        let mut s1 = [[0.0; N]; N];
        for a in 0..12 {
            for b in 0..12 {
                s1[a][b] = p[rows[a]][rows[b]];
            }
        }
        let mut s2 = s1;
        let mut b1 = [[0.0; N]; N];
        for a in 0..12 {
            b1[a] = p[rows[a]];
        }
        let mut b2 = b1;
        assert!(cholesky_solve(&mut s1, &mut b1, 12));
        assert!(lu_solve(&mut s2, &mut b2, 12));
        for a in 0..12 {
            for j in 0..N {
                assert!((b1[a][j] - b2[a][j]).abs() < 1e-9 * (1.0 + b1[a][j].abs()));
            }
        }
    }

    #[test]
    fn update_keeps_p_symmetric_and_shrinks_it() {
        let mut p = spd(5);
        let p0 = p;
        let mut x = [0.1; N];
        let rows = [0usize, 1, 2, 6, 7, 8];
        let r = [4e-4, 4e-4, 4e-4, 2.5e-3, 2.5e-3, 2.5e-3];
        let mut rm = [0.0; 36];
        for i in 0..6 {
            rm[i * 6 + i] = r[i];
        }
        let nis = update(&mut x, &mut p, &[0.0; 6], &rows, &r, &rm).unwrap();
        assert!(nis.is_some());
        for i in 0..N {
            assert!(p[i][i] <= p0[i][i] + 1e-15);
            for j in 0..N {
                assert!((p[i][j] - p[j][i]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn indefinite_s_takes_the_lu_path() {
        let mut p = [[0.0; N]; N];
        for i in 0..N {
            p[i][i] = 1.0;
        }
        p[0][0] = -2.0; // S[0][0] = −2 + r < 0
        let mut x = [0.0; N];
        let rows = [0usize, 1, 2, 6, 7, 8];
        let r = [1e-2; 6];
        let mut rm = [0.0; 36];
        for i in 0..6 {
            rm[i * 6 + i] = r[i];
        }
        let z = [1.0; 6];
        update(&mut x, &mut p, &z, &rows, &r, &rm).unwrap();
        // K[0][0] = P00 / (P00 + r) = −2 / −1.99
        assert!((x[0] - (-2.0 / -1.99)).abs() < 1e-12);
    }

    #[test]
    fn hover_step_keeps_hover() {
        let model = Model { m: 0.45, g: 9.81, kw: [20.0, 20.0, 10.0] };
        let input = Input { f_cmd: 0.45 * 9.81, rates_cmd: [0.0; 3], known: true };
        let qc = [1e-10; N];
        let c = step_constants(0.004, &model.kw, &qc);
        let mut x = [0.0; N];
        x[2] = -3.0;
        let mut p = spd(9);
        predict_step(&mut x, &mut p, 0.004, &model, &input, &c.q, &c.an, &c.c);
        assert_eq!(x[2], -3.0);
        assert!(x.iter().enumerate().all(|(i, v)| i == 2 || *v == 0.0));
    }
}
