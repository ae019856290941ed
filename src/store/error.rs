//! The store's typed errors. Every variant names the file, episode or field it is about, so a
//! user reading `error: …` knows what to look at without a backtrace. Messages speak of
//! datasets, episodes and reward versions, never of how a caller spells its options, and put
//! the path last; a command line adds its own `hint:` naming its own flags.

use std::path::{Path, PathBuf};

use super::tables::TableError;
use super::video::VideoError;

/// Anything that can go wrong opening, writing, reading or verifying a dataset.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{context}: {source} ({path})")]
    Io {
        context: String,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A path the dataset lists (or needs) that is a directory, device or FIFO.
    #[error("not a regular file: {path}")]
    NotAFile { path: PathBuf },
    /// The dataset's `.staging` is a file, link or device: no writer can stage an episode.
    #[error(
        "the staging area is not a directory (writers stage episodes there; remove it if nothing else uses it): {path}"
    )]
    StagingNotADirectory { path: PathBuf },
    #[error("no dataset here: {path} has no manifest.json")]
    NotADataset { path: PathBuf },
    #[error("a dataset already exists at {path}")]
    AlreadyExists { path: PathBuf },
    #[error("malformed manifest: {message} ({path})")]
    BadManifest { path: PathBuf, message: String },
    #[error(
        "dataset format version {found} is newer than this hbl reads (up to {supported}) ({path}); hint: upgrade hbl"
    )]
    NewerFormat {
        path: PathBuf,
        found: u32,
        supported: u32,
    },
    /// `holder` is empty or ` (what the lock file says of its holder)`.
    #[error("dataset is being written by another process{holder}: {path}")]
    Locked { path: PathBuf, holder: String },
    #[error("episode {episode}: {message}")]
    BadEpisode { episode: u64, message: String },
    #[error("cannot fetch a file of a remote dataset: {message}: {path}")]
    Fetch { path: PathBuf, message: String },
    #[error("episode {episode}, step {step}: {field} {message}")]
    BadStep {
        episode: u64,
        step: u64,
        field: String,
        message: String,
    },
    /// Rewards under an existing version name that differ from the stored ones, written
    /// without `force`.
    #[error("episode {episode}: reward version {version:?} already holds different rewards")]
    RewardsDiffer { episode: u64, version: String },
    /// The same episode id in two datasets being merged.
    #[error("episode {episode} is in both {first} and {second}")]
    DuplicateEpisode {
        episode: u64,
        first: PathBuf,
        second: PathBuf,
    },
    #[error("episode {episode} not found in {path}")]
    NoSuchEpisode { path: PathBuf, episode: u64 },
    #[error("reward version {name:?} not found for episode {episode}; known: {known}")]
    NoSuchReward {
        episode: u64,
        name: String,
        known: String,
    },
    #[error("camera {name:?} not in this dataset; known: {known}")]
    NoSuchCamera { name: String, known: String },
    #[error("checksum mismatch: {path} has sha256 {actual}, the commit record says {expected}")]
    Checksum {
        path: PathBuf,
        expected: String,
        actual: String,
    },
    #[error("checksum mismatch: {what} of {path} has sha256 {actual}, {listed_in} says {expected}")]
    RangeChecksum {
        path: PathBuf,
        what: String,
        /// Where the expected digest is written: `shard.json` or the commit record.
        listed_in: &'static str,
        expected: String,
        actual: String,
    },
    #[error("size mismatch: {path} is {actual} bytes, the commit record says {expected}")]
    Size {
        path: PathBuf,
        expected: u64,
        actual: u64,
    },
    #[error("parquet: {message} ({path})")]
    Parquet { path: PathBuf, message: String },
    #[error("schema mismatch: {message} ({path})")]
    Schema { path: PathBuf, message: String },
    #[error("invalid dataset configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Video(#[from] VideoError),
}

impl StoreError {
    pub(crate) fn io(
        context: impl Into<String>,
        path: impl Into<PathBuf>,
        source: std::io::Error,
    ) -> Self {
        StoreError::Io {
            context: context.into(),
            path: path.into(),
            source,
        }
    }

    pub(crate) fn parquet(path: impl Into<PathBuf>, e: impl std::fmt::Display) -> Self {
        StoreError::Parquet {
            path: path.into(),
            message: e.to_string(),
        }
    }
}

pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// A table that failed to decode: a schema error when the message is about columns or types,
/// else a Parquet error.
pub(crate) fn schema_or_parquet(path: &Path, e: TableError) -> StoreError {
    if e.0.contains("column") || e.0.contains("expected") {
        StoreError::Schema {
            path: path.to_path_buf(),
            message: e.0,
        }
    } else {
        StoreError::parquet(path, e)
    }
}
