//! PyO3 glue for estimator.rs: `companion._native.NativeEstimator`, the compiled `StateEstimator`
//! (companion/law/estimator.py `NativeStateEstimator` is its Python face and builds the VehicleState).
//!
//! Every number comes from the constructor's keyword arguments (estimator.py's module constants and the
//! profile); results are plain tuples of floats.  The reference's exceptions are raised alike: numpy's
//! LinAlgError for a singular update, ValueError/OverflowError for a NaN/infinite act time or horizon.

use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyOverflowError, PyValueError};
use pyo3::prelude::*;

use crate::estimator::{Config, EstError, Estimator, GustRule, Kind, Psd, StateOut};
use crate::kalman::{Model, N};

type V3 = (f64, f64, f64);
type StateTuple = (Option<f64>, V3, V3, (V3, V3, V3), V3, V3, V3);

fn v3(v: [f64; 3]) -> V3 {
    (v[0], v[1], v[2])
}

fn state_tuple(s: StateOut) -> StateTuple {
    let r = s.rot;
    (s.t, v3(s.pos), v3(s.vel), (v3(r[0]), v3(r[1]), v3(r[2])), v3(s.omega), v3(s.dist), v3(s.dist_std))
}

fn py_err(py: Python<'_>, e: EstError) -> PyErr {
    match e {
        EstError::Singular => match py.import("numpy.linalg").and_then(|m| m.getattr("LinAlgError")) {
            Ok(cls) => match cls.call1(("Singular matrix",)) {
                Ok(v) => PyErr::from_value(v),
                Err(err) => err,
            },
            Err(err) => err,
        },
        EstError::NanToInteger => PyValueError::new_err("cannot convert float NaN to integer"),
        EstError::InfinityToInteger => PyOverflowError::new_err("cannot convert float infinity to integer"),
    }
}

fn kind_of(name: &str) -> PyResult<Kind> {
    match name {
        "pos" => Ok(Kind::Pos),
        "att" => Ok(Kind::Att),
        _ => Err(PyValueError::new_err(format!("kind must be 'pos' or 'att', got {name:?}"))),
    }
}

/// The compiled StateEstimator.  Methods mirror the reference's public API (see estimator.rs).
#[pyclass(module = "companion._native")]
pub struct NativeEstimator {
    est: Estimator,
}

impl NativeEstimator {
    /// update_position / update_attitude: None when the arguments are not a number and two sequences of three
    /// numbers (the Python face then converts them as the reference does and calls ``submit``).
    fn submit_parts(
        &mut self,
        py: Python<'_>,
        kind: Kind,
        t: &Bound<'_, PyAny>,
        a: &Bound<'_, PyAny>,
        b: &Bound<'_, PyAny>,
    ) -> PyResult<Option<bool>> {
        let (Ok(t), Ok(a), Ok(b)) = (t.extract::<f64>(), a.extract::<[f64; 3]>(), b.extract::<[f64; 3]>()) else {
            return Ok(None);
        };
        let z = [a[0], a[1], a[2], b[0], b[1], b[2]];
        self.est.submit(kind, t, z).map(Some).map_err(|e| py_err(py, e))
    }
}

#[pymethods]
impl NativeEstimator {
    #[new]
    #[pyo3(signature = (*, mass, gravity, rate_gain, r_pos, r_att, kinematic_noise, accel_noise, ang_accel_noise,
                        dist_accel_noise, dist_ang_noise, gust_accel_noise, unknown_accel_noise,
                        unknown_ang_accel_noise, max_step, act_quantum, reinit_gap, oosm_horizon, init_dist_sigma,
                        gust_tau, gust_enter, gust_hold, gust_move, gust_move_n, gust_move_sigma, gust_exit,
                        gust_avg_n, start_gusty, rate_loop_hz, act_sigma))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        mass: f64,
        gravity: f64,
        rate_gain: [f64; 3],
        r_pos: [f64; 6],
        r_att: [f64; 6],
        kinematic_noise: f64,
        accel_noise: f64,
        ang_accel_noise: f64,
        dist_accel_noise: f64,
        dist_ang_noise: f64,
        gust_accel_noise: f64,
        unknown_accel_noise: f64,
        unknown_ang_accel_noise: f64,
        max_step: f64,
        act_quantum: f64,
        reinit_gap: f64,
        oosm_horizon: f64,
        init_dist_sigma: [f64; 2],
        gust_tau: f64,
        gust_enter: f64,
        gust_hold: f64,
        gust_move: f64,
        gust_move_n: usize,
        gust_move_sigma: f64,
        gust_exit: f64,
        gust_avg_n: usize,
        start_gusty: bool,
        rate_loop_hz: f64,
        act_sigma: f64,
    ) -> PyResult<Self> {
        if gust_avg_n == 0 {
            return Err(PyValueError::new_err("gust_avg_n must be at least 1"));
        }
        let cfg = Config {
            model: Model { m: mass, g: gravity, kw: rate_gain },
            r_pos,
            r_att,
            psd: Psd {
                kinematic: kinematic_noise,
                accel: accel_noise,
                ang_accel: ang_accel_noise,
                dist_accel: dist_accel_noise,
                dist_ang: dist_ang_noise,
                gust_accel: gust_accel_noise,
                unknown_accel: unknown_accel_noise,
                unknown_ang_accel: unknown_ang_accel_noise,
            },
            max_step,
            act_quantum,
            reinit_gap,
            oosm_horizon,
            init_dist_sigma,
            gust: GustRule {
                tau: gust_tau,
                enter: gust_enter,
                hold: gust_hold,
                moved: gust_move,
                move_n: gust_move_n,
                move_sigma: gust_move_sigma,
                exit: gust_exit,
                avg_n: gust_avg_n,
            },
            start_gusty,
            rate_loop_hz,
        };
        Ok(NativeEstimator { est: Estimator::new(cfg, act_sigma) })
    }

    /// update_position(t, pos, vel) -> bool, or None if the values need the reference's conversion.
    fn update_position(
        &mut self,
        py: Python<'_>,
        t: &Bound<'_, PyAny>,
        pos: &Bound<'_, PyAny>,
        vel: &Bound<'_, PyAny>,
    ) -> PyResult<Option<bool>> {
        self.submit_parts(py, Kind::Pos, t, pos, vel)
    }

    /// update_attitude(t, euler, rates) -> bool, or None if the values need the reference's conversion.
    fn update_attitude(
        &mut self,
        py: Python<'_>,
        t: &Bound<'_, PyAny>,
        euler: &Bound<'_, PyAny>,
        rates: &Bound<'_, PyAny>,
    ) -> PyResult<Option<bool>> {
        self.submit_parts(py, Kind::Att, t, euler, rates)
    }

    /// submit(kind, t, z): ``_submit`` after the conversion ("pos" or "att"; z six floats).
    fn submit(&mut self, py: Python<'_>, kind: &str, t: f64, z: [f64; 6]) -> PyResult<bool> {
        let k = kind_of(kind)?;
        self.est.submit(k, t, z).map_err(|e| py_err(py, e))
    }

    /// reject(): count a message whose values could not be converted (``_submit``'s first check).
    fn reject(&mut self) {
        self.est.reject();
    }

    /// flush(): fuse what is pending (``_flush``).
    fn flush(&mut self, py: Python<'_>) -> PyResult<()> {
        self.est.flush().map_err(|e| py_err(py, e))
    }

    /// command_sent(F, (p, q, r), t_act=None).
    #[pyo3(signature = (f, rates, t_act=None))]
    fn command_sent(&mut self, py: Python<'_>, f: f64, rates: [f64; 3], t_act: Option<f64>) -> PyResult<()> {
        self.est.command_sent(f, rates, t_act).map_err(|e| py_err(py, e))
    }

    fn input_unknown(&mut self, py: Python<'_>) -> PyResult<()> {
        self.est.input_unknown().map_err(|e| py_err(py, e))
    }

    fn ready(&mut self, py: Python<'_>) -> PyResult<bool> {
        self.est.ready().map_err(|e| py_err(py, e))
    }

    /// state() -> (t, pos, vel, R, Ω, d, σ_d): the fields of a VehicleState.
    fn state(&mut self, py: Python<'_>) -> PyResult<StateTuple> {
        self.est.state().map(state_tuple).map_err(|e| py_err(py, e))
    }

    /// state_at(t) -> (t, pos, vel, R, Ω, d, σ_d), the filter unchanged.
    fn state_at(&mut self, py: Python<'_>, t: f64) -> PyResult<StateTuple> {
        self.est.state_at(t).map(state_tuple).map_err(|e| py_err(py, e))
    }

    /// std() -> (σ_pos, σ_vel).
    fn std(&mut self, py: Python<'_>) -> PyResult<(V3, V3)> {
        self.est.std().map(|(a, b)| (v3(a), v3(b))).map_err(|e| py_err(py, e))
    }

    fn omega_std(&mut self, py: Python<'_>) -> PyResult<V3> {
        self.est.omega_std().map(v3).map_err(|e| py_err(py, e))
    }

    /// disturbance() -> (d, δ).
    fn disturbance(&mut self, py: Python<'_>) -> PyResult<(V3, V3)> {
        self.est.disturbance().map(|(a, b)| (v3(a), v3(b))).map_err(|e| py_err(py, e))
    }

    /// counters() -> (updates, out_of_order, late_fused, rejected, reinitialised).
    fn counters(&self) -> (u64, u64, u64, u64, u64) {
        let c = self.est.counters();
        (c.updates, c.out_of_order, c.late_fused, c.rejected, c.reinitialised)
    }

    #[getter]
    fn t(&self) -> Option<f64> {
        self.est.t()
    }

    #[getter]
    fn gusty(&self) -> bool {
        self.est.gusty()
    }

    #[getter]
    fn innovation(&self) -> f64 {
        self.est.innovation()
    }

    #[getter]
    fn input_known(&self) -> bool {
        self.est.input_known
    }

    #[getter]
    fn get_act_sigma(&self) -> f64 {
        self.est.act_sigma
    }

    #[setter]
    fn set_act_sigma(&mut self, v: f64) {
        self.est.act_sigma = v;
    }

    // -- the filter itself, for tests (the reference's kf.x, kf.P, _xv, _predict_step) -----------------------
    /// x() -> (18, 1) float64 array, a copy.
    fn x<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        PyArray1::from_slice(py, self.est.x()).reshape([N, 1])
    }

    /// p() -> (18, 18) float64 array, a copy.
    fn p<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let flat: Vec<f64> = self.est.p().iter().flatten().copied().collect();
        PyArray1::from_vec(py, flat).reshape([N, N])
    }

    fn set_x(&mut self, x: [f64; N]) {
        self.est.set_x(x);
    }

    fn set_p(&mut self, p: PyReadonlyArray2<'_, f64>) -> PyResult<()> {
        if p.shape() != [N, N] {
            return Err(PyValueError::new_err("P must be 18x18"));
        }
        let a = p.as_array();
        let mut m = [[0.0; N]; N];
        for i in 0..N {
            for j in 0..N {
                m[i][j] = a[[i, j]];
            }
        }
        self.est.set_p(m);
        Ok(())
    }

    /// predict_step(h): one prediction sub-step in place (``_predict_step``).
    fn predict_step(&mut self, h: f64) {
        self.est.predict_step(h);
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeEstimator>()?;
    Ok(())
}
