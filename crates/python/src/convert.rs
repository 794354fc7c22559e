//! Arrays in and out: any numeric array-like becomes a row-major `f64` buffer in one copy (strided
//! and non-float input are handled by numpy, never element by element in Python), and results go
//! back as freshly allocated numpy arrays. Non-numeric input is a `TypeError`, wrong shapes and
//! non-finite values a `ValueError` naming the argument.

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyOSError, PyTypeError, PyValueError};
use pyo3::prelude::*;

/// Frames and the state (or primitive) of each frame, as two arrays.
pub type FramesAndLabels<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<i64>>);
/// Two float vectors.
pub type VectorPair<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>);

/// A row-major matrix copied out of a Python array-like.
#[derive(Debug, Clone)]
pub struct Matrix {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// `rows * cols` values, row-major.
    pub data: Vec<f64>,
}

impl Matrix {
    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f64] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }
}

/// `x` as a float64 numpy array of any shape (one conversion by numpy when it is not one already).
fn float_array<'py>(x: &Bound<'py, PyAny>, what: &str) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    if let Ok(a) = x.cast::<PyArrayDyn<f64>>() {
        return Ok(a.clone());
    }
    let np = x.py().import("numpy")?;
    let arr = np
        .call_method1("asarray", (x,))
        .map_err(|e| PyTypeError::new_err(format!("{what} must be a numeric array: {}", e.value(x.py()))))?;
    let kind: String = arr.getattr("dtype")?.getattr("kind")?.extract()?;
    if !matches!(kind.as_str(), "b" | "i" | "u" | "f") {
        let dtype = arr.getattr("dtype")?.str()?.to_string();
        return Err(PyTypeError::new_err(format!("{what} must be a real numeric array, got dtype {dtype}")));
    }
    let converted = arr.call_method1("astype", ("float64",))?;
    Ok(converted.cast::<PyArrayDyn<f64>>()?.clone())
}

/// The values of `a` in row-major (logical) order: one memcpy for C-contiguous arrays, a strided
/// walk otherwise (`as_slice` also accepts Fortran order, whose memory order is not row-major).
fn row_major(a: &Bound<'_, PyArrayDyn<f64>>) -> Vec<f64> {
    let ro = a.readonly();
    if a.is_c_contiguous()
        && let Ok(s) = ro.as_slice()
    {
        return s.to_vec();
    }
    ro.as_array().iter().copied().collect()
}

/// `x` as a matrix with `cols` columns when given (a 1-D array is one row only when `row_ok`).
pub fn matrix(x: &Bound<'_, PyAny>, what: &str, cols: Option<usize>) -> PyResult<Matrix> {
    let a = float_array(x, what)?;
    let shape = a.shape().to_vec();
    let (rows, c) = match shape.as_slice() {
        [r, c] => (*r, *c),
        _ => {
            return Err(PyValueError::new_err(format!(
                "{what} must be a 2-D array (frames x channels), got shape {shape:?}"
            )));
        }
    };
    if let Some(expected) = cols
        && c != expected
    {
        return Err(PyValueError::new_err(format!("{what} has {c} columns, expected {expected} (shape {shape:?})")));
    }
    Ok(Matrix { rows, cols: c, data: row_major(&a) })
}

/// `x` as a vector (1-D, of length `len` when given).
pub fn vector(x: &Bound<'_, PyAny>, what: &str, len: Option<usize>) -> PyResult<Vec<f64>> {
    let a = float_array(x, what)?;
    let shape = a.shape().to_vec();
    if shape.len() != 1 {
        return Err(PyValueError::new_err(format!("{what} must be a 1-D array, got shape {shape:?}")));
    }
    if let Some(expected) = len
        && shape[0] != expected
    {
        return Err(PyValueError::new_err(format!("{what} has {} values, expected {expected}", shape[0])));
    }
    Ok(row_major(&a))
}

/// `x` as a float64 array of exactly `shape`, flattened row-major.
pub fn shaped(x: &Bound<'_, PyAny>, what: &str, shape: &[usize]) -> PyResult<Vec<f64>> {
    let a = float_array(x, what)?;
    if a.shape() != shape {
        return Err(PyValueError::new_err(format!("{what} must have shape {shape:?}, got {:?}", a.shape())));
    }
    Ok(row_major(&a))
}

/// Fails with a `ValueError` naming the first non-finite value of `m`.
pub fn finite(m: &Matrix, what: &str) -> PyResult<()> {
    if let Some(i) = mneme_hmm::data::first_non_finite(&m.data) {
        return Err(PyValueError::new_err(format!(
            "{what} has a non-finite value ({}) at row {}, column {}",
            m.data[i],
            i / m.cols.max(1),
            i % m.cols.max(1)
        )));
    }
    Ok(())
}

/// A 1-D float64 array.
pub fn array1<'py>(py: Python<'py>, v: Vec<f64>) -> Bound<'py, PyArray1<f64>> {
    v.into_pyarray(py)
}

/// A 1-D int64 array.
pub fn index_array<'py>(py: Python<'py>, v: impl IntoIterator<Item = usize>) -> Bound<'py, PyArray1<i64>> {
    v.into_iter().map(|x| x as i64).collect::<Vec<_>>().into_pyarray(py)
}

/// A `rows x cols` float64 array from row-major values.
pub fn array2<'py>(py: Python<'py>, v: Vec<f64>, rows: usize, cols: usize) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let a = Array2::from_shape_vec((rows, cols), v).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(a.into_pyarray(py))
}

/// An `a x b x c` float64 array from row-major values.
pub fn array3<'py>(py: Python<'py>, v: Vec<f64>, shape: (usize, usize, usize)) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let a = Array3::from_shape_vec(shape, v).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(a.into_pyarray(py))
}

/// Sequence lengths: `None` means one sequence of `frames`; they must sum to `frames`.
pub fn lengths(lengths: Option<Vec<i64>>, frames: usize) -> PyResult<Vec<usize>> {
    match lengths {
        None => Ok(vec![frames]),
        Some(l) => {
            if l.iter().any(|&v| v <= 0) {
                return Err(PyValueError::new_err(format!("lengths must be positive, got {l:?}")));
            }
            let l: Vec<usize> = l.into_iter().map(|v| v as usize).collect();
            let total: usize = l.iter().sum();
            if total != frames {
                return Err(PyValueError::new_err(format!("lengths sum to {total}, but X has {frames} rows")));
            }
            Ok(l)
        }
    }
}

/// A file-system error as `OSError` with the message of the Rust error.
pub fn os_error(e: impl std::fmt::Display) -> PyErr {
    PyOSError::new_err(e.to_string())
}

/// Any other Rust error as `ValueError` with its message.
pub fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}
