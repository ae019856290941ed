//! The episode store: a dataset is a directory of atomically committed, checksummed episodes —
//! steps in Parquet, camera frames as compressed video with a per-frame index, rewards as
//! versioned tables beside the steps.
//!
//! Owns the on-disk format (`manifest`, `tables`, `video`), writing (`writer`), reading
//! (`reader`), verification (`verify`) and statistics (`stats`). It knows environments only
//! through `crate::spec` and never uses `sim`, `rl` or `cli`. The format is described in
//! `schemas/README.md`; its version is `manifest::FORMAT_VERSION`.

mod card;
mod error;
pub mod manifest;
mod merge;
mod reader;
pub mod stats;
pub mod tables;
mod verify;
pub mod video;
mod writer;

pub use card::{CARD_FILE, write_card};
pub use error::{Result, StoreError};
pub use manifest::{
    CameraConfig, CommitRecord, FORMAT_VERSION, FileEntry, Manifest, Provenance, RewardVersion,
    Shard,
};
pub use merge::{MergeSummary, merge};
pub use reader::{Dataset, EpisodeData, FrameReader, StepRow, Transition};
pub use stats::{FeatureStats, StatsMap};
pub use tables::StepColumns;
pub use verify::{Problem, VerifyReport, verify};
pub use writer::{
    BatchOutcome, DatasetConfig, DatasetWriter, EpisodeMeta, EpisodeWriter, Frame, StepInput,
};
