//! quadsafe's `StateEstimator` (companion/law/estimator.py) whole: the EKF over 18 states with its bookkeeping —
//! the pending pair of messages of one vehicle timestamp, the commands in flight, re-initialisation after a long
//! gap, the out-of-sequence re-filtering from checkpoints, the calm/gusty switch of the disturbance model and the
//! counters.  The Python class is the reference; each function here names the method it mirrors and keeps its
//! order of operations (tests/test_native_estimator.py holds the two equal to 1e-9 over recorded flights with
//! faults).  The two numeric kernels are kalman.rs's (`predict_step`, `update`, `wrap_pi`).
//!
//! Pure Rust, no PyO3: estimator_py.rs is the glue.  Every number (noise, horizons, gust rule, rate-loop rate)
//! comes in a `Config` built from estimator.py's module constants, so they live in one place.

// Index loops mirror the Python's algebra; `!(a <= b)` keeps Python's comparisons where a NaN must go on.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

use std::cmp::Ordering;
use std::collections::VecDeque;

use crate::kalman::{self, Input, Mat18, Model, Vec18, N};

/// A telemetry message kind: LOCAL_POSITION_NED (`"pos"`: r, ṙ) or ATTITUDE (`"att"`: η, Ω).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Pos,
    Att,
}

impl Kind {
    fn index(self) -> usize {
        match self {
            Kind::Pos => 0,
            Kind::Att => 1,
        }
    }

    /// `StateEstimator._rows`: the states a message measures, in the message's order.
    fn rows(self) -> [usize; 6] {
        match self {
            Kind::Pos => [0, 1, 2, 6, 7, 8],
            Kind::Att => [3, 4, 5, 9, 10, 11],
        }
    }
}

/// White-noise PSDs (per √Hz) of the process noise: estimator.py's ACCEL_NOISE … UNKNOWN_ANG_ACCEL_NOISE.
#[derive(Clone, Copy, Debug)]
pub struct Psd {
    pub kinematic: f64,
    pub accel: f64,
    pub ang_accel: f64,
    pub dist_accel: f64,
    pub dist_ang: f64,
    pub gust_accel: f64,
    pub unknown_accel: f64,
    pub unknown_ang_accel: f64,
}

/// The calm/gusty switch (`_watch_gusts`, `_moved`): estimator.py's GUST_TAU … GUST_AVG_N.
#[derive(Clone, Copy, Debug)]
pub struct GustRule {
    pub tau: f64,
    pub enter: f64,
    pub hold: f64,
    pub moved: f64, // GUST_MOVE
    pub move_n: usize,
    pub move_sigma: f64,
    pub exit: f64,
    pub avg_n: usize, // ≥ 1
}

/// Everything `StateEstimator` reads from its profile and from estimator.py's module constants.
#[derive(Clone, Debug)]
pub struct Config {
    pub model: Model,
    /// R's diagonals per kind (1-σ floored at R_FLOOR, squared: estimator.py `_measurement_variances`).
    pub r_pos: [f64; 6],
    pub r_att: [f64; 6],
    pub psd: Psd,
    pub max_step: f64,
    pub act_quantum: f64,
    pub reinit_gap: f64,
    pub oosm_horizon: f64,
    pub init_dist_sigma: [f64; 2],
    pub gust: GustRule,
    pub start_gusty: bool,
    pub rate_loop_hz: f64,
}

/// The model's known input (`F_cmd`, `rates_cmd`; the reference's `cmd` tuples).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Command {
    pub f: f64,
    pub rates: [f64; 3],
}

/// `EstimatorCounters`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    pub updates: u64,
    pub out_of_order: u64,
    pub late_fused: u64,
    pub rejected: u64,
    pub reinitialised: u64,
}

/// What the Python reference raises where this returns an error.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EstError {
    /// numpy.linalg.LinAlgError("Singular matrix") from the update's LU fallback.
    Singular,
    /// ValueError from `round`/`math.ceil` of a NaN (a NaN act time or prediction horizon).
    NanToInteger,
    /// OverflowError from `round`/`math.ceil` of an infinity.
    InfinityToInteger,
}

/// `StateEstimator.state()` as plain numbers (Python builds the VehicleState from them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateOut {
    pub t: Option<f64>,
    pub pos: [f64; 3],
    pub vel: [f64; 3],
    pub rot: [[f64; 3]; 3],
    pub omega: [f64; 3],
    pub dist: [f64; 3],
    pub dist_std: [f64; 3],
}

/// `StateEstimator._pending`, a dict of at most one sample per kind, in insertion order (that order is the order
/// `_checkpoint` stores them in).
#[derive(Clone, Copy, Debug)]
struct Pending {
    items: [(Kind, [f64; 6]); 2],
    n: usize,
}

impl Pending {
    const EMPTY: Pending = Pending { items: [(Kind::Pos, [0.0; 6]); 2], n: 0 };

    fn as_slice(&self) -> &[(Kind, [f64; 6])] {
        &self.items[..self.n]
    }

    fn contains(&self, kind: Kind) -> bool {
        self.as_slice().iter().any(|&(k, _)| k == kind)
    }

    fn get(&self, kind: Kind) -> Option<[f64; 6]> {
        self.as_slice().iter().find(|&&(k, _)| k == kind).map(|&(_, z)| z)
    }

    /// `pending[kind] = z`: replaced in place if present, else appended.
    fn set(&mut self, kind: Kind, z: [f64; 6]) {
        if let Some(item) = self.items[..self.n].iter_mut().find(|(k, _)| *k == kind) {
            item.1 = z;
        } else {
            self.items[self.n] = (kind, z);
            self.n += 1;
        }
    }
}

/// One 10 Hz sample of d for the gust rule (`_d_hist` entries: t, d, the largest variance of d).
#[derive(Clone, Copy, Debug)]
struct DSample {
    t: f64,
    d: [f64; 3],
    var: f64,
}

/// `_Checkpoint`: the filter after the update at vehicle time t.
#[derive(Clone, Debug)]
struct Checkpoint {
    t: f64,
    x: Vec18,
    p: Mat18,
    cmd: Command,
    gusty: bool,
    nis: f64,
    nis_t: Option<f64>,
    d_hist: Vec<DSample>,
    switch_seq: u64,
}

/// A measurement selection (`StateEstimator._sel[kind]`): rows, R's diagonal and R, for kalman::update.
#[derive(Clone, Debug)]
struct Selection {
    k: usize,
    rows: [usize; 12],
    r: [f64; 12],
    r_mat: [f64; 144],
}

impl Selection {
    fn new(rows: &[usize], r: &[f64]) -> Selection {
        let k = rows.len();
        let mut s = Selection { k, rows: [0; 12], r: [0.0; 12], r_mat: [0.0; 144] };
        s.rows[..k].copy_from_slice(rows);
        s.r[..k].copy_from_slice(r);
        for i in 0..k {
            s.r_mat[i * k + i] = r[i];
        }
        s
    }
}

/// Python's `max(a, b)` for floats: `b` only if `b > a` (a NaN `a` is kept).
#[inline]
fn py_max(a: f64, b: f64) -> f64 {
    if b > a {
        b
    } else {
        a
    }
}

/// Python's `min(a, b)` for floats: `b` only if `b < a`.
#[inline]
fn py_min(a: f64, b: f64) -> f64 {
    if b < a {
        b
    } else {
        a
    }
}

/// `mavlink_msgs.attitude.euler_to_rotmat`: R = Rz(yaw) Ry(pitch) Rx(roll), the same products in the same order
/// (made here because building it in Python cost as much as the rest of `state()`).
fn euler_to_rotmat(roll: f64, pitch: f64, yaw: f64) -> [[f64; 3]; 3] {
    let (cr, sr) = (roll.cos(), roll.sin());
    let (cp, sp) = (pitch.cos(), pitch.sin());
    let (cy, sy) = (yaw.cos(), yaw.sin());
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// `math.sqrt(max(v, 0.0))`, the reference's 1-σ of a variance.
#[inline]
fn sigma(v: f64) -> f64 {
    py_max(v, 0.0).sqrt()
}

/// `_moved(hist)`: the spread of d's GUST_AVG_N-sample averages over `hist`, largest axis.  Sums left to right
/// from 0, as Python 3.11's `sum` does; `max`/`min` keep the first of equals, as Python's do.
fn moved(hist: &[DSample], avg_n: usize) -> f64 {
    let n = hist.len();
    if n < avg_n {
        return 0.0;
    }
    let mut out = 0.0;
    for i in 0..3 {
        let mut hi = f64::NAN;
        let mut lo = f64::NAN;
        for j in 0..n - avg_n + 1 {
            let mut s = 0.0;
            for h in &hist[j..j + avg_n] {
                s += h.d[i];
            }
            let avg = s / avg_n as f64;
            if j == 0 {
                hi = avg;
                lo = avg;
            } else {
                hi = py_max(hi, avg);
                lo = py_min(lo, avg);
            }
        }
        out = py_max(out, hi - lo);
    }
    out
}

/// `StateEstimator`, compiled.  Field names follow the reference's attributes.
#[derive(Clone, Debug)]
pub struct Estimator {
    cfg: Config,
    /// `act_sigma`: 1-σ of a command's act time (the runtime sets it every step).
    pub act_sigma: f64,
    /// `input_known`: the commands sent act (see `input_unknown`).
    pub input_known: bool,
    x: Vec18,
    p: Mat18,
    t: Option<f64>,
    cmd: Command,
    counters: Counters,
    have: [bool; 2],
    last: [f64; 2],
    pending: Pending,
    pending_t: f64,
    queue: VecDeque<(f64, Command)>,
    hist: VecDeque<Checkpoint>,
    meas: Vec<(f64, Kind, [f64; 6])>,
    switches: Vec<(u64, f64, Command)>,
    switch_seq: u64,
    nis: f64,
    nis_t: Option<f64>,
    d_hist: Vec<DSample>,
    gusty: bool,
    // Derived once from `cfg` (StateEstimator.__init__): the Qc diagonals (calm, gusty, unknown input), the hover
    // Jacobian A0, the entries of Q that can be nonzero and the three measurement selections.
    qc: Vec18,
    qc_gust: Vec18,
    qc_unknown: Vec18,
    a0: Mat18,
    q_entries: Vec<QEntry>,
    /// The sub-step's Q, made by `step_constants` (only `q_entries` are ever written: the rest stays 0).
    q: Mat18,
    sel_pos: Selection,
    sel_att: Selection,
    sel_both: Selection,
}

impl Estimator {
    /// `StateEstimator.__init__` (then `_reset_prior`).
    pub fn new(cfg: Config, act_sigma: f64) -> Estimator {
        let s = cfg.psd;
        let sq = |v: f64| v.powf(2.0); // Python's float ** 2 (the C library's pow)
        let mut qc = [0.0; N];
        for i in 0..N {
            qc[i] = sq(match i {
                0..=5 => s.kinematic,
                6..=8 => s.accel,
                9..=11 => s.ang_accel,
                12..=14 => s.dist_accel,
                _ => s.dist_ang,
            });
        }
        let mut qc_gust = qc;
        let mut qc_unknown = qc;
        for i in 0..3 {
            qc_gust[12 + i] = sq(s.gust_accel);
            qc_unknown[6 + i] = sq(s.unknown_accel);
            qc_unknown[9 + i] = sq(s.unknown_ang_accel);
        }
        let a0 = kalman::hover_jacobian(&cfg.model.kw);
        let q_entries = q_entries(&a0);
        let pos_rows = Kind::Pos.rows();
        let att_rows = Kind::Att.rows();
        let both_rows: Vec<usize> = pos_rows.iter().chain(att_rows.iter()).copied().collect();
        let both_r: Vec<f64> = cfg.r_pos.iter().chain(cfg.r_att.iter()).copied().collect();
        let sel_pos = Selection::new(&pos_rows, &cfg.r_pos);
        let sel_att = Selection::new(&att_rows, &cfg.r_att);
        let sel_both = Selection::new(&both_rows, &both_r);
        let cmd = Command { f: cfg.model.m * cfg.model.g, rates: [0.0; 3] };
        let mut e = Estimator {
            act_sigma,
            input_known: true,
            x: [0.0; N],
            p: [[0.0; N]; N],
            t: None,
            cmd,
            counters: Counters::default(),
            have: [false; 2],
            last: [f64::NEG_INFINITY; 2],
            pending: Pending::EMPTY,
            pending_t: 0.0,
            queue: VecDeque::new(),
            hist: VecDeque::new(),
            meas: Vec::new(),
            switches: Vec::new(),
            switch_seq: 0,
            nis: 0.0,
            nis_t: None,
            d_hist: Vec::new(),
            gusty: cfg.start_gusty,
            qc,
            qc_gust,
            qc_unknown,
            a0,
            q_entries,
            q: [[0.0; N]; N],
            sel_pos,
            sel_att,
            sel_both,
            cfg,
        };
        e.reset_prior();
        e
    }

    // -- read-outs ---------------------------------------------------------------------------------------------
    pub fn t(&self) -> Option<f64> {
        self.t
    }

    /// `StateEstimator.innovation`: the averaged normalised velocity innovation squared (1 when the model fits).
    pub fn innovation(&self) -> f64 {
        self.nis
    }

    pub fn gusty(&self) -> bool {
        self.gusty
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The filter's x and P as they are (without a flush), as the reference's `kf.x`/`kf.P` read.
    pub fn x(&self) -> &Vec18 {
        &self.x
    }

    pub fn p(&self) -> &Mat18 {
        &self.p
    }

    /// `kf.P = …` / `_xv[:] = …` on the reference (tests set a prior through them).
    pub fn set_x(&mut self, x: Vec18) {
        self.x = x;
    }

    pub fn set_p(&mut self, p: Mat18) {
        self.p = p;
    }

    /// `ready`.
    pub fn ready(&mut self) -> Result<bool, EstError> {
        self.flush()?;
        Ok(self.have[0] && self.have[1])
    }

    /// `state()`.
    pub fn state(&mut self) -> Result<StateOut, EstError> {
        self.flush()?;
        Ok(self.state_now())
    }

    fn state_now(&self) -> StateOut {
        let x = &self.x;
        let p = &self.p;
        StateOut {
            t: self.t,
            pos: [x[0], x[1], x[2]],
            vel: [x[6], x[7], x[8]],
            rot: euler_to_rotmat(x[3], x[4], x[5]),
            omega: [x[9], x[10], x[11]],
            dist: [x[12], x[13], x[14]],
            dist_std: [sigma(p[12][12]), sigma(p[13][13]), sigma(p[14][14])],
        }
    }

    /// `std()`: 1-σ of position and velocity.
    pub fn std(&mut self) -> Result<([f64; 3], [f64; 3]), EstError> {
        self.flush()?;
        let p = &self.p;
        Ok(([sigma(p[0][0]), sigma(p[1][1]), sigma(p[2][2])], [sigma(p[6][6]), sigma(p[7][7]), sigma(p[8][8])]))
    }

    /// `omega_std()`.
    pub fn omega_std(&mut self) -> Result<[f64; 3], EstError> {
        self.flush()?;
        let p = &self.p;
        Ok([sigma(p[9][9]), sigma(p[10][10]), sigma(p[11][11])])
    }

    /// `disturbance`: (d, δ).
    pub fn disturbance(&mut self) -> Result<([f64; 3], [f64; 3]), EstError> {
        self.flush()?;
        let x = &self.x;
        Ok(([x[12], x[13], x[14]], [x[15], x[16], x[17]]))
    }

    /// `state_at(t)`: the estimate predicted to vehicle time t under the commands sent, the filter unchanged.
    /// As in the reference, an error in the prediction (a NaN or infinite t) leaves the filter where it got to.
    pub fn state_at(&mut self, t: f64) -> Result<StateOut, EstError> {
        self.flush()?;
        match self.t {
            Some(now) if t > now => {}
            _ => return Ok(self.state_now()),
        }
        let (x, p, t0, cmd, queue) = (self.x, self.p, self.t, self.cmd, self.queue.clone());
        let (n_sw, seq) = (self.switches.len(), self.switch_seq);
        self.predict_to(t)?;
        let out = self.state_now();
        self.x = x;
        self.p = p;
        self.t = t0;
        self.cmd = cmd;
        self.queue = queue;
        self.switches.truncate(n_sw);
        self.switch_seq = seq;
        Ok(out)
    }

    // -- inputs ------------------------------------------------------------------------------------------------
    /// `command_sent(F, rates, t_act)`.
    pub fn command_sent(&mut self, f: f64, rates: [f64; 3], t_act: Option<f64>) -> Result<(), EstError> {
        self.flush()?; // measurements so far were taken under the previous command
        let cmd = Command { f, rates };
        let mut t_act = t_act;
        if !self.input_known {
            self.input_known = true;
            t_act = None; // from now on: there was no known command to switch from
            self.forget_history(); // re-filtering never crosses a change of what the input is
        }
        let ta = match (t_act, self.t) {
            (Some(ta), Some(now)) if !(ta <= now) => ta, // (a NaN act time goes on, to round's error)
            _ => {
                self.switch(cmd);
                self.queue.clear();
                return Ok(());
            }
        };
        // round(t_act / ACT_QUANTUM) * ACT_QUANTUM: Python's round is half-to-even and refuses NaN and ∞.
        let q = ta / self.cfg.act_quantum;
        if q.is_nan() {
            return Err(EstError::NanToInteger);
        }
        if q.is_infinite() {
            return Err(EstError::InfinityToInteger);
        }
        let ta = q.round_ties_even() * self.cfg.act_quantum;
        while self.queue.back().is_some_and(|&(te, _)| te >= ta) {
            self.queue.pop_back(); // a later command supersedes
        }
        self.queue.push_back((ta, cmd));
        Ok(())
    }

    /// `input_unknown()`.
    pub fn input_unknown(&mut self) -> Result<(), EstError> {
        self.flush()?;
        self.input_known = false;
        self.queue.clear();
        self.forget_history();
        Ok(())
    }

    /// `_submit`'s count of values that are not six numbers (the glue converts; this only counts).
    pub fn reject(&mut self) {
        self.counters.rejected += 1;
    }

    /// `_submit(kind, t, z)` for six numbers: accepted (true) or counted and ignored.
    pub fn submit(&mut self, kind: Kind, t: f64, z: [f64; 6]) -> Result<bool, EstError> {
        if !t.is_finite() || !z.iter().all(|v| v.is_finite()) {
            self.counters.rejected += 1;
            return Ok(false);
        }
        if self.pending.n > 0 && (t != self.pending_t || self.pending.contains(kind)) {
            self.flush()?;
        }
        if let Some(now) = self.t {
            if t < now {
                if !self.fuse_late(kind, t, z)? {
                    self.counters.out_of_order += 1;
                    return Ok(false);
                }
                self.counters.updates += 1;
                self.counters.late_fused += 1;
                return Ok(true);
            }
        }
        if t <= self.last[kind.index()] {
            self.counters.out_of_order += 1;
            return Ok(false);
        }
        self.last[kind.index()] = t;
        self.pending.set(kind, z);
        self.pending_t = t;
        self.counters.updates += 1;
        if self.pending.n == 2 {
            self.flush()?;
        }
        Ok(true)
    }

    // -- bookkeeping -------------------------------------------------------------------------------------------
    /// `_flush()`: fuse the pending sample(s) of one timestamp — predicted to it, the first of each kind taken as
    /// the estimate, the others in one update (12 rows for a pair) — and checkpoint.
    pub fn flush(&mut self) -> Result<(), EstError> {
        if self.pending.n == 0 {
            return Ok(());
        }
        let pend = self.pending;
        let t = self.pending_t;
        self.pending = Pending::EMPTY;
        if let Some(now) = self.t {
            if t - now > self.cfg.reinit_gap {
                self.counters.reinitialised += 1;
                self.reset_prior();
            }
        }
        if self.t.is_none() {
            self.t = Some(t);
        } else {
            self.predict_to(t)?;
        }
        let mut fused = Pending::EMPTY; // what is left of pend after the fresh kinds
        let mut fresh = false;
        for &(kind, z) in pend.as_slice() {
            if self.have[kind.index()] {
                fused.set(kind, z);
                continue;
            }
            // first measurement of its kind: take it as the estimate
            let rows = kind.rows();
            let r = match kind {
                Kind::Pos => self.cfg.r_pos,
                Kind::Att => self.cfg.r_att,
            };
            for (i, &row) in rows.iter().enumerate() {
                self.x[row] = z[i];
            }
            for &row in &rows {
                self.p[row] = [0.0; N];
                for j in 0..N {
                    self.p[j][row] = 0.0;
                }
            }
            for (i, &row) in rows.iter().enumerate() {
                self.p[row][row] = r[i];
            }
            self.have[kind.index()] = true;
            fresh = true;
        }
        if fused.n == 0 {
            self.x[5] = kalman::wrap_pi(self.x[5]);
            if fresh && self.have[0] && self.have[1] {
                self.checkpoint(t, &fused); // the first estimate: a late sample may re-filter from here
            }
            return Ok(());
        }
        let mut z = [0.0; 12];
        let (sel, iyaw) = if fused.n == 2 {
            z[..6].copy_from_slice(&fused.get(Kind::Pos).unwrap_or([0.0; 6]));
            z[6..].copy_from_slice(&fused.get(Kind::Att).unwrap_or([0.0; 6]));
            (&self.sel_both, Some(8))
        } else {
            let (kind, zk) = fused.items[0];
            z[..6].copy_from_slice(&zk);
            match kind {
                Kind::Pos => (&self.sel_pos, None),
                Kind::Att => (&self.sel_att, Some(2)),
            }
        };
        if let Some(i) = iyaw {
            // measure yaw on the estimate's side of the ±π cut
            let psi = self.x[5];
            z[i] = psi + kalman::wrap_pi(z[i] - psi);
            if fused.n == 1 {
                // the reference adjusts a lone sample's own array, which is what it then checkpoints
                fused.items[0].1[2] = z[2];
            }
        }
        let k = sel.k;
        let nis = match kalman::update(&mut self.x, &mut self.p, &z[..k], &sel.rows[..k], &sel.r[..k], &sel.r_mat[..k * k])
        {
            Ok(nis) => nis,
            // (Shape cannot happen: the selections are built consistent in `new`.)
            Err(_) => return Err(EstError::Singular),
        };
        self.x[5] = kalman::wrap_pi(self.x[5]);
        if let Some(nis) = nis {
            self.watch_gusts(t, nis);
        }
        self.checkpoint(t, &fused);
        Ok(())
    }

    /// `_checkpoint(t, fused)`: remember the samples just fused and the filter after them; forget what the
    /// horizon no longer needs (the newest checkpoint older than the horizon stays).
    fn checkpoint(&mut self, t: f64, fused: &Pending) {
        for &(kind, z) in fused.as_slice() {
            self.meas.push((t, kind, z));
        }
        self.hist.push_back(Checkpoint {
            t,
            x: self.x,
            p: self.p,
            cmd: self.cmd,
            gusty: self.gusty,
            nis: self.nis,
            nis_t: self.nis_t,
            d_hist: self.d_hist.clone(),
            switch_seq: self.switch_seq,
        });
        let mut old = 0;
        while old + 1 < self.hist.len() && self.hist[old + 1].t < t - self.cfg.oosm_horizon {
            old += 1;
        }
        if old > 0 {
            self.hist.drain(..old);
            let (t0, seq0) = (self.hist[0].t, self.hist[0].switch_seq);
            self.meas.retain(|m| m.0 > t0);
            self.switches.retain(|w| w.0 > seq0);
        }
    }

    /// `_forget_history()`.
    fn forget_history(&mut self) {
        self.hist.clear();
        self.meas.clear();
        self.switches.clear();
    }

    /// `_fuse_late(kind, t, z)`: back to the newest checkpoint before t, then every sample since (the late one in
    /// its place) and every input switch since, in time order.  False: too old, or a duplicate.
    fn fuse_late(&mut self, kind: Kind, t: f64, z: [f64; 6]) -> Result<bool, EstError> {
        let now = self.t.unwrap_or(f64::NAN); // called with an estimate only
        if t < now - self.cfg.oosm_horizon || self.meas.iter().any(|m| m.0 == t && m.1 == kind) {
            return Ok(false);
        }
        let Some(i) = self.hist.iter().rposition(|cp| cp.t < t) else {
            return Ok(false);
        };
        let (cp_t, cp_seq) = (self.hist[i].t, self.hist[i].switch_seq);
        let mut later: Vec<(f64, Kind, [f64; 6])> = self.meas.iter().filter(|m| m.0 > cp_t).copied().collect();
        later.push((t, kind, z));
        later.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap_or(Ordering::Equal)); // stable, as `sorted`
        // Switches made after the checkpoint happen again at their times, ahead of the commands still in flight.
        let mut queue: VecDeque<(f64, Command)> =
            self.switches.iter().filter(|w| w.0 > cp_seq).map(|&(_, te, cmd)| (te, cmd)).collect();
        queue.extend(self.queue.iter().copied());
        self.queue = queue;
        self.switches.retain(|w| w.0 <= cp_seq);
        self.meas.retain(|m| m.0 <= cp_t);
        self.hist.truncate(i + 1);
        let cp = &self.hist[i];
        self.x = cp.x;
        self.p = cp.p;
        self.t = Some(cp.t);
        self.cmd = cp.cmd;
        self.gusty = cp.gusty;
        self.nis = cp.nis;
        self.nis_t = cp.nis_t;
        self.d_hist = cp.d_hist.clone();
        let mut j = 0;
        while j < later.len() {
            // one update per timestamp, as in order
            let ts = later[j].0;
            while j < later.len() && later[j].0 == ts {
                self.pending.set(later[j].1, later[j].2);
                j += 1;
            }
            self.pending_t = ts;
            self.flush()?;
        }
        Ok(true)
    }

    /// `_watch_gusts(t, nis)`: switch the disturbance model between calm and gusty (GUST_ACCEL_NOISE).
    fn watch_gusts(&mut self, t: f64, nis: f64) {
        let g = self.cfg.gust;
        let nis_t = match self.nis_t {
            Some(v) => v,
            None => {
                self.nis = 1.0;
                t
            }
        };
        let a = py_min(1.0, py_max(t - nis_t, 0.0) / g.tau);
        self.nis += a * (nis - self.nis);
        self.nis_t = Some(t);
        if self.d_hist.last().is_none_or(|h| t - h.t >= 0.1) {
            // d sampled at 10 Hz: its spread over GUST_HOLD
            let p = &self.p;
            let (v0, v1, v2) = (p[12][12], p[13][13], p[14][14]);
            // numpy's max: NaN if any is NaN
            let var = if v0.is_nan() || v1.is_nan() || v2.is_nan() { f64::NAN } else { v0.max(v1).max(v2) };
            self.d_hist.push(DSample { t, d: [self.x[12], self.x[13], self.x[14]], var });
            let keep_from = self.d_hist.iter().position(|h| !(h.t < t - g.hold)).unwrap_or(self.d_hist.len());
            self.d_hist.drain(..keep_from);
            let hist = &self.d_hist;
            let win_n = g.move_n + g.avg_n - 1;
            if self.gusty && self.nis <= g.enter && hist[0].t <= t - 0.9 * g.hold {
                if moved(hist, g.avg_n) < g.exit {
                    self.gusty = false;
                }
            } else if !self.gusty && hist.len() >= win_n {
                let win = &hist[hist.len() - win_n..];
                if win.iter().all(|h| h.var < g.move_sigma.powf(2.0)) && moved(win, g.avg_n) > g.moved {
                    self.gusty = true;
                }
            }
        }
        if self.nis > g.enter {
            self.gusty = true;
        }
    }

    /// `_reset_prior()`: forget everything; the next measurements of each kind initialise their states.
    fn reset_prior(&mut self) {
        self.x = [0.0; N];
        self.p = [[0.0; N]; N];
        let (sd, so) = (self.cfg.init_dist_sigma[0].powf(2.0), self.cfg.init_dist_sigma[1].powf(2.0));
        for i in 0..N {
            self.p[i][i] = match i {
                0..=11 => 100.0,
                12..=14 => sd,
                _ => so,
            };
        }
        self.t = None;
        self.have = [false; 2];
        self.queue.clear();
        self.nis_t = None;
        self.d_hist.clear();
        self.gusty = self.cfg.start_gusty;
        self.forget_history();
    }

    // -- model -------------------------------------------------------------------------------------------------
    /// `_predict_to(t)`: predict from self.t to t, switching the input where a command in flight takes effect.
    fn predict_to(&mut self, t: f64) -> Result<(), EstError> {
        while let Some(&(t_act, cmd)) = self.queue.front().filter(|q| q.0 <= t) {
            self.queue.pop_front();
            let now = self.t.unwrap_or(f64::NAN);
            self.predict(t_act - now)?;
            self.t = Some(py_max(now, t_act));
            self.switch(cmd);
        }
        let now = self.t.unwrap_or(f64::NAN);
        self.predict(t - now)?;
        self.t = Some(t);
        Ok(())
    }

    /// `_switch(cmd)`: the input changes now; with an uncertain switch time (act_sigma) the rates' covariance
    /// grows by that of Kω·ΔΩ·δt (rank one).
    fn switch(&mut self, cmd: Command) {
        if self.act_sigma > 0.0 && self.t.is_some() {
            let kw = self.cfg.model.kw;
            let old = self.cmd.rates;
            let g: [f64; 3] = std::array::from_fn(|i| kw[i] * (cmd.rates[i] - old[i]));
            if g.iter().any(|&v| v != 0.0) {
                let s2 = self.act_sigma.powf(2.0);
                for i in 0..3 {
                    for j in 0..3 {
                        self.p[9 + i][9 + j] += s2 * (g[i] * g[j]);
                    }
                }
            }
        }
        self.cmd = cmd;
        if let Some(now) = self.t {
            self.switch_seq += 1;
            self.switches.push((self.switch_seq, now, cmd));
        }
    }

    /// `_predict(dt)`: in sub-steps of at most MAX_STEP.
    fn predict(&mut self, dt: f64) -> Result<(), EstError> {
        if dt <= 0.0 {
            return Ok(());
        }
        let v = dt / self.cfg.max_step - 1e-9; // math.ceil refuses NaN and ∞
        if v.is_nan() {
            return Err(EstError::NanToInteger);
        }
        if v.is_infinite() {
            return Err(EstError::InfinityToInteger);
        }
        let n_sub = v.ceil().max(1.0);
        let h = dt / n_sub;
        for _ in 0..n_sub as u64 {
            self.predict_step(h);
        }
        Ok(())
    }

    /// `_predict_step(h)`: one sub-step (kalman::predict_step) with this h's constants.
    pub fn predict_step(&mut self, h: f64) {
        let (an, c) = self.step_constants(h);
        let input = Input { f_cmd: self.cmd.f, rates_cmd: self.cmd.rates, known: self.input_known };
        kalman::predict_step(&mut self.x, &mut self.p, h, &self.cfg.model, &input, &self.q, &an, &c);
    }

    /// `_step_constants(h)` for the noise model in force (unknown input, gusty, calm): Q (into `self.q`) from the
    /// hover Jacobian A0, Q = Qc h + (A0 Qc + Qc A0ᵀ) h²/2 + A0 Qc A0ᵀ h³/3, and per axis of the discrete rate
    /// loop (period 1/RATE_LOOP_HZ) aⁿ and (1 + a)/2·(1 − aⁿ)/(n (1 − a)).  The Python caches these per h (real
    /// time gives an h of its own at nearly every `state_at`); here they are made afresh, on Q's few structurally
    /// nonzero entries (see `q_entries`): the same numbers, bit for bit, as the dense products.
    fn step_constants(&mut self, h: f64) -> ([f64; 3], [f64; 3]) {
        let qc = if !self.input_known {
            &self.qc_unknown
        } else if self.gusty {
            &self.qc_gust
        } else {
            &self.qc
        };
        let a0 = &self.a0;
        let h2 = 0.5 * h * h;
        let h3 = h.powf(3.0) / 3.0;
        for e in &self.q_entries {
            let (i, j) = (e.i, e.j);
            let mut s = 0.0; // (A0 Qc A0ᵀ)[i][j] = Σ_k (A0[i][k] qc_k) A0[j][k], over the k where both are nonzero
            for &k in &e.ks[..e.n] {
                s += a0[i][k] * qc[k] * a0[j][k];
            }
            let qd = if i == j { qc[i] } else { 0.0 };
            self.q[i][j] = qd * h + (a0[i][j] * qc[j] + a0[j][i] * qc[i]) * h2 + s * h3;
        }
        let hr = 1.0 / self.cfg.rate_loop_hz;
        let nr = h / hr;
        let mut an = [0.0; 3];
        let mut c = [0.0; 3];
        for i in 0..3 {
            let a = 1.0 - self.cfg.model.kw[i] * hr;
            an[i] = a.powf(nr);
            c[i] = 0.5 * (1.0 + a) * (1.0 - an[i]) / (nr * (1.0 - a));
        }
        (an, c)
    }
}

/// An entry (i, j) of Q that can be nonzero, with the k of its A0 Qc A0ᵀ terms (A0[i][k] and A0[j][k] nonzero).
#[derive(Clone, Copy, Debug)]
struct QEntry {
    i: usize,
    j: usize,
    ks: [usize; N],
    n: usize,
}

/// Q's structurally nonzero entries for a Jacobian A0: the diagonal (Qc h), A0's pattern and its transpose
/// ((A0 Qc + Qc A0ᵀ) h²/2) and A0 A0ᵀ's (h³/3).  Every other entry of the dense formula is a sum of exact zeros,
/// and in the entries kept the terms left out are exact zeros too, so the sums are the dense ones
/// (kalman::step_constants, 18³ multiplications; a test checks them equal bit for bit).
fn q_entries(a0: &Mat18) -> Vec<QEntry> {
    let mut out = Vec::new();
    for i in 0..N {
        for j in 0..N {
            let mut e = QEntry { i, j, ks: [0; N], n: 0 };
            for k in 0..N {
                if a0[i][k] != 0.0 && a0[j][k] != 0.0 {
                    e.ks[e.n] = k;
                    e.n += 1;
                }
            }
            if i == j || a0[i][j] != 0.0 || a0[j][i] != 0.0 || e.n > 0 {
                out.push(e);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> Config {
        Config {
            model: Model { m: 0.45, g: 9.81, kw: [20.0, 20.0, 10.0] },
            r_pos: [4e-4, 4e-4, 4e-4, 2.5e-3, 2.5e-3, 2.5e-3],
            r_att: [2.5e-5, 2.5e-5, 2.5e-5, 4e-4, 4e-4, 4e-4],
            psd: Psd {
                kinematic: 1e-4,
                accel: 1e-5,
                ang_accel: 1e-5,
                dist_accel: 0.01,
                dist_ang: 1e-5,
                gust_accel: 0.3,
                unknown_accel: 2.0,
                unknown_ang_accel: 8.0,
            },
            max_step: 0.01,
            act_quantum: 5e-4,
            reinit_gap: 0.5,
            oosm_horizon: 0.1,
            init_dist_sigma: [2.0, 5.0],
            gust: GustRule {
                tau: 0.2,
                enter: 2.0,
                hold: 2.0,
                moved: 0.03,
                move_n: 6,
                move_sigma: 0.03,
                exit: 0.1,
                avg_n: 5,
            },
            start_gusty: true,
            rate_loop_hz: kalman::RATE_LOOP_HZ,
        }
    }

    #[test]
    fn sparse_step_constants_equal_the_dense_ones() {
        let mut e = Estimator::new(config(), 0.0);
        for (known, gusty) in [(true, false), (true, true), (false, true)] {
            e.input_known = known;
            e.gusty = gusty;
            let qc = if !known { e.qc_unknown } else if gusty { e.qc_gust } else { e.qc };
            for h in [0.004, 0.0035, 0.01, 1.234e-3] {
                let (an, c) = e.step_constants(h);
                let b = kalman::step_constants(h, &e.cfg.model.kw, &qc);
                assert_eq!(an, b.an);
                assert_eq!(c, b.c);
                for i in 0..N {
                    for j in 0..N {
                        assert_eq!(e.q[i][j].to_bits(), b.q[i][j].to_bits(), "Q[{i}][{j}] at h = {h}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_pair_initialises_then_updates_and_a_late_sample_refilters() {
        let mut e = Estimator::new(config(), 5e-4);
        let pos = [1.0, 2.0, -3.0, 0.0, 0.0, 0.0];
        let att = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0];
        assert!(e.submit(Kind::Pos, 0.0, pos).unwrap());
        assert!(e.submit(Kind::Att, 0.0, att).unwrap());
        assert!(e.ready().unwrap());
        assert_eq!(e.hist.len(), 1);
        for i in 1..10 {
            let t = i as f64 * 0.004;
            assert!(e.submit(Kind::Pos, t, pos).unwrap());
            assert!(e.submit(Kind::Att, t, att).unwrap());
        }
        assert!(e.submit(Kind::Pos, 0.042, pos).unwrap()); // pending
        assert!(e.submit(Kind::Pos, 0.041, pos).unwrap()); // late: fused by re-filtering
        assert!(!e.submit(Kind::Pos, 0.041, pos).unwrap()); // duplicate
        assert!(!e.submit(Kind::Att, f64::NAN, att).unwrap());
        let c = e.counters();
        assert_eq!((c.updates, c.late_fused, c.out_of_order, c.rejected), (22, 1, 1, 1));
        assert_eq!(e.t(), Some(0.042));
        let s = e.state().unwrap();
        assert!((s.pos[2] + 3.0).abs() < 1e-3 && (s.rot[1][0] - 0.5f64.sin()).abs() < 1e-3);
    }

    #[test]
    fn state_at_leaves_the_filter_unchanged() {
        let mut e = Estimator::new(config(), 5e-4);
        e.submit(Kind::Pos, 0.0, [0.0, 0.0, -3.0, 0.0, 0.0, 0.0]).unwrap();
        e.submit(Kind::Att, 0.0, [0.0; 6]).unwrap();
        e.command_sent(0.45 * 9.81, [1.0, 0.0, 0.0], Some(0.002)).unwrap();
        let (x, p) = (e.x, e.p);
        let ahead = e.state_at(0.004).unwrap();
        assert!(ahead.omega[0] > 0.0);
        assert_eq!((e.x, e.p, e.t(), e.queue.len()), (x, p, Some(0.0), 1));
        assert_eq!(e.command_sent(1.0, [0.0; 3], Some(f64::NAN)), Err(EstError::NanToInteger));
    }
}
