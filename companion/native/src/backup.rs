//! companion/law/backup.py compiled: the brake, the rollout and the robust backup check (issue 12).  The arithmetic
//! is the reference's, in its order (libm's sqrt, sin, cos, tan and pow on both sides), so the two agree to the
//! last bits and make the same decisions (tests/test_backup.py).

use crate::barriers::{Cfg, Kind};
use crate::filter::gyroscopic;

pub const HORIZON: f64 = 2.5;
pub const STEP: f64 = 0.01;
pub const SETTLED_V: f64 = 0.03;
pub const THRUST_BAND: (f64, f64) = (0.3, 0.85);

/// backup.py's `BackupParams` (tilt already scaled by TILT_SHARE).
pub struct Params {
    pub mass: f64,
    pub gravity: f64,
    pub inertia: [f64; 3],
    pub rate_gain: [f64; 3],
    pub attitude_gain: f64,
    pub thrust_max: f64,
    pub tilt: f64,
    pub act: Act,
    pub brake_gain: f64,
    pub brake_gain_z: f64,
    pub margin: f64,
    pub k_dist: f64,
}

pub enum Act {
    Box([f64; 3]),
    Rotors { mixer: [[f64; 4]; 4], inverse: [[f64; 4]; 4], fmax: f64 },
}

type M3 = [[f64; 3]; 3];

pub fn brake_rates(r: &M3, vel: [f64; 3], dist: [f64; 3], bp: &Params) -> [f64; 4] {
    let g = bp.gravity;
    let share = if matches!(bp.act, Act::Box(_)) { 1.0 } else { THRUST_BAND.1 };
    let (f_lo, f_hi) = (THRUST_BAND.0 * g, share * bp.thrust_max / bp.mass);
    let k_b = bp.brake_gain;
    let (mut ax, mut ay) = (-k_b * vel[0] - dist[0], -k_b * vel[1] - dist[1]);
    let az = -bp.brake_gain_z * vel[2];
    let ct = bp.tilt.cos();
    let tz = -((g + dist[2] - az).max(f_lo * ct).min(f_hi * ct));
    let h = (ax * ax + ay * ay).sqrt();
    let h_max = -tz * bp.tilt.tan();
    if h > h_max {
        ax = ax * h_max / h;
        ay = ay * h_max / h;
    }
    let n = (ax * ax + ay * ay + tz * tz).sqrt();
    let zd = [-ax / n, -ay / n, -tz / n];
    let zb = [r[0][2], r[1][2], r[2][2]];
    let mut f = bp.mass * n * (zb[0] * zd[0] + zb[1] * zd[1] + zb[2] * zd[2]).max(0.0);
    f = f.max(bp.mass * f_lo).min(bp.mass * f_hi);
    let cx = zb[1] * zd[2] - zb[2] * zd[1];
    let cy = zb[2] * zd[0] - zb[0] * zd[2];
    let cz = zb[0] * zd[1] - zb[1] * zd[0];
    let k = bp.attitude_gain;
    let p = k * (r[0][0] * cx + r[1][0] * cy + r[2][0] * cz);
    let q = k * (r[0][1] * cx + r[1][1] * cy + r[2][1] * cz);
    [f, p, q, 0.0]
}

// Python's min(max(x, lo), hi): max(x, lo) is x unless lo > x; min(., hi) likewise.
fn clip(x: f64, lo: f64, hi: f64) -> f64 {
    let y = if lo > x { lo } else { x };
    if hi < y { hi } else { y }
}

fn saturate(f: f64, tau: [f64; 3], bp: &Params) -> (f64, [f64; 3]) {
    match &bp.act {
        Act::Box(t) => (clip(f, 0.0, bp.thrust_max),
                        [clip(tau[0], -t[0], t[0]), clip(tau[1], -t[1], t[1]), clip(tau[2], -t[2], t[2])]),
        Act::Rotors { mixer, inverse, fmax } => {
            let u = [f, tau[0], tau[1], tau[2]];
            let mut fs = [0.0; 4];
            for (k, r) in inverse.iter().enumerate() {
                fs[k] = clip(r[0] * u[0] + r[1] * u[1] + r[2] * u[2] + r[3] * u[3], 0.0, *fmax);
            }
            let mut w = [0.0; 4];
            for (i, a) in mixer.iter().enumerate() {
                w[i] = a[0] * fs[0] + a[1] * fs[1] + a[2] * fs[2] + a[3] * fs[3];
            }
            (w[0], [w[1], w[2], w[3]])
        }
    }
}

struct Sim {
    pos: [f64; 3],
    vel: [f64; 3],
    r: M3,
    om: [f64; 3],
}

fn step(s: &mut Sim, f: f64, rates: [f64; 3], dist: [f64; 3], bp: &Params, dt: f64) {
    let i = bp.inertia;
    let kw = bp.rate_gain;
    let om = s.om;
    let gy = gyroscopic(om, i);
    let tau = [i[0] * kw[0] * (rates[0] - om[0]) + gy[0], i[1] * kw[1] * (rates[1] - om[1]) + gy[1],
               i[2] * kw[2] * (rates[2] - om[2]) + gy[2]];
    let (f, tau) = saturate(f, tau, bp);
    let om = [om[0] + dt * (tau[0] - gy[0]) / i[0], om[1] + dt * (tau[1] - gy[1]) / i[1],
              om[2] + dt * (tau[2] - gy[2]) / i[2]];
    s.om = om;
    let [p, q, r] = om;
    let th = (p * p + q * q + r * r).sqrt() * dt;
    if th > 1e-12 {
        let (kx, ky, kz) = (p * dt / th, q * dt / th, r * dt / th);
        let (sn, c) = (th.sin(), 1.0 - th.cos());
        let e = [[1.0 - c * (ky * ky + kz * kz), -sn * kz + c * kx * ky, sn * ky + c * kx * kz],
                 [sn * kz + c * kx * ky, 1.0 - c * (kx * kx + kz * kz), -sn * kx + c * ky * kz],
                 [-sn * ky + c * kx * kz, sn * kx + c * ky * kz, 1.0 - c * (kx * kx + ky * ky)]];
        let old = s.r;
        for (row, ri) in s.r.iter_mut().zip(old.iter()) {
            for (j, v) in row.iter_mut().enumerate() {
                *v = ri[0] * e[0][j] + ri[1] * e[1][j] + ri[2] * e[2][j];
            }
        }
    }
    let fm = f / bp.mass;
    let rr = &s.r;
    let acc = [dist[0] - fm * rr[0][2], dist[1] - fm * rr[1][2], bp.gravity + dist[2] - fm * rr[2][2]];
    let v = s.vel;
    let nv = [v[0] + dt * acc[0], v[1] + dt * acc[1], v[2] + dt * acc[2]];
    for k in 0..3 {
        s.pos[k] += 0.5 * dt * (v[k] + nv[k]);
    }
    s.vel = nv;
}

fn term(s: f64, c: f64, p: f64, r: u32) -> f64 {
    ((s - c) / p).powf(r as f64)
}

/// h of each barrier (backup.py `_values`), written into `out`.
fn values(cfgs: &[Cfg], pos: &[f64; 3], vel: &[f64; 3], r: &M3, out: &mut [f64]) {
    for (o, c) in out.iter_mut().zip(cfgs) {
        let (a, b, two) = match c.kind {
            Kind::Tilt => {
                *o = r[2][2] - c.limit[0].cos();
                continue;
            }
            Kind::AltitudePosition => (pos[2], 0.0, false),
            Kind::AltitudeVelocity => (vel[2], 0.0, false),
            Kind::AltitudeCombined => (pos[2], vel[2], true),
            Kind::LateralPosition => (pos[0], pos[1], true),
            Kind::LateralVelocity => (vel[0], vel[1], true),
        };
        let mut sum = term(a, c.center[0], c.limit[0], c.r);
        if two {
            sum += term(b, c.center[1], c.limit[1], c.r);
        }
        *o = 1.0 - sum;
    }
}

/// backup.py `rollout`: the least h of each barrier, into `low`.
#[allow(clippy::too_many_arguments)]
pub fn rollout(pos: [f64; 3], vel: [f64; 3], r: M3, om: [f64; 3], first: [f64; 4], hold: f64, cfgs: &[Cfg],
               bp: &Params, dist: [f64; 3], low: &mut [f64]) {
    let mut s = Sim { pos, vel, r, om };
    let mut h = vec![0.0; cfgs.len()];
    values(cfgs, &s.pos, &s.vel, &s.r, low);
    let n_first = if hold > 0.0 { ((hold / STEP + 0.5).floor() as i64).max(1) } else { 0 };
    let h_first = if n_first > 0 { hold / n_first as f64 } else { 0.0 };
    let mut fold = |s: &Sim, low: &mut [f64]| {
        values(cfgs, &s.pos, &s.vel, &s.r, &mut h);
        for (l, v) in low.iter_mut().zip(&h) {
            if *v < *l {
                *l = *v;
            }
        }
    };
    for _ in 0..n_first {
        step(&mut s, first[0], [first[1], first[2], first[3]], dist, bp, h_first);
        fold(&s, low);
    }
    let n = (HORIZON / STEP + 0.5).floor() as i64;
    for _ in 0..n {
        let b = brake_rates(&s.r, s.vel, dist, bp);
        step(&mut s, b[0], [b[1], b[2], b[3]], dist, bp, STEP);
        fold(&s, low);
        let (v, w) = (s.vel, s.om);
        if v[0].abs() < SETTLED_V && v[1].abs() < SETTLED_V && v[2].abs() < SETTLED_V && w[0].abs() < SETTLED_V
            && w[1].abs() < SETTLED_V {
            break;
        }
    }
}

/// backup.py `disturbances`.
pub fn disturbances(cfgs: &[Cfg], pos: &[f64; 3], vel: &[f64; 3], d: [f64; 3], sd: [f64; 3], k: f64)
                    -> Vec<[f64; 3]> {
    let mut out = vec![d];
    for c in cfgs {
        match c.kind {
            Kind::LateralPosition | Kind::LateralVelocity => {
                let s = if c.kind == Kind::LateralPosition { pos } else { vel };
                let ux = (s[0] - c.center[0]) / (c.limit[0] * c.limit[0]);
                let uy = (s[1] - c.center[1]) / (c.limit[1] * c.limit[1]);
                let m = (ux * ux + uy * uy).sqrt();
                if m > 1e-9 {
                    out.push([d[0] + k * sd[0] * ux / m, d[1] + k * sd[1] * uy / m, d[2]]);
                }
            }
            Kind::Tilt => {}
            _ => {
                let s = if matches!(c.kind, Kind::AltitudePosition | Kind::AltitudeCombined) { pos[2] } else { vel[2] };
                let dz = if s >= c.center[0] { k * sd[2] } else { -(k * sd[2]) };
                out.push([d[0], d[1], d[2] + dz]);
            }
        }
    }
    out
}

/// backup.py `floor`.
pub fn floor(h0: f64, margin: f64) -> f64 {
    if h0 >= margin { margin } else if h0 >= 0.0 { 0.0 } else { h0 }
}

/// backup.py `_score`.
#[allow(clippy::too_many_arguments)]
fn score(pos: [f64; 3], vel: [f64; 3], r: M3, om: [f64; 3], first: [f64; 4], hold: f64, cfgs: &[Cfg], bp: &Params,
         ds: &[[f64; 3]], floors: &[f64], stop_below: f64, low: &mut [f64]) -> f64 {
    let mut worst = f64::INFINITY;
    for d in ds {
        rollout(pos, vel, r, om, first, hold, cfgs, bp, *d, low);
        for (lo, f) in low.iter().zip(floors) {
            if lo - f < worst {
                worst = lo - f;
            }
        }
        if worst < stop_below {
            break;
        }
    }
    worst
}

/// backup.py `backup_check`: (command, braked).
#[allow(clippy::too_many_arguments)]
pub fn backup_check(pos: [f64; 3], vel: [f64; 3], r: M3, om: [f64; 3], dist: [f64; 3], dist_std: [f64; 3],
                    cmd: [f64; 4], hold: f64, cfgs: &[Cfg], bp: &Params) -> ([f64; 4], bool) {
    let mut floors = vec![0.0; cfgs.len()];
    values(cfgs, &pos, &vel, &r, &mut floors);
    for f in floors.iter_mut() {
        *f = floor(*f, bp.margin);
    }
    let ds = disturbances(cfgs, &pos, &vel, dist, dist_std, bp.k_dist);
    let mut low = vec![0.0; cfgs.len()];
    if score(pos, vel, r, om, cmd, hold, cfgs, bp, &ds, &floors, 0.0, &mut low) >= 0.0 {
        return (cmd, false);
    }
    let brake = brake_rates(&r, vel, dist, bp);
    let s_brake = score(pos, vel, r, om, brake, hold, cfgs, bp, &ds, &floors, f64::NEG_INFINITY, &mut low);
    let s_cmd = score(pos, vel, r, om, cmd, hold, cfgs, bp, &ds, &floors, f64::NEG_INFINITY, &mut low);
    if s_brake >= s_cmd { (brake, true) } else { (cmd, false) }
}
