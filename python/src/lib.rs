//! `hbl._hbl`: the Rust half of the `hbl` Python package.
//!
//! It exposes the raw classes that the Python half (`python/hbl/`) wraps: `RawEnv`, one of
//! hbl's registered environments (`hbl::sim::make_env_with`) stepped without the GIL,
//! `RawVecEnv` (`vec_env`), N of them stepped together across rayon threads into batched
//! numpy arrays through the buffer protocol, `RawDataset`, an open episode store
//! (`hbl::store::Dataset`) whose tables leave as Arrow record-batch streams through the Arrow
//! C stream interface (`ArrowStream`, read by `pyarrow.table`) and whose frames are decoded
//! here into `bytearray`s that numpy views without a copy, `RawDatasetWriter` (`writer`), a
//! new dataset that episodes of any environment are written into through hbl's own store
//! writer (`RawEpisodeWriter`, one per episode), and `RawPolicy` (`policy`), a state-mode
//! run's greedy policy acting on state vectors; and `write_reward_version`, which stores the
//! rewards a Python reward function computed as a reward version of a dataset. Spaces, info
//! dictionaries and numpy shapes are the Python half's business; nothing here imports numpy or
//! pyarrow. Errors become Python exceptions whose message names the argument at fault
//! (`error`).

mod dataset;
mod env;
mod error;
mod policy;
mod vec_env;
mod writer;

use pyo3::prelude::*;

/// Seed of episode `episode` of a run seeded `seed`, as `hbl env run --seed` and `hbl record
/// --seed` derive it.
#[pyfunction]
fn episode_seed(seed: u64, episode: u64) -> u64 {
    hbl::env::episode_seed(seed, episode)
}

/// Every registered environment name pattern, as `hbl env list` prints them.
#[pyfunction]
fn environments() -> Vec<&'static str> {
    hbl::sim::ENVIRONMENTS.iter().map(|e| e.name).collect()
}

#[pymodule]
fn _hbl(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("HblError", m.py().get_type::<error::HblError>())?;
    m.add_class::<env::RawEnv>()?;
    m.add_class::<vec_env::RawVecEnv>()?;
    m.add_class::<dataset::RawDataset>()?;
    m.add_class::<dataset::ArrowStream>()?;
    m.add_class::<writer::RawDatasetWriter>()?;
    m.add_class::<writer::RawEpisodeWriter>()?;
    m.add_class::<policy::RawPolicy>()?;
    m.add_function(wrap_pyfunction!(episode_seed, m)?)?;
    m.add_function(wrap_pyfunction!(environments, m)?)?;
    m.add_function(wrap_pyfunction!(writer::write_reward_version, m)?)?;
    Ok(())
}
