//! `companion._native`: quadsafe's compiled hot path (issue 14).  The pure-Rust modules hold the math, each a port
//! of one Python reference module and tested equal to it (tests/test_native_core.py):
//!
//! * `barriers` — companion/law/barriers.py: signal jets, the generic rectellipse barrier, ECBF rows and margins;
//! * `qp`       — companion/law/qp.py (exact backend): the projections and the infeasibility policy;
//! * `filter`   — companion/law/safety_filter.py `certify`, with actuation.py's input sets and bridge.py;
//! * `kalman`   — companion/law/estimator.py's prediction sub-step and measurement update;
//! * `backup`   — companion/law/backup.py: the brake, its rollout and the robust backup check.
//!
//! This file is only the PyO3 glue; companion/law/native.py is its Python face.
mod backup;
mod barriers;
mod estimator;
mod estimator_py;
mod filter;
mod kalman;
mod kalman_py;
mod qp;

use pyo3::exceptions::{PyOverflowError, PyValueError};
use pyo3::prelude::*;

use barriers::{Cfg, Kind, Model, State};
use filter::{Actuator, Margins, Plan, PlanBarrier};

fn kind_of(name: &str) -> PyResult<Kind> {
    Kind::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = Kind::ALL.iter().map(|k| k.name()).collect();
        PyValueError::new_err(format!("unknown barrier kind {name:?}; expected one of {names:?}"))
    })
}

fn two(v: &[f64]) -> [f64; 2] {
    [v.first().copied().unwrap_or(0.0), v.get(1).copied().unwrap_or(0.0)]
}

/// The configuration-only part of a step, built once per barrier-set version (see filter::Plan).
#[pyclass(frozen, module = "companion._native")]
struct NativePlan {
    plan: Plan,
}

#[pymethods]
impl NativePlan {
    /// barriers: [(kind, center, limit, r, poles, priority, altitude)] in BarrierSet.active order, altitude first;
    /// actuator: ("ideal", torque_max) or ("rotors", mixer_inverse (4x4), rotor_thrust_max, sorted yaw row).
    #[new]
    #[pyo3(signature = (barriers, thrust_max, actuator, rate_gain, mass, gravity, inertia, w_max, rate_pole,
                        tilt_priority, a_xy, a_z, max_body_rate, rate_loop_hz))]
    #[allow(clippy::too_many_arguments)]
    fn new(barriers: Vec<(String, Vec<f64>, Vec<f64>, u32, Vec<f64>, u32, bool)>, thrust_max: f64,
           actuator: &Bound<'_, PyAny>, rate_gain: [f64; 3], mass: f64, gravity: f64, inertia: [f64; 3],
           w_max: Option<f64>, rate_pole: f64, tilt_priority: u32, a_xy: f64, a_z: f64, max_body_rate: f64,
           rate_loop_hz: f64) -> PyResult<Self> {
        let mut bs = Vec::with_capacity(barriers.len());
        for (kind, center, limit, r, poles, priority, altitude) in barriers {
            let k = kind_of(&kind)?;
            if center.len() != limit.len() || limit.is_empty() || limit.len() > 2 {
                return Err(PyValueError::new_err(format!("{kind}: centre and limit need 1 or 2 values each")));
            }
            let cfg = Cfg { kind: k, center: two(&center), limit: two(&limit), n: limit.len(), r };
            bs.push(PlanBarrier { cfg, poles, priority, altitude });
        }
        let tag: String = actuator.get_item(0)?.extract()?;
        let act = match tag.as_str() {
            "ideal" => Actuator::Ideal { torque_max: actuator.get_item(1)?.extract()? },
            "rotors" => Actuator::Rotors {
                inv: actuator.get_item(1)?.extract()?,
                fmax: actuator.get_item(2)?.extract()?,
                yaw_sorted: actuator.get_item(3)?.extract()?,
            },
            _ => return Err(PyValueError::new_err(format!("actuator model {tag:?}: expected ideal or rotors"))),
        };
        let plan = Plan {
            barriers: bs, thrust_max, actuator: act, rate_gain, model: Model { mass, gravity, inertia },
            w_max, rate_pole, tilt_priority, a_xy, a_z, max_body_rate, rate_loop_hz,
        };
        Ok(NativePlan { plan })
    }

    /// One step of the filter: returns (safe (F, p, q, r), nominal (F̂, τ̂x, τ̂y), inputs (F*, Mx, My),
    /// thrust_status, torque_status, intervened, [(h, margin, active, relaxed, chain)], [(barrier index, overshoot)]).
    #[pyo3(signature = (t, pos, vel, rot, omega, dist, nominal, limits, dist_margin, omega_margin, walk, hold))]
    #[allow(clippy::too_many_arguments, clippy::type_complexity)]
    fn certify(&self, t: f64, pos: [f64; 3], vel: [f64; 3], rot: [[f64; 3]; 3], omega: [f64; 3], dist: [f64; 3],
               nominal: [f64; 4], limits: Vec<Option<Vec<f64>>>, dist_margin: Option<[f64; 3]>,
               omega_margin: Option<[f64; 3]>, walk: Option<f64>, hold: f64)
               -> PyResult<(
                   (f64, f64, f64, f64), (f64, f64, f64), (f64, f64, f64), &'static str, &'static str, bool,
                   Vec<(f64, f64, bool, bool, Vec<f64>)>, Vec<(usize, f64)>)> {
        if limits.len() != self.plan.barriers.len() {
            return Err(PyValueError::new_err("limits: one entry (or None) per barrier of the plan"));
        }
        let st = State { t, pos, vel, r: rot, omega, dist };
        let margins = Margins {
            limits: limits.iter().map(|m| m.as_ref().map(|v| two(v))).collect(),
            dist: dist_margin, omega: omega_margin, walk,
        };
        let o = filter::certify(&self.plan, &st, nominal, &margins, hold)
            .map_err(|e| match e {
                filter::StepError::Barrier(barriers::BarrierError::Overflow) =>
                    PyOverflowError::new_err("native certify: a barrier's power overflowed"),
                filter::StepError::Barrier(b) => PyValueError::new_err(format!("native certify: {b}")),
                filter::StepError::Qp(q) => PyValueError::new_err(format!("native certify: QP: {q:?}")),
            })?;
        let reports = o.reports.iter()
            .map(|r| (r.h, r.margin, r.active, r.relaxed, r.chain[..r.delta].to_vec()))
            .collect();
        Ok(((o.safe[0], o.safe[1], o.safe[2], o.safe[3]), (o.nominal[0], o.nominal[1], o.nominal[2]),
            (o.inputs[0], o.inputs[1], o.inputs[2]), o.thrust_status.as_str(), o.torque_status.as_str(),
            o.intervened, reports, o.overshoot))
    }
}

/// backup.py's ``backup_check`` on plain values: (command (F, p, q, r), braked).  cfgs: [(kind, center, limit, r)]
/// (the tightened barriers); params: (mass, gravity, inertia, rate_gain, attitude_gain, thrust_max, tilt,
/// torque_max or None, mixer or None, mixer inverse or None, rotor_max) and tuning: (brake_gain, brake_gain_z, margin,
/// k_dist),
/// as ``BackupParams`` (backup.native_params).
#[pyfunction]
#[pyo3(signature = (pos, vel, rot, omega, dist, dist_std, cmd, hold, cfgs, params, tuning))]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn backup_check(pos: [f64; 3], vel: [f64; 3], rot: [[f64; 3]; 3], omega: [f64; 3], dist: [f64; 3],
                dist_std: [f64; 3], cmd: [f64; 4], hold: f64, cfgs: Vec<(String, Vec<f64>, Vec<f64>, u32)>,
                params: (f64, f64, [f64; 3], [f64; 3], f64, f64, f64, Option<[f64; 3]>, Option<[[f64; 4]; 4]>,
                         Option<[[f64; 4]; 4]>, f64), tuning: (f64, f64, f64, f64))
                -> PyResult<((f64, f64, f64, f64), bool)> {
    let mut cs = Vec::with_capacity(cfgs.len());
    for (kind, center, limit, r) in cfgs {
        let k = kind_of(&kind)?;
        if limit.is_empty() || limit.len() > 2 || center.len() != limit.len() {
            return Err(PyValueError::new_err(format!("{kind}: centre and limit need 1 or 2 values each")));
        }
        cs.push(Cfg { kind: k, center: two(&center), limit: two(&limit), n: limit.len(), r });
    }
    let (mass, gravity, inertia, rate_gain, attitude_gain, thrust_max, tilt, torque_max, mixer, inverse, fmax) = params;
    let (brake_gain, brake_gain_z, margin, k_dist) = tuning;
    let act = match (torque_max, mixer, inverse) {
        (Some(t), _, _) => backup::Act::Box(t),
        (None, Some(mixer), Some(inverse)) => backup::Act::Rotors { mixer, inverse, fmax },
        _ => return Err(PyValueError::new_err("params: a torque box, or a mixer and its inverse")),
    };
    let bp = backup::Params { mass, gravity, inertia, rate_gain, attitude_gain, thrust_max, tilt, act, brake_gain,
                              brake_gain_z, margin, k_dist };
    let (c, braked) = backup::backup_check(pos, vel, rot, omega, dist, dist_std, cmd, hold, &cs, &bp);
    Ok(((c[0], c[1], c[2], c[3]), braked))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativePlan>()?;
    m.add_function(wrap_pyfunction!(backup_check, m)?)?;
    m.add("__doc__", "quadsafe's compiled hot path; companion/law/native.py is its Python face")?;
    kalman_py::register(m)?;
    estimator_py::register(m)?;
    Ok(())
}
