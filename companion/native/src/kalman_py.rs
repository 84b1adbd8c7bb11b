//! PyO3 glue for the measurement-update kernel in `kalman.rs` on numpy arrays (registered into `companion._native`
//! by lib.rs).  The estimator itself runs whole in Rust (estimator.rs); this one kernel stays callable on given
//! arrays so tests can hold it against filterpy's update (tests/test_estimator.py, through
//! NativeStateEstimator._update).
//!
//! The arrays are worked on in place (no copies): `x` (18,) and `P` (18, 18), both float64, C-contiguous, aligned,
//! writeable, not overlapping (rust-numpy's borrow tracking refuses overlapping or already-borrowed arrays).


use numpy::{
    PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray1,
    PyReadwriteArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

use crate::kalman;
use crate::kalman::{Mat18, Vec18, N};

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

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(update, m)?)?;
    Ok(())
}

