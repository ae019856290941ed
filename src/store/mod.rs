//! The episode store: a dataset is a directory of atomically committed, checksummed episodes —
//! steps in Parquet, camera frames as compressed video with a per-frame index, rewards as
//! versioned tables beside the steps.
//!
//! Owns the on-disk format (`manifest`, `tables`, `video`), writing (`writer`, and `rewards`
//! for reward versions added later), reading (`reader`, and `shard` for compacted tables),
//! compaction (`compact`), verification (`verify`) and statistics (`stats`). It knows environments only
//! through `crate::spec` and never uses `sim`, `rl` or `cli`. The format is described in
//! `schemas/README.md`; its version is `manifest::FORMAT_VERSION`.
//!
//! Dependencies among the modules run one way: `error`, `stats`, `video`, `tables` and
//! `manifest` at the bottom; then `shard`, `source`, `reader`, `card`, `writer`, `compact`,
//! `rewards`; `verify` and `merge` on top. None of them uses one listed after it.

mod card;
mod compact;
mod error;
pub mod manifest;
mod merge;
mod ranged;
mod reader;
mod rewards;
mod shard;
mod source;
pub mod stats;
pub mod tables;
mod verify;
pub mod video;
mod writer;

pub use card::{CARD_FILE, write_card};
pub use compact::{
    CompactOptions, CompactSummary, DEFAULT_MAX_SHARD_BYTES, DEFAULT_ROW_GROUP_ROWS, compact,
};
pub use error::{Result, StoreError};
pub use manifest::{
    CameraConfig, ChunkDigests, CommitRecord, CompactedRef, FORMAT_VERSION, FileEntry,
    LOOSE_FORMAT_VERSION, Manifest, Provenance, RewardVersion, Shard, ShardFile, ShardManifest,
    ShardMember,
};
pub use merge::{MergeSummary, merge};
pub use ranged::{PARTIAL_PREFIX, partial_path};
pub use reader::{Dataset, EpisodeData, FrameReader, StepRow, Transition};
pub use rewards::BatchOutcome;
pub use source::{FileSource, register_source};
pub use stats::{FeatureStats, StatsMap};
pub use tables::StepColumns;
pub use verify::{Problem, VerifyReport, verify};
pub use writer::{DatasetConfig, DatasetWriter, EpisodeMeta, EpisodeWriter, Frame, StepInput};
