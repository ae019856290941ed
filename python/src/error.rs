//! Python exceptions for hbl's typed errors: bad arguments become `ValueError`, calls in the
//! wrong state `RuntimeError`, everything else (I/O, a damaged dataset, a simulator failure)
//! `hbl.HblError`. Each message starts with the argument or call it concerns, then hbl's own
//! message (which names paths last, as hbl's errors do).

use hbl::env::EnvError;
use hbl::store::StoreError;
use pyo3::PyErr;
use pyo3::exceptions::{PyRuntimeError, PyValueError};

pyo3::create_exception!(
    _hbl,
    HblError,
    pyo3::exceptions::PyException,
    "An hbl failure that is not a bad argument: I/O, a damaged dataset, a simulator error."
);

/// An environment error, for the argument or call `context` (e.g. `make(cameras=...)`).
pub fn env_error(context: &str, e: &EnvError) -> PyErr {
    let message = format!("{context}: {e}");
    match e {
        EnvError::UnknownEnv { .. }
        | EnvError::UnknownPolicy { .. }
        | EnvError::UnknownReward { .. }
        | EnvError::ActionOutOfRange { .. }
        | EnvError::MissingCamera { .. }
        | EnvError::UnknownCameraStack { .. }
        | EnvError::UnknownCamera { .. }
        | EnvError::InvalidOption(_) => PyValueError::new_err(message),
        EnvError::NeedsReset => PyRuntimeError::new_err(message),
        _ => HblError::new_err(message),
    }
}

/// A store error, for the argument or call `context` (e.g. `Dataset.steps(episode=3)`).
pub fn store_error(context: &str, e: &StoreError) -> PyErr {
    let message = format!("{context}: {e}");
    match e {
        StoreError::NoSuchEpisode { .. }
        | StoreError::NoSuchCamera { .. }
        | StoreError::NoSuchReward { .. }
        | StoreError::NotADataset { .. } => PyValueError::new_err(message),
        _ => HblError::new_err(message),
    }
}

/// A bad argument found here rather than in hbl.
pub fn value_error(context: &str, message: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(format!("{context}: {message}"))
}

/// An internal failure (a poisoned lock, an Arrow error building a table).
pub fn internal(context: &str, message: impl std::fmt::Display) -> PyErr {
    HblError::new_err(format!("{context}: {message}"))
}
