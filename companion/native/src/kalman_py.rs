//! PyO3 glue for the Kalman kernels in `kalman.rs` (registered into `companion._native` by lib.rs).
//!
//! The arrays are the estimator's own, worked on in place (no copies): `x` the (18,) view
//! `StateEstimator._xv`, `P` the (18, 18) `kf.P` — both float64, C-contiguous, aligned, writeable,
//! not overlapping (rust-numpy's borrow tracking refuses overlapping or already-borrowed arrays).


use numpy::{
    PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray1,
    PyReadwriteArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::kalman;
use crate::kalman::{Input, Mat18, Model, Vec18, N};

fn check_layout<'py, T, D>(a: &Bound<'py, numpy::PyArray<T, D>>, what: &str) -> PyResult<()>
where
    T: numpy::Element,
    D: numpy::ndarray::Dimension,
{
    if !a.is_c_contiguous() {
        return Err(PyTypeError::new_err(format!("{what} must be C-contiguous")));
    }
    if !(a.data() as usize).is_multiple_of(std::mem::align_of::<f64>()) {
        return Err(PyTypeError::new_err(format!("{what} must be aligned")));
    }
    Ok(())
}

fn vec18<'a>(x: &'a mut PyReadwriteArray1<'_, f64>) -> PyResult<&'a mut Vec18> {
    check_layout(x, "x")?;
    let s = x.as_slice_mut().map_err(|_| PyTypeError::new_err("x must be contiguous"))?;
    <&mut Vec18>::try_from(s).map_err(|_| PyValueError::new_err("x must have 18 elements"))
}

fn mat18_mut<'a>(p: &'a mut PyReadwriteArray2<'_, f64>, what: &str) -> PyResult<&'a mut Mat18> {
    if p.shape() != [N, N] {
        return Err(PyValueError::new_err(format!("{what} must be 18x18")));
    }
    check_layout(p, what)?;
    let s = p.as_slice_mut().map_err(|_| PyTypeError::new_err(format!("{what} must be contiguous")))?;
    // SAFETY: s is N*N contiguous, aligned f64 (checked above); [[f64; N]; N] has exactly that layout
    // and f64's alignment; the borrow keeps s's exclusivity for 'a.
    Ok(unsafe { &mut *(s.as_mut_ptr() as *mut Mat18) })
}

fn mat18<'a>(p: &'a PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<&'a Mat18> {
    if p.shape() != [N, N] {
        return Err(PyValueError::new_err(format!("{what} must be 18x18")));
    }
    check_layout(p, what)?;
    let s = p.as_slice().map_err(|_| PyTypeError::new_err(format!("{what} must be contiguous")))?;
    // SAFETY: as in mat18_mut, shared.
    Ok(unsafe { &*(s.as_ptr() as *const Mat18) })
}

type Consts<'py> = (PyReadonlyArray2<'py, f64>, (f64, f64), (f64, f64), (f64, f64));

/// predict_step(x, P, h, F_cmd, rates_cmd, known, consts, model) -> None
///
/// One prediction sub-step of length h, in place on x (18,) and P (18, 18).
/// consts: ``StateEstimator._step_constants(h)`` as it is, (Q, (aⁿ₀, c₀), (aⁿ₁, c₁), (aⁿ₂, c₂));
/// model: (m, g, (Kω₀, Kω₁, Kω₂)); F_cmd, rates_cmd, known: the estimator's ``F_cmd``, ``rates_cmd``,
/// ``input_known``.
#[pyfunction]
#[pyo3(signature = (x, P, h, F_cmd, rates_cmd, known, consts, model))]
#[allow(non_snake_case, clippy::too_many_arguments)]
fn predict_step(
    mut x: PyReadwriteArray1<'_, f64>,
    mut P: PyReadwriteArray2<'_, f64>,
    h: f64,
    F_cmd: f64,
    rates_cmd: (f64, f64, f64),
    known: bool,
    consts: Consts<'_>,
    model: (f64, f64, (f64, f64, f64)),
) -> PyResult<()> {
    let (q, (an0, c0), (an1, c1), (an2, c2)) = consts;
    let q = mat18(&q, "Q")?;
    let xs = vec18(&mut x)?;
    let ps = mat18_mut(&mut P, "P")?;
    let (m, g, (k0, k1, k2)) = model;
    let model = Model { m, g, kw: [k0, k1, k2] };
    let input = Input { f_cmd: F_cmd, rates_cmd: [rates_cmd.0, rates_cmd.1, rates_cmd.2], known };
    kalman::predict_step(xs, ps, h, &model, &input, q, &[an0, an1, an2], &[c0, c1, c2]);
    Ok(())
}

/// update(x, P, z, rows, r, R) -> float | None
///
/// The selection measurement update (Joseph form) in place on x and P: z (k,) float64, rows (k,)
/// int64 state indices, r (k,) R's diagonal, R (k, k).  Returns the velocity NIS when rows[3] == 6,
/// else None.  S not positive definite: LU solve as numpy.linalg.solve; singular: LinAlgError.
#[pyfunction]
#[pyo3(signature = (x, P, z, rows, r, R))]
#[allow(non_snake_case)]
fn update(
    py: Python<'_>,
    mut x: PyReadwriteArray1<'_, f64>,
    mut P: PyReadwriteArray2<'_, f64>,
    z: PyReadonlyArray1<'_, f64>,
    rows: PyReadonlyArray1<'_, i64>,
    r: PyReadonlyArray1<'_, f64>,
    R: PyReadonlyArray2<'_, f64>,
) -> PyResult<Option<f64>> {
    let zs = z.as_slice().map_err(|_| PyTypeError::new_err("z must be contiguous"))?;
    let rs = r.as_slice().map_err(|_| PyTypeError::new_err("r must be contiguous"))?;
    if !R.is_c_contiguous() {
        return Err(PyTypeError::new_err("R must be C-contiguous"));
    }
    let rm = R.as_slice().map_err(|_| PyTypeError::new_err("R must be contiguous"))?;
    let rw = rows.as_slice().map_err(|_| PyTypeError::new_err("rows must be contiguous"))?;
    let k = rw.len();
    if k > N || R.shape() != [k, k] {
        return Err(PyValueError::new_err("R must be k x k, k = len(rows) <= 18"));
    }
    let mut ri = [0usize; N];
    for (o, &v) in ri.iter_mut().zip(rw) {
        if !(0..N as i64).contains(&v) {
            return Err(PyValueError::new_err("rows must be state indices 0..17"));
        }
        *o = v as usize;
    }
    let xs = vec18(&mut x)?;
    let ps = mat18_mut(&mut P, "P")?;
    match kalman::update(xs, ps, zs, &ri[..k], rs, rm) {
        Ok(nis) => Ok(nis),
        Err(kalman::UpdateError::Shape) => Err(PyValueError::new_err("z, rows, r and R disagree in length")),
        Err(kalman::UpdateError::Singular) => {
            let cls = py.import("numpy.linalg")?.getattr("LinAlgError")?;
            Err(PyErr::from_value(cls.call1(("Singular matrix",))?))
        }
    }
}

/// step_constants(h, kw, qc_diag) -> (Q, (aⁿ₀, c₀), (aⁿ₁, c₁), (aⁿ₂, c₂))
///
/// The Rust twin of ``StateEstimator._step_constants`` for a diagonal Qc (uncached; for checks and
/// for a caller that keeps its own cache).
#[pyfunction]
fn step_constants<'py>(
    py: Python<'py>,
    h: f64,
    kw: (f64, f64, f64),
    qc_diag: PyReadonlyArray1<'py, f64>,
) -> PyResult<Bound<'py, PyTuple>> {
    let qd = qc_diag.as_slice().map_err(|_| PyTypeError::new_err("qc_diag must be contiguous"))?;
    let qd = <&Vec18>::try_from(qd).map_err(|_| PyValueError::new_err("qc_diag must have 18 elements"))?;
    let c = kalman::step_constants(h, &[kw.0, kw.1, kw.2], qd);
    let rows: Vec<Vec<f64>> = c.q.iter().map(|r| r.to_vec()).collect();
    let q = PyArray2::from_vec2(py, &rows).map_err(|e| PyValueError::new_err(e.to_string()))?;
    PyTuple::new(
        py,
        [
            q.into_any(),
            (c.an[0], c.c[0]).into_pyobject(py)?.into_any(),
            (c.an[1], c.c[1]).into_pyobject(py)?.into_any(),
            (c.an[2], c.c[2]).into_pyobject(py)?.into_any(),
        ],
    )
}

/// wrap_pi(angle) -> float: mavlink_msgs.attitude.wrap_pi.
#[pyfunction]
fn wrap_pi(angle: f64) -> f64 {
    kalman::wrap_pi(angle)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(predict_step, m)?)?;
    m.add_function(wrap_pyfunction!(update, m)?)?;
    m.add_function(wrap_pyfunction!(step_constants, m)?)?;
    m.add_function(wrap_pyfunction!(wrap_pi, m)?)?;
    Ok(())
}

