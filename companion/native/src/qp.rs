//! Exact n = 1 / n = 2 Euclidean projection onto half-planes `a·u + b >= 0`, with the
//! lexicographic least-common-margin infeasibility policy.
//!
//! A line-by-line port of `companion/law/qp.py`, `solve_projection(..., backend="exact")`
//! (see that module's docstring for the mathematics).  Pure Rust, no dependencies, no
//! `use crate::...`: it can be dropped into any crate as `mod qp;`.
//!
//! Floating point is reproduced operation by operation (same formulas, same evaluation order,
//! no FMA), including the vertex cost `(x - ux)**2`, which Python evaluates with libm `pow`
//! (not always equal to `x * x`!): we call the same `pow` for every cost that can matter.
//!
//! Indices (`active`, `relaxed`, multipliers' positions) refer to the caller's `rows` slice.

pub const REL_TOL: f64 = 1e-12; // feasibility tolerance, relative
pub const DEGENERATE: f64 = 1e-12; // ‖a‖ <= DEGENERATE·|b|: row judged by the sign of b alone
pub const PARALLEL: f64 = 1e-14; // |det| of unit normals below which lines are parallel

/// `a·u + b >= 0`; only `a[..n]` is used (`n` = 1 or 2, must equal `u0.len()`).
/// `priority` 0 = hard (never relaxed), larger = relaxed earlier.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Row {
    pub a: [f64; 2],
    pub n: usize,
    pub b: f64,
    pub priority: u32,
}

#[cfg(test)]
impl Row {
    /// A 1-D row `a·u + b >= 0`.
    pub fn new1(a: f64, b: f64, priority: u32) -> Row {
        Row { a: [a, 0.0], n: 1, b, priority }
    }
    /// A 2-D row `a[0]·u[0] + a[1]·u[1] + b >= 0`.
    pub fn new2(a: [f64; 2], b: f64, priority: u32) -> Row {
        Row { a, n: 2, b, priority }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    Optimal,
    Relaxed,
    InfeasibleInputs,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Optimal => "optimal",
            Status::Relaxed => "relaxed",
            Status::InfeasibleInputs => "infeasible_inputs",
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct QpResult {
    /// The solution; only `u[..n]` is meaningful (`u[1] == 0.0` when n = 1).
    pub u: [f64; 2],
    pub n: usize,
    pub status: Status,
    /// Indices binding at u (|ã·u + b̃| within the feasibility tolerance), ascending.
    pub active: Vec<usize>,
    /// Per row: max(0, −(a·u + b)).
    pub slack: Vec<f64>,
    /// Rows of relaxed classes (and never-satisfiable degenerate rows), ascending.
    pub relaxed: Vec<usize>,
    /// KKT μ_i >= 0 on the raw rows, one per row — only for `Optimal`; empty otherwise.
    pub multipliers: Vec<f64>,
    /// (priority, t_c) per relaxed class; `[(0, t_0)]` for `InfeasibleInputs`.
    pub margins: Vec<(u32, f64)>,
    /// Candidate points examined by the final projection.
    pub candidates: usize,
}

#[cfg(test)]
impl QpResult {
    pub fn u(&self) -> &[f64] {
        &self.u[..self.n]
    }
}

/// Where Python raises (ValueError, or an internal TypeError on a "cannot happen" path).
#[derive(Clone, Debug, PartialEq)]
pub enum QpError {
    /// u0 contains NaN or ±inf.
    NonFiniteNominal,
    /// u0.len() is not 1 or 2.
    BadDimension(usize),
    /// Row `k` has `n` != u0.len().
    RowDimension { k: usize, got: usize, n: usize },
    /// Row `k` has a non-finite entry.
    NonFiniteRow { k: usize },
    /// safe_default was needed and has the wrong length.
    SafeDefaultDimension { got: usize, n: usize },
    /// A path on which the Python raises TypeError (None used as a number); not expected
    /// in exact arithmetic.
    Internal(&'static str),
}

impl std::fmt::Display for QpError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            QpError::NonFiniteNominal => write!(f, "non-finite nominal"),
            QpError::BadDimension(n) => {
                write!(f, "exact backend handles n = 1 or 2, got n = {n}")
            }
            QpError::RowDimension { k, got, n } => {
                write!(f, "constraint {k}: a has {got} entries, u has {n}")
            }
            QpError::NonFiniteRow { k } => write!(f, "constraint {k}: non-finite data"),
            QpError::SafeDefaultDimension { got, n } => {
                write!(f, "safe_default has {got} entries, u has {n}")
            }
            QpError::Internal(s) => write!(f, "internal: {s}"),
        }
    }
}

impl std::error::Error for QpError {}

// ------------------------------------------------------------------------------------------
// Internal normalised rows (ã, b̃, caller index) with ‖ã‖ = 1.

#[derive(Clone, Copy, Debug)]
struct NRow {
    a: [f64; 2],
    b: f64,
    k: usize,
}

const NO_ROW: usize = usize::MAX; // the far box's rows (index -1 in Python)

#[inline(always)]
fn tol2(b: f64, u: [f64; 2]) -> f64 {
    REL_TOL * (1.0 + b.abs() + (u[0].abs() + u[1].abs()))
}

#[inline(always)]
fn tol1(b: f64, u: f64) -> f64 {
    REL_TOL * (1.0 + b.abs() + u.abs())
}

#[inline(always)]
fn sat2(r: &NRow, u: [f64; 2]) -> bool {
    r.a[0] * u[0] + r.a[1] * u[1] + r.b >= -REL_TOL * (1.0 + r.b.abs() + (u[0].abs() + u[1].abs()))
}

#[inline(always)]
fn sat1(r: &NRow, u: f64) -> bool {
    r.a[0] * u + r.b >= -tol1(r.b, u)
}

/// `x ** 2` exactly as CPython evaluates it: libm `pow(x, 2.0)` (black_box keeps LLVM from
/// folding it into `x * x`, which differs from glibc's pow in ~0.1 % of cases by one ulp).
#[inline(always)]
fn py_sq(x: f64) -> f64 {
    x.powf(std::hint::black_box(2.0))
}

#[inline(always)]
fn py_max0(x: f64) -> f64 {
    // Python's max(x, 0.0): x unless 0.0 > x (keeps -0.0 and NaN like Python)
    if 0.0 > x {
        0.0
    } else {
        x
    }
}

#[derive(Clone, Copy, Debug)]
struct Proj {
    u: [f64; 2],
    mu: [(usize, f64); 2],
    nmu: usize,
    cand: usize,
}

// ------------------------------------------------------------------------------------------
// Exact projections.

fn project1(u0: f64, rows: &[NRow]) -> Option<Proj> {
    let (mut lo, mut hi, mut klo, mut khi) = (f64::NEG_INFINITY, f64::INFINITY, NO_ROW, NO_ROW);
    for r in rows {
        let (a, b) = (r.a[0], r.b);
        if a > 0.0 {
            if -b > lo {
                lo = -b;
                klo = r.k;
            }
        } else if b < hi {
            hi = b;
            khi = r.k;
        }
    }
    if lo > hi + REL_TOL * (1.0 + lo.abs() + hi.abs()) {
        return None;
    }
    let none = (NO_ROW, 0.0);
    if u0 < lo {
        return Some(Proj { u: [lo, 0.0], mu: [(klo, lo - u0), none], nmu: 1, cand: 1 });
    }
    if u0 > hi {
        return Some(Proj { u: [hi, 0.0], mu: [(khi, u0 - hi), none], nmu: 1, cand: 1 });
    }
    Some(Proj { u: [u0, 0.0], mu: [none, none], nmu: 0, cand: 1 })
}

fn project2(ux: f64, uy: f64, rows: &[NRow]) -> Option<Proj> {
    let u = [ux, uy];
    let none = (NO_ROW, 0.0);
    let viol = |r: &NRow| r.a[0] * ux + r.a[1] * uy + r.b < -tol2(r.b, u);
    // Single violated lines, in order.
    let mut ncand = 1usize;
    let mut any = false;
    for r in rows {
        if !viol(r) {
            continue;
        }
        any = true;
        let (ax, ay) = (r.a[0], r.a[1]);
        let g = ax * ux + ay * uy + r.b;
        let p = [ux - g * ax, uy - g * ay];
        ncand += 1;
        if rows.iter().all(|q| sat2(q, p)) {
            return Some(Proj { u: p, mu: [(r.k, -g), none], nmu: 1, cand: ncand });
        }
    }
    if !any {
        return Some(Proj { u, mu: [none, none], nmu: 0, cand: 1 });
    }
    // Vertices of a violated line with any other line (each unordered pair once).
    let mut best: Option<[f64; 2]> = None;
    let mut best_cost = f64::INFINITY;
    let mut best_mu = [none, none];
    for ri in rows {
        if !viol(ri) {
            continue;
        }
        let ([aix, aiy], bi, ki) = (ri.a, ri.b, ri.k);
        for rj in rows {
            let ([ajx, ajy], bj, kj) = (rj.a, rj.b, rj.k);
            if kj == ki || (kj < ki && viol(rj)) {
                continue;
            }
            let det = aix * ajy - aiy * ajx;
            if det.abs() <= PARALLEL {
                continue;
            }
            let x = (-bi * ajy + bj * aiy) / det;
            let y = (-aix * bj + ajx * bi) / det;
            ncand += 1;
            let (dx, dy) = (x - ux, y - uy);
            // Python: cost = (x-ux)**2 + (y-uy)**2 via pow (within 1 ulp of dx*dx per term).
            // Cheap reject first: a product-based cost clearly above best_cost means
            // the pow-based one is too.
            let fast = dx * dx + dy * dy;
            if fast > best_cost * (1.0 + 1e-13) {
                continue;
            }
            let cost = py_sq(dx) + py_sq(dy);
            if cost >= best_cost {
                continue;
            }
            let p = [x, y];
            if rows.iter().all(|q| sat2(q, p)) {
                let mi = (dx * ajy - dy * ajx) / det;
                let mj = (aix * dy - aiy * dx) / det;
                best = Some(p);
                best_cost = cost;
                best_mu = [(ki, mi), (kj, mj)];
            }
        }
    }
    let p = best?;
    let mut mu = best_mu;
    let mut nmu = 2;
    let m_min = if best_mu[1].1 < best_mu[0].1 { best_mu[1].1 } else { best_mu[0].1 };
    if m_min < 0.0 {
        let (m, k) = conic_multipliers(ux, uy, p, rows, best_mu);
        mu = m;
        nmu = k;
    }
    Some(Proj { u: p, mu, nmu, cand: ncand })
}

/// Degenerate vertex (>= 3 lines through it): find a single binding row or pair of binding rows
/// with μ >= 0; else keep the fallback pair.
fn conic_multipliers(
    ux: f64,
    uy: f64,
    p: [f64; 2],
    rows: &[NRow],
    fallback: [(usize, f64); 2],
) -> ([(usize, f64); 2], usize) {
    let (dx, dy) = (p[0] - ux, p[1] - uy);
    let binding = |r: &NRow| (r.a[0] * p[0] + r.a[1] * p[1] + r.b).abs() <= tol2(r.b, p);
    let none = (NO_ROW, 0.0);
    for r in rows {
        if !binding(r) {
            continue;
        }
        let (ax, ay) = (r.a[0], r.a[1]);
        let m = dx * ax + dy * ay;
        if m >= 0.0 && (dx * ay - dy * ax).abs() <= REL_TOL * (1.0 + dx.abs() + dy.abs()) {
            return ([(r.k, m), none], 1);
        }
    }
    for (i, ri) in rows.iter().enumerate() {
        if !binding(ri) {
            continue;
        }
        let [aix, aiy] = ri.a;
        for rj in &rows[i + 1..] {
            if !binding(rj) {
                continue;
            }
            let [ajx, ajy] = rj.a;
            let det = aix * ajy - aiy * ajx;
            if det.abs() <= PARALLEL {
                continue;
            }
            let mi = (dx * ajy - dy * ajx) / det;
            let mj = (aix * dy - aiy * dx) / det;
            if mi >= 0.0 && mj >= 0.0 {
                return ([(ri.k, mi), (rj.k, mj)], 2);
            }
        }
    }
    (fallback, 2)
}

#[inline]
fn project(u0: [f64; 2], n: usize, rows: &[NRow]) -> Option<Proj> {
    if n == 1 {
        project1(u0[0], rows)
    } else {
        project2(u0[0], u0[1], rows)
    }
}

// ------------------------------------------------------------------------------------------
// Least common margin t (the policy's LP), exact by vertex enumeration in (u, t).

#[inline(always)]
fn det3(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
        + a[2] * (b[0] * c[1] - b[1] * c[0])
}

/// Is {ã·u + b̃ >= 0} bounded?  Iff the normals positively span Rⁿ.
fn bounded(rows: &[NRow], n: usize) -> bool {
    if n == 1 {
        return rows.iter().any(|r| r.a[0] > 0.0) && rows.iter().any(|r| r.a[0] < 0.0);
    }
    if rows.len() < 3 {
        return false;
    }
    let mut ang: Vec<f64> = rows.iter().map(|r| r.a[1].atan2(r.a[0])).collect();
    ang.sort_by(|x, y| x.partial_cmp(y).unwrap_or(std::cmp::Ordering::Equal));
    let mut gmax = ang[0] + 2.0 * std::f64::consts::PI - ang[ang.len() - 1];
    for w in ang.windows(2) {
        let g = w[1] - w[0];
        if g > gmax {
            gmax = g;
        }
    }
    gmax < std::f64::consts::PI - 1e-9
}

/// min t >= 0 s.t. hard rows hold and soft rows hold shifted by t; None if no feasible vertex.
/// (Python switches to a numpy batch above 48 candidate vertices; same value, see the report.)
fn least_margin(hard: &[NRow], soft: &[NRow], n: usize, scale: f64) -> Option<f64> {
    if soft.is_empty() {
        return Some(0.0);
    }
    let mut h: Vec<NRow> = Vec::with_capacity(hard.len() + 2 * n);
    h.extend_from_slice(hard);
    if !bounded(hard, n) {
        let big = 1e9 * scale;
        for i in 0..n {
            let mut e = [0.0f64; 2];
            e[i] = 1.0;
            h.push(NRow { a: e, b: big, k: NO_ROW });
            h.push(NRow { a: [-e[0], -e[1]], b: big, k: NO_ROW });
        }
    }
    let ns = soft.len();
    let m = ns + h.len();
    let row = |i: usize| -> (&NRow, f64) {
        if i < ns {
            (&soft[i], 1.0)
        } else {
            (&h[i - ns], 0.0)
        }
    };
    let mut best = f64::INFINITY;
    if n == 1 {
        for i in 0..ns {
            let (ri, ti) = row(i);
            for j in i + 1..m {
                let (rj, tj) = row(j);
                let (a, b, c, d) = (ri.a[0], ti, rj.a[0], tj);
                let det = a * d - b * c;
                if det.abs() <= PARALLEL {
                    continue;
                }
                let (r0, r1) = (-ri.b, -rj.b);
                let t_raw = (a * r1 - c * r0) / det;
                if t_raw >= best {
                    continue;
                }
                let u = (r0 * d - b * r1) / det;
                let t = py_max0(t_raw);
                if h.iter().all(|r| sat1(r, u))
                    && soft.iter().all(|r| r.a[0] * u + r.b + t >= -tol1(r.b, u))
                {
                    best = t;
                    if is_pos_zero(best) {
                        return Some(best); // final: see is_pos_zero
                    }
                }
            }
        }
    } else {
        let mut last_violator = 0usize;
        for i in 0..ns {
            let (ri, ti) = row(i);
            let mi = [ri.a[0], ri.a[1], ti];
            for j in i + 1..m {
                let (rj, tj) = row(j);
                let mj = [rj.a[0], rj.a[1], tj];
                for l in j + 1..m {
                    let (rl, tl) = row(l);
                    let ml = [rl.a[0], rl.a[1], tl];
                    let det = det3(mi, mj, ml);
                    if det.abs() <= PARALLEL {
                        continue;
                    }
                    let (r0, r1, r2) = (-ri.b, -rj.b, -rl.b);
                    // column 2 (t) replaced by r
                    let t_raw = det3([mi[0], mi[1], r0], [mj[0], mj[1], r1], [ml[0], ml[1], r2]) / det;
                    if t_raw >= best {
                        continue;
                    }
                    let x = det3([r0, mi[1], mi[2]], [r1, mj[1], mj[2]], [r2, ml[1], ml[2]]) / det;
                    let y = det3([mi[0], r0, mi[2]], [mj[0], r1, mj[2]], [ml[0], r2, ml[2]]) / det;
                    let u = [x, y];
                    let t = py_max0(t_raw);
                    // Python: all(H satisfied) and all(soft satisfied with +t): a pure conjunction,
                    // checked here starting with the row that rejected the last candidate.
                    let check = |q: usize| -> bool {
                        if q < ns {
                            let r = &soft[q];
                            r.a[0] * u[0] + r.a[1] * u[1] + r.b + t >= -tol2(r.b, u)
                        } else {
                            sat2(&h[q - ns], u)
                        }
                    };
                    let mut ok = check(last_violator);
                    if ok {
                        for q in 0..m {
                            if q != last_violator && !check(q) {
                                last_violator = q;
                                ok = false;
                                break;
                            }
                        }
                    }
                    if ok {
                        best = t;
                        if is_pos_zero(best) {
                            return Some(best); // final: see is_pos_zero
                        }
                    }
                }
            }
        }
    }
    if best == f64::INFINITY {
        None
    } else {
        Some(best)
    }
}

/// Once the running minimum is +0.0 the vertex loop cannot change it any more (a later
/// candidate needs t_raw < +0.0 to be examined, and then max(t_raw, 0.0) is +0.0 again, or
/// -0.0 is skipped as -0.0 >= +0.0), so the enumeration may stop: bit-identical result.
#[inline(always)]
fn is_pos_zero(x: f64) -> bool {
    x.to_bits() == 0
}

#[inline]
fn shifted(rows: &[NRow], t: f64, out: &mut Vec<NRow>) {
    out.extend(rows.iter().map(|r| NRow { a: r.a, b: r.b + t, k: r.k }));
}

// ------------------------------------------------------------------------------------------

struct Solved {
    proj: Proj,
    status: Status,
    relaxed: Vec<usize>,
    margins: Vec<(u32, f64)>,
}

/// argmin ½‖u − u0‖² s.t. a_i·u + b_i >= 0, with the infeasibility policy of qp.py.
///
/// `safe_default` (default u0) is the target only when the hard (priority-0) rows are
/// themselves inconsistent; it is checked (length) only then, like Python.
pub fn solve_projection(
    u0: &[f64],
    rows: &[Row],
    safe_default: Option<&[f64]>,
) -> Result<QpResult, QpError> {
    if !u0.iter().all(|x| x.is_finite()) {
        return Err(QpError::NonFiniteNominal);
    }
    let n = u0.len();
    if n != 1 && n != 2 {
        return Err(QpError::BadDimension(n));
    }
    let uu = if n == 2 { [u0[0], u0[1]] } else { [u0[0], 0.0] };

    // _normalise
    let mut nrows: Vec<NRow> = Vec::with_capacity(rows.len());
    let mut degenerate: Vec<(usize, f64)> = Vec::new();
    for (k, c) in rows.iter().enumerate() {
        if c.n != n {
            return Err(QpError::RowDimension { k, got: c.n, n });
        }
        let b = c.b;
        if !(c.a[..n].iter().all(|x| x.is_finite()) && b.is_finite()) {
            return Err(QpError::NonFiniteRow { k });
        }
        let na = if n == 2 {
            (c.a[0] * c.a[0] + c.a[1] * c.a[1]).sqrt()
        } else {
            (c.a[0] * c.a[0]).sqrt()
        };
        if na <= DEGENERATE * b.abs() || na == 0.0 {
            degenerate.push((k, b));
        } else {
            let a = if n == 2 { [c.a[0] / na, c.a[1] / na] } else { [c.a[0] / na, 0.0] };
            nrows.push(NRow { a, b: b / na, k });
        }
    }

    let solved = solve_exact(uu, n, rows, &nrows, &degenerate, safe_default)?;
    Ok(finish(solved, n, rows))
}

fn solve_exact(
    u0: [f64; 2],
    n: usize,
    cons: &[Row],
    rows: &[NRow],
    degenerate: &[(usize, f64)],
    safe_default: Option<&[f64]>,
) -> Result<Solved, QpError> {
    // never-satisfiable degenerate rows (ascending k)
    let bad: Vec<usize> = degenerate
        .iter()
        .filter(|(_, b)| *b < -REL_TOL * (1.0 + b.abs()))
        .map(|(k, _)| *k)
        .collect();
    if bad.is_empty() {
        if let Some(p) = project(u0, n, rows) {
            return Ok(Solved { proj: p, status: Status::Optimal, relaxed: Vec::new(), margins: Vec::new() });
        }
    }
    let hard_bad = bad.iter().any(|&k| cons[k].priority == 0);

    // Rows grouped by class, most important first, caller order within a class.
    let mut ordered: Vec<NRow> = rows.to_vec();
    ordered.sort_by_key(|r| cons[r.k].priority); // stable
    // class spans (priority, start, end)
    let mut spans: Vec<(u32, usize, usize)> = Vec::new();
    for (i, r) in ordered.iter().enumerate() {
        let p = cons[r.k].priority;
        match spans.last_mut() {
            Some(s) if s.0 == p => s.2 = i + 1,
            _ => spans.push((p, i, i + 1)),
        }
    }
    let hard_end = match spans.first() {
        Some(&(0, _, e)) => e,
        _ => 0,
    };
    let hard = &ordered[..hard_end];
    let classes: &[(u32, usize, usize)] = if hard_end > 0 { &spans[1..] } else { &spans[..] };

    let mut mx = 0.0f64;
    let mut first = true;
    for x in u0[..n].iter().map(|x| x.abs()).chain(rows.iter().map(|r| r.b.abs())) {
        if first || x > mx {
            mx = x;
            first = false;
        }
    }
    let scale = 1.0 + mx;
    let hairs = [0.0, REL_TOL * scale, 1e3 * REL_TOL * scale];

    let t_hard = if !hard.is_empty() {
        least_margin(&[], hard, n, scale).ok_or(QpError::Internal("no least margin for the hard rows"))?
    } else {
        0.0
    };
    if hard_bad || t_hard > 0.0 {
        let target = match safe_default {
            None => u0,
            Some(s) => {
                if s.len() != n {
                    return Err(QpError::SafeDefaultDimension { got: s.len(), n });
                }
                if n == 2 {
                    [s[0], s[1]]
                } else {
                    [s[0], 0.0]
                }
            }
        };
        let mut sol = None;
        let mut buf: Vec<NRow> = Vec::with_capacity(hard.len());
        for &hair in &hairs {
            if sol.is_none() {
                buf.clear();
                shifted(hard, t_hard + hair, &mut buf);
                sol = project(target, n, &buf);
            }
        }
        let sol = sol.ok_or(QpError::Internal("inflated input set empty"))?;
        let mut relaxed: Vec<usize> = rows.iter().map(|r| r.k).chain(bad.iter().copied()).collect();
        relaxed.sort_unstable();
        relaxed.dedup();
        return Ok(Solved { proj: sol, status: Status::InfeasibleInputs, relaxed, margins: vec![(0, t_hard)] });
    }

    // Step 1: the most important classes that can all be kept exact with the hard rows.
    let mut exact_end = hard_end;
    let mut keep = 0usize;
    for &(c, _, e) in classes {
        if bad.iter().any(|&k| cons[k].priority == c) || project(u0, n, &ordered[..e]).is_none() {
            break;
        }
        exact_end = e;
        keep += 1;
    }
    let soft_classes = &classes[keep..];
    // Steps 2 and 3, with a hair more margin if rounding left the shifted set a hair too small.
    let mut out = None;
    for &hair in &hairs {
        out = relax(u0, &ordered, exact_end, soft_classes, n, scale, hair);
        if out.is_some() {
            break;
        }
    }
    let (sol, margins, mut relaxed) = match out {
        Some(o) => o,
        None => {
            let p = project(u0, n, hard).ok_or(QpError::Internal("hard rows infeasible after relaxation"))?;
            let rel: Vec<usize> =
                soft_classes.iter().flat_map(|&(_, s, e)| ordered[s..e].iter().map(|r| r.k)).collect();
            (p, Vec::new(), rel)
        }
    };
    relaxed.extend(bad.iter().copied());
    relaxed.sort_unstable();
    relaxed.dedup();
    Ok(Solved { proj: sol, status: Status::Relaxed, relaxed, margins })
}

#[allow(clippy::type_complexity)]
fn relax(
    u0: [f64; 2],
    ordered: &[NRow],
    exact_end: usize,
    soft_classes: &[(u32, usize, usize)],
    n: usize,
    scale: f64,
    hair: f64,
) -> Option<(Proj, Vec<(u32, f64)>, Vec<usize>)> {
    let mut fixed: Vec<NRow> = Vec::with_capacity(ordered.len());
    fixed.extend_from_slice(&ordered[..exact_end]);
    let mut margins = Vec::new();
    let mut relaxed = Vec::new();
    for &(c, s, e) in soft_classes {
        let cls = &ordered[s..e];
        let t = least_margin(&fixed, cls, n, scale)?;
        if t > 0.0 {
            margins.push((c, t));
            relaxed.extend(cls.iter().map(|r| r.k));
            shifted(cls, t + hair, &mut fixed);
        } else {
            fixed.extend_from_slice(cls);
        }
    }
    let sol = project(u0, n, &fixed)?;
    Some((sol, margins, relaxed))
}

/// Hard rows bounding one coordinate hold bit-exactly (sequentially, caller order).
fn clip_to_hard_bounds(mut u: [f64; 2], n: usize, cons: &[Row]) -> [f64; 2] {
    for c in cons {
        if c.priority != 0 {
            continue;
        }
        let a = &c.a[..n];
        let mut nz = 0usize;
        let mut idx = 0usize;
        for (i, &ai) in a.iter().enumerate() {
            if ai != 0.0 {
                nz += 1;
                idx = i;
            }
        }
        if nz != 1 {
            continue;
        }
        let bound = -c.b / a[idx];
        if a[idx] > 0.0 && u[idx] < bound {
            u[idx] = bound;
        } else if a[idx] < 0.0 && u[idx] > bound {
            u[idx] = bound;
        }
    }
    u
}

fn finish(s: Solved, n: usize, cons: &[Row]) -> QpResult {
    let u = if s.status == Status::InfeasibleInputs { s.proj.u } else { clip_to_hard_bounds(s.proj.u, n, cons) };
    let m = cons.len();
    let mut slack = Vec::with_capacity(m);
    let mut active = Vec::new();
    for (k, c) in cons.iter().enumerate() {
        let (g, na, tol_of) = if n == 2 {
            let g = c.a[0] * u[0] + c.a[1] * u[1] + c.b;
            let na = (c.a[0] * c.a[0] + c.a[1] * c.a[1]).sqrt();
            (g, na, 2)
        } else {
            let g = c.a[0] * u[0] + c.b;
            let na = (c.a[0] * c.a[0]).sqrt();
            (g, na, 1)
        };
        slack.push(if -g > 0.0 { -g } else { 0.0 });
        if na > 0.0 {
            let bn = c.b / na;
            let tol = if tol_of == 2 { tol2(bn, u) } else { tol1(bn, u[0]) };
            if g.abs() / na <= tol {
                active.push(k);
            }
        }
    }
    let multipliers = if s.status == Status::Optimal {
        let mut mu = vec![0.0f64; m];
        for &(k, mv) in &s.proj.mu[..s.proj.nmu] {
            let c = &cons[k];
            let na = if n == 2 {
                (c.a[0] * c.a[0] + c.a[1] * c.a[1]).sqrt()
            } else {
                (c.a[0] * c.a[0]).sqrt()
            };
            mu[k] += mv / na;
        }
        mu
    } else {
        Vec::new()
    };
    let u = if n == 2 { u } else { [u[0], 0.0] };
    QpResult {
        u,
        n,
        status: s.status,
        active,
        slack,
        relaxed: s.relaxed,
        multipliers,
        margins: s.margins,
        candidates: s.proj.cand,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thrust_policy() {
        let rows = [
            Row::new1(1.0, 0.0, 0),
            Row::new1(-1.0, 36.0, 0),
            Row::new1(1.0, -20.0, 3),
            Row::new1(-1.0, 10.0, 2),
        ];
        let r = solve_projection(&[15.0], &rows, None).unwrap();
        assert_eq!(r.status, Status::Relaxed);
        assert_eq!(r.u(), &[10.0]);
        assert_eq!(r.relaxed, vec![2]);
        assert_eq!(r.margins.len(), 1);
        assert!((r.margins[0].1 - 10.0).abs() < 1e-12);
    }

    #[test]
    fn box_clip() {
        let rows = [
            Row::new2([1.0, 0.0], 20.0, 0),
            Row::new2([-1.0, 0.0], 20.0, 0),
            Row::new2([0.0, 1.0], 20.0, 0),
            Row::new2([0.0, -1.0], 20.0, 0),
        ];
        let r = solve_projection(&[30.0, -30.0], &rows, None).unwrap();
        assert_eq!(r.status, Status::Optimal);
        assert_eq!(r.u(), &[20.0, -20.0]);
    }

    #[test]
    fn infeasible_inputs() {
        let rows = [Row::new1(1.0, 0.0, 0), Row::new1(-1.0, -2.0, 0), Row::new1(1.0, -5.0, 2)];
        let r = solve_projection(&[3.0], &rows, Some(&[0.0])).unwrap();
        assert_eq!(r.status, Status::InfeasibleInputs);
        assert!((r.u[0] + 1.0).abs() < 1e-12);
    }
}
