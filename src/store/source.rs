//! File sources: where a reader gets a listed episode file that is not on disk yet — a lazily
//! mirrored dataset (an `s3://` one, whose mirror holds the commit records and whatever files
//! were read so far).
//!
//! A source is registered for a dataset directory (`register_source`) by whoever made the
//! mirror, and `Dataset::open` of that directory picks it up, so that every reader of the store
//! (playback, the state and frame readers) fetches a file the first time it needs it, and only
//! then. The store checks a fetched file against its commit record as it checks any file. A
//! source that reads ranges (`FileSource::fetch_chunks`) also serves parts of a video whose
//! commit record lists chunk digests, for random frame reads (`ranged`). The store knows
//! nothing of where the bytes come from.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use super::error::{Result, StoreError};
use super::manifest::FileEntry;

/// Brings a listed episode file into place.
pub trait FileSource: Send + Sync + std::fmt::Debug {
    /// Writes episode `id`'s file `entry` to `dest` (complete, or not at all), or says why not.
    fn fetch(&self, id: u64, entry: &FileEntry, dest: &Path) -> std::result::Result<(), String>;

    /// The bytes of each run of chunks in `runs` of episode `id`'s file `entry` (which lists
    /// chunk digests), a run's chunks back to back and checked against their digests, or why
    /// not; `None` where this source fetches whole files only. The store checks them again
    /// before it uses them.
    fn fetch_chunks(
        &self,
        id: u64,
        entry: &FileEntry,
        runs: &[std::ops::Range<usize>],
    ) -> Option<std::result::Result<Vec<bytes::Bytes>, String>> {
        let _ = (id, entry, runs);
        None
    }

    /// Whether `fetch_chunks` fetches parts of files.
    fn reads_ranges(&self) -> bool {
        false
    }
}

type Sources = Vec<(PathBuf, Arc<dyn FileSource>)>;

static SOURCES: Mutex<Sources> = Mutex::new(Vec::new());

/// Makes `source` the source of the dataset at `dir` for every later `Dataset::open(dir)`.
pub fn register_source(dir: &Path, source: Arc<dyn FileSource>) {
    let mut sources = SOURCES.lock().unwrap_or_else(|e| e.into_inner());
    sources.retain(|(d, _)| d != dir);
    sources.push((dir.to_path_buf(), source));
}

/// The source registered for `dir`, if any.
pub(crate) fn source_of(dir: &Path) -> Option<Arc<dyn FileSource>> {
    let sources = SOURCES.lock().unwrap_or_else(|e| e.into_inner());
    sources
        .iter()
        .find(|(d, _)| d == dir)
        .map(|(_, s)| Arc::clone(s))
}

/// Fetches `path` (episode `id`'s file `entry`) from `source` when it is not on disk.
pub(crate) fn ensure(
    source: Option<&Arc<dyn FileSource>>,
    id: u64,
    entry: &FileEntry,
    path: &Path,
) -> Result<()> {
    let Some(source) = source else {
        return Ok(());
    };
    if path.exists() {
        return Ok(());
    }
    source
        .fetch(id, entry, path)
        .map_err(|message| StoreError::Fetch {
            path: path.to_path_buf(),
            message,
        })
}
