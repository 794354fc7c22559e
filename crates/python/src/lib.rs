//! Python bindings of mneme: the extension module `mneme._mneme` inside the `mneme` wheel (built
//! by maturin; the Python package in `python/mneme` wraps it with hmmlearn-compatible HMM classes
//! and type stubs). Every entry point takes numpy arrays (any numeric dtype and layout, converted
//! in one copy), releases the GIL for long computations, and turns Rust errors into Python
//! exceptions: `ValueError` for bad values and shapes, `TypeError` for non-numeric arrays,
//! `OSError` for files, `ConnectionError`/`TimeoutError` for the daemon.

mod client;
mod convert;
mod hmm;
mod kinematics;
mod learner;
mod pyjson;
mod segment;
mod storage;

use pyo3::prelude::*;

/// The native half of the `mneme` package.
#[pymodule]
fn _mneme(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<hmm::GaussianModel>()?;
    m.add_class::<hmm::CategoricalModel>()?;
    m.add_function(wrap_pyfunction!(hmm::hmm_distance, m)?)?;
    m.add_class::<kinematics::Robot>()?;
    m.add_class::<kinematics::PyClip>()?;
    m.add_function(wrap_pyfunction!(kinematics::load_deepmimic, m)?)?;
    m.add_class::<segment::Segmenter>()?;
    m.add_class::<learner::Learner>()?;
    m.add_class::<learner::Memory>()?;
    m.add_function(wrap_pyfunction!(storage::read_recording_raw, m)?)?;
    m.add_function(wrap_pyfunction!(storage::write_recording, m)?)?;
    m.add_function(wrap_pyfunction!(storage::inspect, m)?)?;
    m.add_function(wrap_pyfunction!(storage::dtw, m)?)?;
    m.add_class::<client::Client>()?;
    Ok(())
}
