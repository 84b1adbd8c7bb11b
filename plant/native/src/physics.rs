//! The plant's physics hot path (issue 14), a port of the per-physics-step work of `plant/vehicle.py`
//! `Vehicle.step`: the autopilot's demand (`plant/autopilot.py` `Autopilot.demand`, for the laws ported
//! here), actuator saturation (`plant/actuators.py`), one RK4 step with the inputs held
//! (`plant/dynamics.py` `rk4_step`) and the ground plane (`dynamics.ground_contact`).
//!
//! Pure Rust, no crates: it is meant to be copied into a crate of its own.  The Python modules are the
//! reference, and the arithmetic here is theirs operation for operation (the same association, the
//! same order, no fused multiply-add, Python's `min`/`max`/`clamp` semantics for ties, signed zeros and
//! NaN), so a flight stepped here is bit-for-bit the flight stepped in Python (`diff_test.py`).
//!
//! What is *not* here, on purpose: the wind (its gust is drawn from Python's `random.Random` once per
//! telemetry tick and held over the tick, so the caller passes the held force in), the sensors (per
//! tick), and the autopilot's bookkeeping (`update`, `_refresh`: per tick, between calls).  The laws
//! with per-step state of their own beyond the hold yaw (brake, land, levelclimb, poshold, and
//! ArduCopter's boost/climb thrust) stay in Python.

/// `dynamics.State`: (x, y, z, vx, vy, vz, qw, qx, qy, qz, p, q, r), NED / FRD, quaternion body-to-world.
pub type State = [f64; 13];
pub type Vec3 = [f64; 3];
pub type Quat = [f64; 4];

/// `actuators.clamp`: `lo if v < lo else hi if v > hi else v` (NaN passes through).
#[inline(always)]
pub fn clamp(v: f64, lo: f64, hi: f64) -> f64 {
    if v < lo {
        lo
    } else if v > hi {
        hi
    } else {
        v
    }
}

/// Python's two-argument `min(a, b)`: `b` only if `b < a` (so ties, -0.0/0.0 and NaN keep `a`).
#[inline(always)]
fn py_min(a: f64, b: f64) -> f64 {
    if b < a {
        b
    } else {
        a
    }
}

/// Python's two-argument `max(a, b)`: `b` only if `b > a`.
#[inline(always)]
fn py_max(a: f64, b: f64) -> f64 {
    if b > a {
        b
    } else {
        a
    }
}

/// Python's `max(d0, d1, d2, d3)`: the first of the largest (an item replaces the running one only if greater).
#[inline(always)]
fn py_max4(d: [f64; 4]) -> f64 {
    py_max(py_max(py_max(d[0], d[1]), d[2]), d[3])
}

/// Python's `min(d0, d1, d2, d3)`.
#[inline(always)]
fn py_min4(d: [f64; 4]) -> f64 {
    py_min(py_min(py_min(d[0], d[1]), d[2]), d[3])
}

// ------------------------------------------------------------------------------------------------
// Actuators (plant/actuators.py)
// ------------------------------------------------------------------------------------------------

/// `actuators.IdealModel` or `actuators.RotorModel`, with the numbers the Python object holds.
#[derive(Clone, Debug)]
pub enum Actuator {
    /// Independent box: F in [0, thrust_max], |tau_i| <= torque_max_i.
    Ideal { thrust_max: f64, torque_max: Vec3 },
    /// X quad through the mixer `a` ([F, tau] = a * f); `inv` is `RotorModel._inv` (row i = rotor i's
    /// (thrust, roll, pitch, yaw) shares), taken from Python rather than recomputed so that it is the
    /// same double whatever `sum()` rounding the interpreter uses; `fmax` the per-rotor thrust limit.
    Rotors { a: [[f64; 4]; 4], inv: [[f64; 4]; 4], fmax: f64 },
}

impl Actuator {
    /// What the frame produces for the demand (F, tau): `IdealModel.apply` / `RotorModel.apply`.
    #[inline]
    pub fn apply(&self, f: f64, tau: Vec3) -> (f64, Vec3) {
        match self {
            Actuator::Ideal { thrust_max, torque_max } => (
                clamp(f, 0.0, *thrust_max),
                [
                    clamp(tau[0], -torque_max[0], torque_max[0]),
                    clamp(tau[1], -torque_max[1], torque_max[1]),
                    clamp(tau[2], -torque_max[2], torque_max[2]),
                ],
            ),
            Actuator::Rotors { a, inv, fmax } => {
                let r = rotor_thrusts(inv, *fmax, f, tau);
                let row = |j: usize| a[j][0] * r[0] + a[j][1] * r[1] + a[j][2] * r[2] + a[j][3] * r[3];
                (row(0), [row(1), row(2), row(3)])
            }
        }
    }
}

/// `RotorModel.rotor_thrusts`: per-rotor thrusts for (F, tau), saturated with the priority
/// roll/pitch first, then the collective, then yaw.
#[inline]
pub fn rotor_thrusts(inv: &[[f64; 4]; 4], fmax: f64, f: f64, tau: Vec3) -> [f64; 4] {
    let [c0, r0, p0, y0] = inv[0];
    let [_, r1, p1, y1] = inv[1];
    let [_, r2, p2, y2] = inv[2];
    let [_, r3, p3, y3] = inv[3];
    let [tx, ty, tz] = tau;
    // 1. roll/pitch differential, scaled down together if it spans more than [0, fmax].
    let mut d = [r0 * tx + p0 * ty, r1 * tx + p1 * ty, r2 * tx + p2 * ty, r3 * tx + p3 * ty];
    let mut hi = py_max4(d);
    let mut lo = py_min4(d);
    if hi - lo > fmax {
        let k = fmax / (hi - lo);
        d = [d[0] * k, d[1] * k, d[2] * k, d[3] * k];
        hi *= k;
        lo *= k;
    }
    // 2. collective per rotor as near F/4 as the spread allows.
    let c = clamp(f * c0, -lo, fmax - hi);
    // 3. yaw: the largest alpha in [0, 1] that keeps every rotor in range.
    let y = [y0, y1, y2, y3];
    let mut alpha = 1.0_f64;
    for i in 0..4 {
        let base = c + d[i];
        let yi = y[i] * tz;
        if yi > 0.0 && base + yi > fmax {
            alpha = py_min(alpha, (fmax - base) / yi);
        } else if yi < 0.0 && base + yi < 0.0 {
            alpha = py_min(alpha, base / -yi);
        }
    }
    let a = py_max(0.0, alpha) * tz;
    [
        clamp(c + d[0] + a * y0, 0.0, fmax),
        clamp(c + d[1] + a * y1, 0.0, fmax),
        clamp(c + d[2] + a * y2, 0.0, fmax),
        clamp(c + d[3] + a * y3, 0.0, fmax),
    ]
}

// ------------------------------------------------------------------------------------------------
// Rigid body (plant/dynamics.py)
// ------------------------------------------------------------------------------------------------

/// `Body.constants()`: (1/m, g, 1/Ix, 1/Iy, 1/Iz, (Iz-Iy)/Ix, (Ix-Iz)/Iy, (Iy-Ix)/Iz), taken from Python.
pub type BodyConstants = [f64; 8];

/// `dynamics._attitude_rates`: (q-dot, Omega-dot) of the rotational subsystem.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn attitude_rates(qw: f64, qx: f64, qy: f64, qz: f64, p: f64, q: f64, r: f64, ax: f64, ay: f64, az: f64,
                  c1: f64, c2: f64, c3: f64) -> [f64; 7] {
    [
        -0.5 * (qx * p + qy * q + qz * r),
        0.5 * (qw * p + qy * r - qz * q),
        0.5 * (qw * q + qz * p - qx * r),
        0.5 * (qw * r + qx * q - qy * p),
        ax - c1 * q * r,
        ay - c2 * r * p,
        az - c3 * p * q,
    ]
}

/// The translational acceleration of one stage, from its quaternion: g e3 + f_ext/m - (F/m) R e3.
#[inline(always)]
fn lin_accel(ex: f64, ey: f64, ez: f64, fm: f64, w: f64, x: f64, y: f64, z: f64) -> Vec3 {
    [
        ex - fm * 2.0 * (x * z + w * y),
        ey - fm * 2.0 * (y * z - w * x),
        ez - fm * (1.0 - 2.0 * (x * x + y * y)),
    ]
}

/// `dynamics.rk4_step`: one RK4 step of length h with (F, tau, fext) held, quaternion renormalised.
/// `None` where Python raises ZeroDivisionError (the quaternion's norm is exactly 0).
#[inline]
pub fn rk4_step(s: &State, h: f64, f: f64, tau: Vec3, fext: Vec3, k: &BodyConstants) -> Option<State> {
    let [x, y, z, vx, vy, vz, qw, qx, qy, qz, p, q, r] = *s;
    let [im, g, iix, iiy, iiz, c1, c2, c3] = *k;
    let fm = f * im;
    let (ax, ay, az) = (tau[0] * iix, tau[1] * iiy, tau[2] * iiz);
    let (ex, ey, ez) = (fext[0] * im, fext[1] * im, fext[2] * im + g);
    let h2 = 0.5 * h;
    let a1 = attitude_rates(qw, qx, qy, qz, p, q, r, ax, ay, az, c1, c2, c3);
    let u1 = lin_accel(ex, ey, ez, fm, qw, qx, qy, qz);
    let (w2, x2, y2, z2) = (qw + h2 * a1[0], qx + h2 * a1[1], qy + h2 * a1[2], qz + h2 * a1[3]);
    let (p2, q2, r2) = (p + h2 * a1[4], q + h2 * a1[5], r + h2 * a1[6]);
    let a2 = attitude_rates(w2, x2, y2, z2, p2, q2, r2, ax, ay, az, c1, c2, c3);
    let u2 = lin_accel(ex, ey, ez, fm, w2, x2, y2, z2);
    let (w3, x3, y3, z3) = (qw + h2 * a2[0], qx + h2 * a2[1], qy + h2 * a2[2], qz + h2 * a2[3]);
    let (p3, q3, r3) = (p + h2 * a2[4], q + h2 * a2[5], r + h2 * a2[6]);
    let a3 = attitude_rates(w3, x3, y3, z3, p3, q3, r3, ax, ay, az, c1, c2, c3);
    let u3 = lin_accel(ex, ey, ez, fm, w3, x3, y3, z3);
    let (w4, x4, y4, z4) = (qw + h * a3[0], qx + h * a3[1], qy + h * a3[2], qz + h * a3[3]);
    let (p4, q4, r4) = (p + h * a3[4], q + h * a3[5], r + h * a3[6]);
    let a4 = attitude_rates(w4, x4, y4, z4, p4, q4, r4, ax, ay, az, c1, c2, c3);
    let u4 = lin_accel(ex, ey, ez, fm, w4, x4, y4, z4);
    let h6 = h / 6.0;
    let hh6 = h * h6;
    let nw = qw + h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0]);
    let nx = qx + h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1]);
    let ny = qy + h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2]);
    let nz = qz + h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3]);
    let norm = (nw * nw + nx * nx + ny * ny + nz * nz).sqrt();
    if norm == 0.0 {
        return None; // Python: 1.0 / 0.0 -> ZeroDivisionError
    }
    let inv = 1.0 / norm;
    Some([
        x + h * vx + hh6 * (u1[0] + u2[0] + u3[0]),
        y + h * vy + hh6 * (u1[1] + u2[1] + u3[1]),
        z + h * vz + hh6 * (u1[2] + u2[2] + u3[2]),
        vx + h6 * (u1[0] + 2.0 * (u2[0] + u3[0]) + u4[0]),
        vy + h6 * (u1[1] + 2.0 * (u2[1] + u3[1]) + u4[1]),
        vz + h6 * (u1[2] + 2.0 * (u2[2] + u3[2]) + u4[2]),
        nw * inv,
        nx * inv,
        ny * inv,
        nz * inv,
        p + h6 * (a1[4] + 2.0 * (a2[4] + a3[4]) + a4[4]),
        q + h6 * (a1[5] + 2.0 * (a2[5] + a3[5]) + a4[5]),
        r + h6 * (a1[6] + 2.0 * (a2[6] + a3[6]) + a4[6]),
    ])
}

/// `autopilot.yaw_of` (and the yaw in `dynamics.ground_contact`): ZYX yaw of a quaternion.
#[inline]
pub fn yaw_of(w: f64, x: f64, y: f64, z: f64) -> f64 {
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// `dynamics.ground_contact`: at or below z = 0 and not climbing, rest on the ground, level, yaw kept.
#[inline]
pub fn ground_contact(s: &State) -> State {
    if s[2] < 0.0 || (s[2] == 0.0 && s[5] < 0.0) {
        return *s;
    }
    let yaw = yaw_of(s[6], s[7], s[8], s[9]);
    [s[0], s[1], 0.0, 0.0, 0.0, 0.0, (yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin(), 0.0, 0.0, 0.0]
}

// ------------------------------------------------------------------------------------------------
// Autopilot control at physics rate (plant/autopilot.py)
// ------------------------------------------------------------------------------------------------

/// `mavlink_msgs.attitude.quat_multiply`: Hamilton product a (x) b.
#[inline(always)]
pub fn quat_multiply(a: Quat, b: Quat) -> Quat {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

/// `autopilot.attitude_error_rates`: gain x (rotation vector of q* (x) q_target), the short way round.
#[inline(always)]
pub fn attitude_error_rates(q: Quat, q_target: Quat, gain: f64) -> Vec3 {
    let e = quat_multiply([q[0], -q[1], -q[2], -q[3]], q_target);
    let k = if e[0] >= 0.0 { 2.0 * gain } else { -2.0 * gain };
    [k * e[1], k * e[2], k * e[3]]
}

/// `autopilot.level_quat`: level attitude at yaw.
#[inline]
pub fn level_quat(yaw: f64) -> Quat {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

/// `autopilot.rate_loop`: tau = I K (Omega_cmd - Omega) + Omega x I Omega.
#[inline(always)]
pub fn rate_loop(cmd: Vec3, rates: Vec3, inertia: Vec3, gain: Vec3) -> Vec3 {
    let [p, q, r] = rates;
    let [ix, iy, iz] = inertia;
    [
        ix * gain[0] * (cmd[0] - p) + (iz - iy) * q * r,
        iy * gain[1] * (cmd[1] - q) + (ix - iz) * r * p,
        iz * gain[2] * (cmd[2] - r) + (iy - ix) * p * q,
    ]
}

/// The autopilot's control law for a run of steps (`Autopilot._law`, with what `_refresh` chose for it).
/// Every law here demands the same thing from the same state each step, except that `Hold` captures
/// its yaw at its first step when none is held (as `Autopilot.demand` sets `hold_yaw`).
#[derive(Clone, Copy, Debug)]
pub enum Law {
    /// "off" (disarmed): F = 0, tau = 0.
    Off,
    /// "rates" with a fixed thrust (PX4; ArduCopter "newtons"): the rate loop on the held rates.
    Rates { thrust: f64, rates_cmd: Vec3 },
    /// "attitude" with a fixed thrust: the attitude P loop toward `q_target` plus the feed-forward rates.
    Attitude { thrust: f64, q_target: Quat, rates_ff: Vec3 },
    /// "hold": the level hover hold at `hold_yaw` (None: captured from the state at the first step).
    Hold { hold_yaw: Option<f64> },
}

/// The constants of one vehicle: its step, body, actuator and autopilot gains.
#[derive(Clone, Debug)]
pub struct Plant {
    /// Physics step (s): `Vehicle.h` (= 1 / physics_hz).
    pub h: f64,
    /// `Vehicle._k` = `Body.constants()`.
    pub k: BodyConstants,
    pub actuator: Actuator,
    /// The autopilot's `inertia`, `rate_gain`, `attitude_gain`, `mass`, `gravity` (from the profile).
    pub inertia: Vec3,
    pub rate_gain: Vec3,
    pub attitude_gain: f64,
    pub mass: f64,
    pub gravity: f64,
    /// `autopilot.HOLD_VZ_GAIN`, `autopilot.HOLD_MIN_R33`.
    pub hold_vz_gain: f64,
    pub hold_min_r33: f64,
}

/// Where a run of steps ended.
#[derive(Clone, Copy, Debug)]
pub struct Advance {
    pub state: State,
    /// (F, tau) applied over the last step taken (`Vehicle.applied`); the input's when none was taken.
    pub applied_f: f64,
    pub applied_tau: Vec3,
    /// Steps taken: fewer than asked only where Python would raise in the next one (the caller then
    /// takes that step in Python, so the error is Python's own).
    pub done: u32,
    /// The law after the run (a `Hold` that captured its yaw holds it).
    pub law: Law,
}

impl Plant {
    /// `Autopilot.demand` for the laws ported here: (F, tau) before saturation.
    #[inline(always)]
    pub fn demand(&self, law: &mut Law, s: &State) -> (f64, Vec3) {
        let rates = [s[10], s[11], s[12]];
        match law {
            Law::Off => (0.0, [0.0, 0.0, 0.0]),
            Law::Rates { thrust, rates_cmd } => (*thrust, rate_loop(*rates_cmd, rates, self.inertia, self.rate_gain)),
            Law::Attitude { thrust, q_target, rates_ff } => {
                let att = attitude_error_rates([s[6], s[7], s[8], s[9]], *q_target, self.attitude_gain);
                let cmd = [att[0] + rates_ff[0], att[1] + rates_ff[1], att[2] + rates_ff[2]];
                (*thrust, rate_loop(cmd, rates, self.inertia, self.rate_gain))
            }
            Law::Hold { hold_yaw } => {
                let yaw = match *hold_yaw {
                    Some(y) => y,
                    None => {
                        let y = yaw_of(s[6], s[7], s[8], s[9]);
                        *hold_yaw = Some(y);
                        y
                    }
                };
                let cmd = attitude_error_rates([s[6], s[7], s[8], s[9]], level_quat(yaw), self.attitude_gain);
                let f = if s[2] >= 0.0 {
                    0.0
                } else {
                    let r33 = py_max(self.hold_min_r33, 1.0 - 2.0 * (s[7] * s[7] + s[8] * s[8]));
                    self.mass * (self.gravity + self.hold_vz_gain * s[5]) / r33
                };
                (f, rate_loop(cmd, rates, self.inertia, self.rate_gain))
            }
        }
    }

    /// `Vehicle.step`: demand, saturation, RK4, ground contact.  None where Python would raise.
    #[inline(always)]
    pub fn step(&self, law: &mut Law, s: &State, fext: Vec3) -> Option<(State, f64, Vec3)> {
        let (f, tau) = self.demand(law, s);
        let (f, tau) = self.actuator.apply(f, tau);
        let mut n = rk4_step(s, self.h, f, tau, fext, &self.k)?;
        if n[2] >= 0.0 {
            n = ground_contact(&n);
        }
        Some((n, f, tau))
    }

    /// `n` physics steps under the held external force `fext` (N, world) and the law `law`.
    /// `applied` is what `Vehicle.applied` was before the run (returned as is if no step is taken).
    pub fn advance(&self, mut law: Law, s: &State, fext: Vec3, n: u32, applied: (f64, Vec3)) -> Advance {
        let mut st = *s;
        let (mut af, mut at) = applied;
        let mut done = 0;
        while done < n {
            // A Hold that captures its yaw at a step that then fails must not keep the capture: Python's
            // demand would set hold_yaw in that failing step itself, which the caller re-runs.
            let before = law;
            match self.step(&mut law, &st, fext) {
                Some((ns, f, tau)) => {
                    st = ns;
                    af = f;
                    at = tau;
                    done += 1;
                }
                None => {
                    law = before;
                    break;
                }
            }
        }
        Advance { state: st, applied_f: af, applied_tau: at, done, law }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> Plant {
        let (m, g, ix, iy, iz) = (0.45, 9.81, 0.091, 0.091, 0.182);
        Plant {
            h: 1.0 / 1000.0,
            k: [1.0 / m, g, 1.0 / ix, 1.0 / iy, 1.0 / iz, (iz - iy) / ix, (ix - iz) / iy, (iy - ix) / iz],
            actuator: Actuator::Ideal { thrust_max: 36.0, torque_max: [20.0, 20.0, 20.0] },
            inertia: [ix, iy, iz],
            rate_gain: [20.0; 3],
            attitude_gain: 8.0,
            mass: m,
            gravity: g,
            hold_vz_gain: 2.0,
            hold_min_r33: 0.5,
        }
    }

    #[test]
    fn hover_stays_put_and_unit_quaternion() {
        let pl = paper();
        let s = [0.0, 0.0, -5.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let law = Law::Rates { thrust: 0.45 * 9.81, rates_cmd: [0.0; 3] };
        let a = pl.advance(law, &s, [0.0; 3], 1000, (0.0, [0.0; 3]));
        assert_eq!(a.done, 1000);
        assert!((a.state[2] + 5.0).abs() < 1e-12);
        let qn: f64 = a.state[6..10].iter().map(|v| v * v).sum();
        assert!((qn - 1.0).abs() < 1e-15);
    }

    #[test]
    fn falls_to_the_ground_and_rests() {
        let pl = paper();
        let s = [0.0, 0.0, -0.1, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let a = pl.advance(Law::Off, &s, [0.0; 3], 1000, (0.0, [0.0; 3]));
        assert_eq!(a.state[2], 0.0);
        assert_eq!(a.state[5], 0.0);
    }

    #[test]
    fn rotors_saturate_within_range() {
        // px4-sih-quadx like X mixer: rotors at (+-0.2, +-0.2), yaw ratio 0.02.
        let a = [[1.0, 1.0, 1.0, 1.0], [-0.2, 0.2, 0.2, -0.2], [0.2, -0.2, 0.2, -0.2], [0.02, 0.02, -0.02, -0.02]];
        let mut inv = [[0.0; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                let norm: f64 = a[j].iter().map(|v| v * v).sum();
                inv[i][j] = a[j][i] / norm;
            }
        }
        for &(f, t) in &[(30.0, [1.0, -1.0, 0.5]), (-1.0, [0.0, 0.0, 0.0]), (10.0, [0.0, 0.0, 1.0])] {
            let r = rotor_thrusts(&inv, 5.0, f, t);
            assert!(r.iter().all(|v| (0.0..=5.0).contains(v)), "{r:?}");
        }
        let act = Actuator::Rotors { a, inv, fmax: 5.0 };
        let (f, tau) = act.apply(8.0, [0.1, -0.1, 0.01]);
        assert!((f - 8.0).abs() < 1e-12 && (tau[0] - 0.1).abs() < 1e-12 && (tau[2] - 0.01).abs() < 1e-12);
    }

    #[test]
    fn python_min_max_semantics() {
        assert!(py_max(0.0, -0.0).is_sign_positive() && py_max(-0.0, 0.0).is_sign_negative());
        assert!(py_min(f64::NAN, 1.0).is_nan() && py_min(1.0, f64::NAN) == 1.0);
        assert_eq!(py_max4([1.0, 3.0, 3.0, 2.0]), 3.0);
    }
}
