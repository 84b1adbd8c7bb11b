//! The safety filter's step, `certify` (companion/law/safety_filter.py is the reference, tested equal to 1e-9):
//! thrust QP (eq:u1-qp-control) on the altitude barriers, then the torque QP (eq:u2-qp-control) on the lateral
//! barriers at F = F*, with the input sets of companion/law/actuation.py and the rate bridge of
//! companion/law/bridge.py.  Everything that depends only on the configuration (which barriers, their poles and
//! priorities, the mixer's inverse, the braking accelerations) is a `Plan`, built once per configuration version.

use crate::barriers::{barrier_constraint, BarrierError, Cfg, Constraint, Kind, Model, State};
use crate::qp::{solve_projection, QpError, QpResult, Row, Status};

pub const RESTORE_PRIORITY: u32 = 2;

#[derive(Clone)]
pub struct PlanBarrier {
    pub cfg: Cfg,
    pub poles: Vec<f64>,
    pub priority: u32,      // PRIORITY[kind]
    pub altitude: bool,
}

#[derive(Clone)]
pub enum Actuator {
    Ideal { torque_max: [f64; 3] },
    Rotors { inv: [[f64; 4]; 4], fmax: f64, yaw_sorted: [f64; 4] },
}

#[derive(Clone)]
pub struct Plan {
    pub barriers: Vec<PlanBarrier>, // altitude ones first, then lateral, each in BarrierSet.active order
    pub thrust_max: f64,
    pub actuator: Actuator,
    pub rate_gain: [f64; 3],
    pub model: Model,
    pub w_max: Option<f64>, // the roll/pitch rate the law keeps while a lateral barrier is active
    pub rate_pole: f64,
    pub tilt_priority: u32,
    pub a_xy: f64,
    pub a_z: f64,
    pub max_body_rate: f64,
    pub rate_loop_hz: f64,
}

/// The estimation margins of one step (safety_filter.estimation_margins), per barrier of the plan.
pub struct Margins {
    pub limits: Vec<Option<[f64; 2]>>, // k·σ per signal, per plan barrier (None: not tightened)
    pub dist: Option<[f64; 3]>,
    pub omega: Option<[f64; 3]>,
    pub walk: Option<f64>,
}

pub struct Report {
    pub h: f64,
    pub margin: f64,
    pub active: bool,
    pub relaxed: bool,
    pub chain: [f64; 4],
    pub delta: usize,
}

pub struct Outcome {
    pub safe: [f64; 4],    // F*, p, q, r
    pub nominal: [f64; 3], // F̂, τ̂x, τ̂y
    pub inputs: [f64; 3],  // F*, Mx, My
    pub thrust_status: Status,
    pub torque_status: Status,
    pub intervened: bool,
    pub reports: Vec<Report>,
    pub overshoot: Vec<(usize, f64)>, // (plan barrier index, predicted overshoot)
}

const INTERVENE_TOL: f64 = 1e-9;

/// safety_filter._turned: the attitude turned by the body rates for dt (R·exp([Ω]× dt), Rodrigues).
fn turned(st: &State, dt: f64) -> State {
    let [p, q, r] = st.omega;
    let th = (p * p + q * q + r * r).sqrt() * dt;
    if th < 1e-12 {
        return st.clone();
    }
    let (kx, ky, kz) = (p * dt / th, q * dt / th, r * dt / th);
    let (s, c) = (th.sin(), 1.0 - th.cos());
    let e = [
        [1.0 - c * (ky * ky + kz * kz), -s * kz + c * kx * ky, s * ky + c * kx * kz],
        [s * kz + c * kx * ky, 1.0 - c * (kx * kx + kz * kz), -s * kx + c * ky * kz],
        [-s * ky + c * kx * kz, s * kx + c * ky * kz, 1.0 - c * (kx * kx + ky * ky)],
    ];
    let rr = &st.r;
    let mut rn = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            rn[i][j] = rr[i][0] * e[0][j] + rr[i][1] * e[1][j] + rr[i][2] * e[2][j];
        }
    }
    let mut out = st.clone();
    out.r = rn;
    out
}

/// safety_filter.horizon_disturbance: k·σ_d widened by how far d may walk over the chain's horizon.
fn horizon_disturbance(dm: Option<[f64; 3]>, walk: Option<f64>, poles: &[f64]) -> Option<[f64; 3]> {
    let dm = dm?;
    let w = match walk {
        Some(w) if w != 0.0 => w,
        _ => return Some(dm),
    };
    let mut t = 0.0;
    for lam in poles {
        t += 1.0 / lam;
    }
    let w2 = w * w * t;
    Some([(dm[0] * dm[0] + w2).sqrt(), (dm[1] * dm[1] + w2).sqrt(), (dm[2] * dm[2] + w2).sqrt()])
}

/// safety_filter._tightened: limits pulled in by the estimation margin, never below half.
fn tightened(cfg: &Cfg, m: Option<[f64; 2]>) -> Cfg {
    let mut c = cfg.clone();
    if let Some(m) = m {
        for i in 0..c.n {
            let p = cfg.limit[i];
            c.limit[i] = f64::max(p - m[i], 0.5 * p);
        }
    }
    c
}

/// bridge.hold_gains: Kω·c, the gain that maps a rate request to its torque averaged over the hold.
pub fn hold_gains(gain: [f64; 3], hold: f64, loop_hz: f64) -> [f64; 3] {
    let n = hold * loop_hz;
    if n <= 1.0 {
        return gain;
    }
    let mut out = [0.0; 3];
    for i in 0..3 {
        let k = gain[i];
        let a = 1.0 - k / loop_hz;
        out[i] = if 0.0 < a && a < 1.0 { k * (1.0 - a.powf(n)) / (n * (1.0 - a)) } else { k };
    }
    out
}

pub(crate) fn gyroscopic(w: [f64; 3], i: [f64; 3]) -> [f64; 3] {
    let [p, q, r] = w;
    let [ix, iy, iz] = i;
    [(iz - iy) * q * r, (ix - iz) * p * r, (iy - ix) * p * q]
}

fn rates_to_torques(cmd: [f64; 3], w: [f64; 3], inertia: [f64; 3], gain: [f64; 3]) -> [f64; 3] {
    let g = gyroscopic(w, inertia);
    let mut out = [0.0; 3];
    for i in 0..3 {
        out[i] = inertia[i] * gain[i] * (cmd[i] - w[i]) + g[i];
    }
    out
}

fn torques_to_rates(tau: [f64; 3], w: [f64; 3], inertia: [f64; 3], gain: [f64; 3]) -> [f64; 3] {
    let g = gyroscopic(w, inertia);
    let mut out = [0.0; 3];
    for i in 0..3 {
        out[i] = w[i] + (tau[i] - g[i]) / (inertia[i] * gain[i]);
    }
    out
}

fn row2(a0: f64, a1: f64, b: f64, priority: u32) -> Row {
    Row { a: [a0, a1], n: 2, b, priority }
}

/// bridge.rate_limit_constraints: the rate requests that produce (τx, τy) stay within ±rate_max.
fn rate_limit_rows(w: [f64; 3], inertia: [f64; 3], gain: [f64; 3], rate_max: f64, rows: &mut Vec<Row>) {
    let g = gyroscopic(w, inertia);
    for i in 0..2 {
        let k = inertia[i] * gain[i];
        let lo = k * (-rate_max - w[i]) + g[i];
        let hi = k * (rate_max - w[i]) + g[i];
        let e = if i == 0 { (1.0, 0.0) } else { (0.0, 1.0) };
        rows.push(row2(e.0, e.1, -lo, 0));
        rows.push(row2(-e.0, -e.1, hi, 0));
    }
}

/// actuation.yaw_torque_range: [τz_min, τz_max] at total thrust F (fractional knapsack).
fn yaw_torque_range(sorted: &[f64; 4], fmax: f64, f: f64) -> (f64, f64) {
    let fill = |order: [usize; 4]| {
        let (mut left, mut tz) = (f, 0.0);
        for &i in order.iter() {
            let fi = f64::min(fmax, left);
            tz += sorted[i] * fi;
            left -= fi;
        }
        tz
    };
    (fill([0, 1, 2, 3]), fill([3, 2, 1, 0]))
}

/// actuation.torque_input_constraints: the hard input set in (τx, τy) at F*, and τz clipped to it.
fn torque_input_rows(plan: &Plan, f_star: f64, tau_z: f64, rows: &mut Vec<Row>) -> f64 {
    match &plan.actuator {
        Actuator::Ideal { torque_max } => {
            let [tx, ty, tz] = *torque_max;
            rows.push(row2(-1.0, 0.0, tx, 0));
            rows.push(row2(1.0, 0.0, tx, 0));
            rows.push(row2(0.0, -1.0, ty, 0));
            rows.push(row2(0.0, 1.0, ty, 0));
            f64::min(tz, f64::max(-tz, tau_z))
        }
        Actuator::Rotors { inv, fmax, yaw_sorted } => {
            let f = f64::min(4.0 * fmax, f64::max(0.0, f_star));
            let (lo, hi) = yaw_torque_range(yaw_sorted, *fmax, f);
            let tz = f64::min(hi, f64::max(lo, tau_z));
            for row in inv.iter() {
                let c0 = row[0] * f;
                rows.push(row2(row[1], row[2], c0, 0));
                rows.push(row2(-row[1], -row[2], fmax - c0, 0));
            }
            tz
        }
    }
}

/// actuation.delivered_yaw: τz scaled into the headroom roll, pitch and thrust leave.
fn delivered_yaw(plan: &Plan, f: f64, tx: f64, ty: f64, tz: f64) -> f64 {
    match &plan.actuator {
        Actuator::Ideal { torque_max } => f64::min(torque_max[2], f64::max(-torque_max[2], tz)),
        Actuator::Rotors { inv, fmax, .. } => {
            let mut alpha: f64 = 1.0;
            for row in inv.iter() {
                let base = row[0] * f + row[1] * tx + row[2] * ty;
                let y = row[3] * tz;
                if y > 0.0 && base + y > *fmax {
                    alpha = f64::min(alpha, (fmax - base) / y);
                } else if y < 0.0 && base + y < 0.0 {
                    alpha = f64::min(alpha, base / -y);
                }
            }
            f64::max(0.0, alpha) * tz
        }
    }
}

/// safety_filter.rate_constraint: h = ω_max² − p² − q², ḣ + λh ≥ 0, in the tilt barrier's class.
fn rate_row(st: &State, m: &Model, w_max: f64, pole: f64, hf: (f64, f64), priority: u32) -> Row {
    let [p, q, r] = st.omega;
    let [ix, iy, iz] = m.inertia;
    let (gx, gy) = ((iz - iy) * q * r, (ix - iz) * r * p);
    let a = (-2.0 * p / (ix * hf.0), -2.0 * q / (iy * hf.1));
    let b = 2.0 * p * gx / ix + 2.0 * q * gy / iy + pole * (w_max * w_max - p * p - q * q);
    row2(a.0, a.1, b, priority)
}

fn chain_min(c: &Constraint) -> f64 {
    let mut m = f64::INFINITY;
    for k in 0..c.delta {
        m = f64::min(m, c.chain[k]);
    }
    m
}

/// safety_filter.predicted_overshoot (see there): how far beyond its set a barrier's state goes at least.
fn predicted_overshoot(cfg: &Cfg, st: &State, a_brake: f64) -> f64 {
    if let Kind::Tilt = cfg.kind {
        let c = f64::max(-1.0, f64::min(1.0, st.r[2][2]));
        return f64::max(0.0, c.acos() - cfg.limit[0]);
    }
    let lateral = matches!(cfg.kind, Kind::LateralPosition | Kind::LateralVelocity);
    let mut w = [0.0; 2];
    let mut axes = [2usize; 2];
    for i in 0..cfg.n {
        let ax = if lateral { i } else { 2 };
        axes[i] = ax;
        let use_vel = matches!(cfg.kind, Kind::LateralVelocity | Kind::AltitudeVelocity)
            || (matches!(cfg.kind, Kind::AltitudeCombined) && i == 1);
        let s = if use_vel { st.vel[ax] } else { st.pos[ax] };
        w[i] = (s - cfg.center[i]) / cfg.limit[i];
    }
    let r = cfg.r as f64;
    let mut sum = 0.0;
    for i in 0..cfg.n {
        sum += w[i].abs().powf(r);
    }
    let rho = sum.powf(1.0 / r);
    let mut pmin = cfg.limit[0];
    for i in 1..cfg.n {
        pmin = f64::min(pmin, cfg.limit[i]);
    }
    let gap = (1.0 - rho) * pmin;
    if matches!(cfg.kind, Kind::LateralPosition | Kind::AltitudePosition) && a_brake > 0.0 {
        let mut grad = [0.0; 2];
        let mut n2 = 0.0;
        for i in 0..cfg.n {
            grad[i] = w[i].abs().powf(r - 1.0).copysign(w[i]) / cfg.limit[i];
            n2 += grad[i] * grad[i];
        }
        let n = n2.sqrt();
        if n > 0.0 {
            let mut v_out = 0.0;
            for i in 0..cfg.n {
                v_out += grad[i] * st.vel[axes[i]];
            }
            v_out /= n;
            if v_out > 0.0 {
                return f64::max(0.0, v_out * v_out / (2.0 * a_brake) - gap);
            }
        }
    }
    f64::max(0.0, -gap)
}

fn value(row: &Row, u: &[f64; 2]) -> f64 {
    let mut s = 0.0;
    for j in 0..row.n {
        s += row.a[j] * u[j];
    }
    s + row.b
}

/// Why a step could not be computed (the reference raises the same cases).
#[derive(Debug)]
pub enum StepError {
    Barrier(BarrierError),
    Qp(QpError),
}

impl From<BarrierError> for StepError {
    fn from(e: BarrierError) -> Self {
        StepError::Barrier(e)
    }
}

impl From<QpError> for StepError {
    fn from(e: QpError) -> Self {
        StepError::Qp(e)
    }
}

pub fn certify(plan: &Plan, st: &State, nominal: [f64; 4], margins: &Margins, hold: f64) -> Result<Outcome, StepError> {
    let m = &plan.model;
    let f_max = plan.thrust_max;
    let f_nom = f64::min(f64::max(nominal[0], 0.0), f_max);
    let nb = plan.barriers.len();
    let n_alt = plan.barriers.iter().filter(|b| b.altitude).count();

    // 1. Thrust QP (eq:u1-qp-control); the vertical thrust F·R33 at the hold's middle.
    let s_alt = if hold > 0.0 && n_alt > 0 { turned(st, 0.5 * hold) } else { st.clone() };
    let mut cons: Vec<Constraint> = Vec::with_capacity(nb);
    let mut rows_f: Vec<Row> = Vec::with_capacity(2 + n_alt);
    rows_f.push(Row { a: [1.0, 0.0], n: 1, b: 0.0, priority: 0 });
    rows_f.push(Row { a: [-1.0, 0.0], n: 1, b: f_max, priority: 0 });
    for (i, b) in plan.barriers.iter().enumerate().take(n_alt) {
        let cfg = tightened(&b.cfg, margins.limits[i]);
        let c = barrier_constraint(&cfg, &b.poles, &s_alt, m, None,
                                   horizon_disturbance(margins.dist, margins.walk, &b.poles), None)?;
        rows_f.push(Row { a: [c.a[0], 0.0], n: 1, b: c.b, priority: b.priority });
        cons.push(c);
    }
    let res_f = solve_projection(&[f_nom], &rows_f, None)?;
    let f_star = res_f.u[0];
    let n_in_f = rows_f.len() - n_alt;

    // 2. Torque QP (eq:u2-qp-control) with F = F*.
    let gain = hold_gains(plan.rate_gain, hold, plan.rate_loop_hz);
    let tau_nom = rates_to_torques([nominal[1], nominal[2], nominal[3]], st.omega, m.inertia, gain);
    let n_lat = nb - n_alt;
    let s_lat = if hold > 0.0 && n_lat > 0 { turned(st, 0.5 * hold) } else { st.clone() };
    for (i, b) in plan.barriers.iter().enumerate().skip(n_alt) {
        let cfg = tightened(&b.cfg, margins.limits[i]);
        let c = barrier_constraint(&cfg, &b.poles, &s_lat, m, Some(f_star),
                                   horizon_disturbance(margins.dist, margins.walk, &b.poles), margins.omega)?;
        cons.push(c);
    }
    let mut rows_m: Vec<Row> = Vec::with_capacity(16 + n_lat);
    let tau_z = torque_input_rows(plan, f_star, tau_nom[2], &mut rows_m);
    let (mut cx, mut cy) = (1.0, 1.0);
    if gain != plan.rate_gain {
        // The actuators bound the torque at the hold's start, τ0 = M / c, not its average M.
        cx = gain[0] / plan.rate_gain[0];
        cy = gain[1] / plan.rate_gain[1];
        for r in rows_m.iter_mut() {
            r.a = [r.a[0] / cx, r.a[1] / cy];
        }
    }
    rate_limit_rows(st.omega, m.inertia, gain, plan.max_body_rate, &mut rows_m);
    let n_in_m = rows_m.len();
    // safety_filter._priority: while any lateral position/velocity barrier is outside its invariant set,
    // those outside are restored first and those inside give way.
    let mut any_outside = false;
    for (j, b) in plan.barriers.iter().enumerate().skip(n_alt) {
        if !matches!(b.cfg.kind, Kind::Tilt) && chain_min(&cons[j]) < 0.0 {
            any_outside = true;
        }
    }
    for (j, b) in plan.barriers.iter().enumerate().skip(n_alt) {
        let c = &cons[j];
        let pr = if matches!(b.cfg.kind, Kind::Tilt) || !any_outside {
            b.priority
        } else if chain_min(c) < 0.0 {
            RESTORE_PRIORITY
        } else {
            RESTORE_PRIORITY + 1
        };
        rows_m.push(row2(c.a[0], c.a[1], c.b, pr));
    }
    if n_lat > 0 {
        if let Some(w_max) = plan.w_max {
            rows_m.push(rate_row(st, m, w_max, plan.rate_pole, (cx, cy), plan.tilt_priority));
        }
    }
    let res_m = solve_projection(&[tau_nom[0], tau_nom[1]], &rows_m, None)?;
    let mu = res_m.u;

    let tz = delivered_yaw(plan, f_star, mu[0] / cx, mu[1] / cy, tau_z);
    let rates = torques_to_rates([mu[0], mu[1], tz], st.omega, m.inertia, gain);
    let r_safe = if tz == tau_nom[2] { nominal[3] } else { rates[2] };
    let safe = [f_star, rates[0], rates[1], r_safe];

    let mut reports = Vec::with_capacity(nb);
    for (j, c) in cons.iter().enumerate() {
        let (res, k, u): (&QpResult, usize, [f64; 2]) = if j < n_alt {
            (&res_f, n_in_f + j, [res_f.u[0], 0.0])
        } else {
            (&res_m, n_in_m + (j - n_alt), res_m.u)
        };
        let row = Row { a: c.a, n: if j < n_alt { 1 } else { 2 }, b: c.b, priority: 0 };
        reports.push(Report {
            h: c.h,
            margin: value(&row, &u),
            active: res.active.contains(&k),
            relaxed: res.relaxed.contains(&k),
            chain: c.chain,
            delta: c.delta,
        });
    }
    let intervened = (f_star - f_nom).abs() > INTERVENE_TOL
        || (mu[0] - tau_nom[0]).abs() > INTERVENE_TOL
        || (mu[1] - tau_nom[1]).abs() > INTERVENE_TOL;
    let mut overshoot = Vec::new();
    if !matches!(res_f.status, Status::Optimal) || !matches!(res_m.status, Status::Optimal) {
        for (j, rep) in reports.iter().enumerate() {
            if rep.relaxed {
                let b = &plan.barriers[j];
                let a = if b.altitude { plan.a_z } else { plan.a_xy };
                overshoot.push((j, predicted_overshoot(&b.cfg, st, a)));
            }
        }
    }
    Ok(Outcome {
        safe,
        nominal: [f_nom, tau_nom[0], tau_nom[1]],
        inputs: [f_star, mu[0], mu[1]],
        thrust_status: res_f.status,
        torque_status: res_m.status,
        intervened,
        reports,
        overshoot,
    })
}
