//! `plant._native`: PyO3 glue over `physics` (the plant's physics hot path, issue 14).
//! All the arithmetic is in physics.rs; this file only converts.  native_vehicle.py is its Python face.
mod physics;

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyTuple, PyType};

use physics::{Actuator, Advance, Law, Plant as Core, State, Vec3};

/// A sequence of exactly N floats (a tuple fast path: State is a tuple subclass).
fn floats<const N: usize>(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<[f64; N]> {
    let mut out = [0.0; N];
    if let Ok(t) = obj.downcast::<PyTuple>() {
        if t.len() != N {
            return Err(PyValueError::new_err(format!("{what}: expected {N} values, got {}", t.len())));
        }
        for (i, v) in out.iter_mut().enumerate() {
            *v = t.get_borrowed_item(i)?.extract()?;
        }
        return Ok(out);
    }
    let v: Vec<f64> = obj.extract()?;
    if v.len() != N {
        return Err(PyValueError::new_err(format!("{what}: expected {N} values, got {}", v.len())));
    }
    out.copy_from_slice(&v);
    Ok(out)
}

/// (state, F, tau, steps done, state all finite) as Python gets it; state as a `cls` instance when cls is
/// given (tuple.__new__(cls, values), as NamedTuple._make does), else as a plain tuple.
type Out<'py> = (Bound<'py, PyAny>, f64, (f64, f64, f64), u32, bool);

/// The physics of one vehicle: constants given once; each call advances n steps under one law.
#[pyclass(frozen, module = "plant._native")]
struct Plant {
    core: Core,
    state_cls: Option<Py<PyType>>,
    tuple_new: Py<PyAny>,
}

impl Plant {
    fn out<'py>(&self, py: Python<'py>, a: &Advance) -> PyResult<Out<'py>> {
        let t = PyTuple::new(py, a.state)?;
        let s = match &self.state_cls {
            Some(cls) => self.tuple_new.bind(py).call1((cls.bind(py), t))?,
            None => t.into_any(),
        };
        let tau = a.applied_tau;
        let finite = a.state.iter().all(|v| v.is_finite());
        Ok((s, a.applied_f, (tau[0], tau[1], tau[2]), a.done, finite))
    }

    fn run(&self, law: Law, state: &Bound<'_, PyAny>, n: u32, fext: &Bound<'_, PyAny>,
           applied: (f64, Vec3)) -> PyResult<Advance> {
        let s: State = floats(state, "state")?;
        let fx: Vec3 = floats(fext, "fext")?;
        let py = state.py();
        // Release the GIL only for long runs: for a tick's few steps it costs more than it frees.
        Ok(if n >= 256 {
            let core = &self.core;
            py.allow_threads(|| core.advance(law, &s, fx, n, applied))
        } else {
            self.core.advance(law, &s, fx, n, applied)
        })
    }
}

const NONE_APPLIED: (f64, Vec3) = (f64::NAN, [f64::NAN; 3]);

#[pymethods]
impl Plant {
    /// h: physics step (s); k: Body.constants() (8 floats);
    /// actuator: ("ideal", thrust_max, torque_max[3]) or ("rotors", A[4][4], inv[4][4], rotor_thrust_max)
    /// (A = RotorModel.A, inv = RotorModel._inv); inertia, rate_gain, attitude_gain, mass, gravity: the
    /// autopilot's; hold_vz_gain, hold_min_r33: autopilot.HOLD_VZ_GAIN, HOLD_MIN_R33; state_cls: the class
    /// of the states returned (dynamics.State), or None for plain tuples.
    #[new]
    #[pyo3(signature = (h, k, actuator, inertia, rate_gain, attitude_gain, mass, gravity, hold_vz_gain,
                        hold_min_r33, state_cls=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(h: f64, k: [f64; 8], actuator: &Bound<'_, PyAny>, inertia: [f64; 3], rate_gain: [f64; 3],
           attitude_gain: f64, mass: f64, gravity: f64, hold_vz_gain: f64, hold_min_r33: f64,
           state_cls: Option<Bound<'_, PyType>>) -> PyResult<Self> {
        let tag: String = actuator.get_item(0)?.extract()?;
        let act = match tag.as_str() {
            "ideal" => Actuator::Ideal {
                thrust_max: actuator.get_item(1)?.extract()?,
                torque_max: actuator.get_item(2)?.extract()?,
            },
            "rotors" => Actuator::Rotors {
                a: actuator.get_item(1)?.extract()?,
                inv: actuator.get_item(2)?.extract()?,
                fmax: actuator.get_item(3)?.extract()?,
            },
            _ => return Err(PyValueError::new_err(format!("actuator model {tag:?}: expected 'ideal' or 'rotors'"))),
        };
        if !(h > 0.0) {
            return Err(PyValueError::new_err(format!("h must be > 0, got {h}")));
        }
        let core = Core { h, k, actuator: act, inertia, rate_gain, attitude_gain, mass, gravity, hold_vz_gain,
                          hold_min_r33 };
        let tuple_new = actuator.py().get_type::<PyTuple>().getattr("__new__")?.unbind();
        Ok(Plant { core, state_cls: state_cls.map(|c| c.unbind()), tuple_new })
    }

    /// n steps of the "rates" law (fixed thrust, N; rates_cmd rad/s) under the held force fext (N, world):
    /// (state, F, tau, done, finite) — F, tau applied over the last step; done < n only where Python would
    /// raise in step done + 1 (the caller takes it in Python); F, tau NaN if no step was taken; finite: every
    /// value of the state returned is finite (Vehicle._end_tick's check).
    fn rates<'py>(&self, state: &Bound<'py, PyAny>, n: u32, thrust: f64, rates_cmd: &Bound<'py, PyAny>,
                  fext: &Bound<'py, PyAny>) -> PyResult<Out<'py>> {
        let law = Law::Rates { thrust, rates_cmd: floats(rates_cmd, "rates_cmd")? };
        let a = self.run(law, state, n, fext, NONE_APPLIED)?;
        self.out(state.py(), &a)
    }

    /// n steps of the "attitude" law: fixed thrust (N), unit q_target (w, x, y, z), feed-forward rates.
    fn attitude<'py>(&self, state: &Bound<'py, PyAny>, n: u32, thrust: f64, q_target: &Bound<'py, PyAny>,
                     rates_ff: &Bound<'py, PyAny>, fext: &Bound<'py, PyAny>) -> PyResult<Out<'py>> {
        let law = Law::Attitude { thrust, q_target: floats(q_target, "q_target")?,
                                  rates_ff: floats(rates_ff, "rates_ff")? };
        let a = self.run(law, state, n, fext, NONE_APPLIED)?;
        self.out(state.py(), &a)
    }

    /// n steps of the "off" law (disarmed: no thrust, no torque).
    fn off<'py>(&self, state: &Bound<'py, PyAny>, n: u32, fext: &Bound<'py, PyAny>) -> PyResult<Out<'py>> {
        let a = self.run(Law::Off, state, n, fext, NONE_APPLIED)?;
        self.out(state.py(), &a)
    }

    /// n steps of the "hold" law (level hover hold at hold_yaw; None: captured at the first step):
    /// (state, F, tau, done, finite, hold_yaw after).
    #[pyo3(signature = (state, n, hold_yaw, fext))]
    fn hold<'py>(&self, state: &Bound<'py, PyAny>, n: u32, hold_yaw: Option<f64>, fext: &Bound<'py, PyAny>)
                 -> PyResult<(Bound<'py, PyAny>, f64, (f64, f64, f64), u32, bool, Option<f64>)> {
        let a = self.run(Law::Hold { hold_yaw }, state, n, fext, NONE_APPLIED)?;
        let (s, f, tau, done, finite) = self.out(state.py(), &a)?;
        let yaw = match a.law {
            Law::Hold { hold_yaw } => hold_yaw,
            _ => None,
        };
        Ok((s, f, tau, done, finite, yaw))
    }
}

/// Rigid-body pieces alone, for tests: dynamics.rk4_step(s, h, F, tau, fext, k) (None where Python raises)
/// and dynamics.ground_contact(s), as plain tuples.
#[pyfunction]
fn rk4_step<'py>(py: Python<'py>, s: &Bound<'py, PyAny>, h: f64, f: f64, tau: &Bound<'py, PyAny>,
                 fext: &Bound<'py, PyAny>, k: [f64; 8]) -> PyResult<Option<Bound<'py, PyTuple>>> {
    let st: State = floats(s, "state")?;
    match physics::rk4_step(&st, h, f, floats(tau, "tau")?, floats(fext, "fext")?, &k) {
        Some(n) => Ok(Some(PyTuple::new(py, n)?)),
        None => Ok(None),
    }
}

#[pyfunction]
fn ground_contact<'py>(py: Python<'py>, s: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyTuple>> {
    let st: State = floats(s, "state")?;
    PyTuple::new(py, physics::ground_contact(&st))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Plant>()?;
    m.add_function(wrap_pyfunction!(rk4_step, m)?)?;
    m.add_function(wrap_pyfunction!(ground_contact, m)?)?;
    Ok(())
}
