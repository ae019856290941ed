//! Dataset sharing: turning an hbl dataset into formats other tools open, and back.
//!
//! `lerobot` writes and reads LeRobot v3.0 datasets (Parquet frames with many episodes per
//! file, one concatenated MP4 per camera and file, the `meta/` tables); `mcap` writes one MCAP
//! file with each RGB camera as `foxglove.CompressedVideo` (H.264 Annex B or AV1 temporal units,
//! remuxed, never re-encoded when the stored stream allows), each depth camera as
//! `foxglove.RawImage` `16UC1`, and state, action and reward channels; `depth` is the depth
//! plumbing both share (LeRobot's lossless 12-bit HEVC depth maps and their mapping to stored
//! codes); `minari` writes and reads local Minari datasets (Arrow or Parquet storage, the
//! offline-RL format); `pack` packs a dataset into one `.tar` and unpacks it with every checksum checked.
//! This module uses only `spec` and `store`; it prints nothing (the CLI reports the summaries
//! it returns).

mod bitstream;
pub mod depth;
pub mod lerobot;
pub mod mcap;
pub mod minari;
pub mod pack;
mod protobuf;
mod remux;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::store::video::VideoError;
use crate::store::{CommitRecord, Dataset, StoreError};

pub use lerobot::{
    ImportOptions, ImportSummary, LeRobotOptions, LeRobotSummary, export_lerobot, import_lerobot,
};
pub use mcap::{McapOptions, McapSummary, export_mcap};
pub use minari::{
    DataFormat, MinariImportOptions, MinariImportSummary, MinariOptions, MinariSummary,
    ObservationMode, export_minari, import_minari,
};
pub use pack::{PackSummary, pack, unpack};

/// Anything that can go wrong exporting, importing, packing or unpacking.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Video(#[from] VideoError),
    #[error("{context}: {source} ({path})")]
    Io {
        context: String,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The input is not what it claims to be (a malformed LeRobot dataset, a bad tarball).
    #[error("{message} ({path})")]
    BadInput { path: PathBuf, message: String },
    /// A request that cannot be carried out (unknown reward version, output not empty, ...).
    #[error("{0}")]
    Plan(String),
    /// An item of an episode list that is neither an id nor a range `A-B` with `A <= B`.
    #[error("{part:?} is not an episode id or a range A-B")]
    BadEpisodeList { part: String },
    /// A range of an episode list that holds no episode of the dataset.
    #[error("episode range {part} holds no episode of {path}")]
    EmptyEpisodeRange { part: String, path: PathBuf },
    /// The reward version to export is not stored for an episode.
    #[error("reward version {reward:?} is missing from episode {episode} (it has: {has})")]
    RewardMissing {
        reward: String,
        episode: u64,
        has: String,
    },
    #[error("ffmpeg: {context}: {message} ({path})")]
    Ffmpeg {
        path: PathBuf,
        context: String,
        message: String,
    },
    #[error("parquet: {message} ({path})")]
    Parquet { path: PathBuf, message: String },
    #[error("mcap: {message} ({path})")]
    Mcap { path: PathBuf, message: String },
}

pub type Result<T, E = ExportError> = std::result::Result<T, E>;

impl ExportError {
    pub(crate) fn io(
        context: impl Into<String>,
        path: impl Into<PathBuf>,
        source: std::io::Error,
    ) -> Self {
        ExportError::Io {
            context: context.into(),
            path: path.into(),
            source,
        }
    }

    pub(crate) fn bad(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        ExportError::BadInput {
            path: path.into(),
            message: message.into(),
        }
    }

    pub(crate) fn parquet(path: impl Into<PathBuf>, e: impl std::fmt::Display) -> Self {
        ExportError::Parquet {
            path: path.into(),
            message: e.to_string(),
        }
    }

    pub(crate) fn ffmpeg(
        path: impl Into<PathBuf>,
        context: impl Into<String>,
        e: impl std::fmt::Display,
    ) -> Self {
        ExportError::Ffmpeg {
            path: path.into(),
            context: context.into(),
            message: e.to_string(),
        }
    }
}

/// Where an hbl field went in a format that has no place for it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct FieldNote {
    /// The hbl field (`sim_state`, `truncated`, `final observation`, ...).
    pub field: String,
    /// Where it is in the output.
    pub placement: String,
}

/// Refuses to export a dataset that fails verification, naming the first problem.
pub(crate) fn require_verified(dir: &Path) -> Result<()> {
    let report = crate::store::verify(dir)?;
    if let Some(p) = report.problems.first() {
        return Err(ExportError::Plan(format!(
            "{} fails verification ({} problems, first: {}: {}); hint: run hbl store verify on it",
            dir.display(),
            report.problems.len(),
            p.path.display(),
            p.message
        )));
    }
    Ok(())
}

/// Opens a verified dataset for export with the episodes to export (all, or the listed ones),
/// refusing an export of no episode.
pub(crate) fn open_episodes(
    src: &Path,
    only: Option<&EpisodeList>,
) -> Result<(crate::store::Dataset, Vec<crate::store::CommitRecord>)> {
    require_verified(src)?;
    let ds = crate::store::Dataset::open(src)?;
    let episodes = select_episodes(&ds, only)?;
    if episodes.is_empty() {
        return Err(ExportError::Plan(format!(
            "{} has no episodes to export",
            src.display()
        )));
    }
    Ok((ds, episodes))
}

/// The stored bytes an export is compared with: the whole dataset's (shard tables of a
/// compacted dataset included) when every episode is exported, else the chosen episodes' own
/// files.
pub(crate) fn exported_bytes(
    ds: &crate::store::Dataset,
    episodes: &[crate::store::CommitRecord],
) -> Result<u64> {
    if episodes.len() == ds.episodes().len() {
        return Ok(ds.stored_bytes()?);
    }
    Ok(episodes
        .iter()
        .flat_map(|e| e.files.iter())
        .map(|f| f.size_bytes)
        .sum())
}

/// A name of `[a-z0-9_]+` for a foreign key (`observation.images.top` → `observation_images_top`).
pub(crate) fn field_name(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect();
    let s = s.trim_matches('_').to_string();
    if s.is_empty() { "x".into() } else { s }
}

/// Refuses an export whose reward version some episode lacks, naming the first.
pub(crate) fn require_reward(episodes: &[crate::store::CommitRecord], reward: &str) -> Result<()> {
    match episodes.iter().find(|e| !e.returns.contains_key(reward)) {
        Some(e) => Err(ExportError::RewardMissing {
            reward: reward.to_string(),
            episode: e.episode_id,
            has: e.returns.keys().cloned().collect::<Vec<_>>().join(", "),
        }),
        None => Ok(()),
    }
}

/// Creates `dir` for output: it must not exist or be empty. Returns whether it was created (so
/// a failed run removes only what it made).
pub(crate) fn create_output_dir(dir: &Path) -> Result<bool> {
    match std::fs::read_dir(dir) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                return Err(ExportError::Plan(format!(
                    "{} exists and is not empty; hint: choose a new directory",
                    dir.display()
                )));
            }
            Ok(false)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(dir)
                .map_err(|e| ExportError::io("creating the output directory", dir, e))?;
            Ok(true)
        }
        Err(e) => Err(ExportError::io("opening the output directory", dir, e)),
    }
}

/// Removes what a failed run wrote into `dir` (all of it: the directory was empty before).
pub(crate) fn clean_output_dir(dir: &Path, created: bool) {
    let result = if created {
        std::fs::remove_dir_all(dir)
    } else {
        std::fs::read_dir(dir).and_then(|entries| {
            for entry in entries.flatten() {
                let p = entry.path();
                if p.is_dir() {
                    std::fs::remove_dir_all(&p)?
                } else {
                    std::fs::remove_file(&p)?
                }
            }
            Ok(())
        })
    };
    if let Err(e) = result {
        tracing::warn!(path = %dir.display(), error = %e, "could not remove the output of a failed run");
    }
}

/// Episode ids as a command line lists them (`0,3,5-9`): single ids, each of which must be
/// in the dataset, and inclusive ranges, which select the episodes present in them. A range is
/// never expanded before it meets a dataset, so `0-18446744073709551615` costs nothing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeList {
    parts: Vec<EpisodePart>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum EpisodePart {
    Id(u64),
    /// `first..=last`, as written.
    Range {
        first: u64,
        last: u64,
        text: String,
    },
}

/// Parses `0,3,5-9`: ids and inclusive ranges `A-B` with `A <= B`.
pub fn parse_episode_list(text: &str) -> Result<EpisodeList> {
    let mut parts = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || ExportError::BadEpisodeList {
            part: part.to_string(),
        };
        match part.split_once('-') {
            Some((a, b)) => {
                let (first, last): (u64, u64) = (
                    a.trim().parse().map_err(|_| bad())?,
                    b.trim().parse().map_err(|_| bad())?,
                );
                if last < first {
                    return Err(bad());
                }
                parts.push(EpisodePart::Range {
                    first,
                    last,
                    text: part.to_string(),
                });
            }
            None => parts.push(EpisodePart::Id(part.parse().map_err(|_| bad())?)),
        }
    }
    Ok(EpisodeList { parts })
}

impl EpisodeList {
    /// The listed episodes of `ds`, in id order, each once: a listed id must be there (else
    /// `StoreError::NoSuchEpisode`), a range must hold at least one episode.
    pub fn resolve<'a>(&self, ds: &'a Dataset) -> Result<Vec<&'a CommitRecord>> {
        let all = ds.episodes();
        let mut picked = BTreeSet::new();
        for part in &self.parts {
            match part {
                EpisodePart::Id(id) => {
                    ds.episode(*id)?;
                    picked.insert(*id);
                }
                EpisodePart::Range { first, last, text } => {
                    let from = all.partition_point(|e| e.episode_id < *first);
                    let to = all.partition_point(|e| e.episode_id <= *last);
                    if from >= to {
                        return Err(ExportError::EmptyEpisodeRange {
                            part: text.clone(),
                            path: ds.dir().to_path_buf(),
                        });
                    }
                    picked.extend(all[from..to].iter().map(|e| e.episode_id));
                }
            }
        }
        picked.into_iter().map(|id| Ok(ds.episode(id)?)).collect()
    }
}

/// The episodes to export: all, or the listed ones.
pub(crate) fn select_episodes(
    ds: &Dataset,
    only: Option<&EpisodeList>,
) -> Result<Vec<CommitRecord>> {
    match only {
        None => Ok(ds.episodes().to_vec()),
        Some(list) => Ok(list.resolve(ds)?.into_iter().cloned().collect()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_lists_parse_without_expanding_ranges() {
        let list = parse_episode_list("0,3,5-7").unwrap();
        assert_eq!(list.parts.len(), 3);
        assert_eq!(
            list.parts[2],
            EpisodePart::Range {
                first: 5,
                last: 7,
                text: "5-7".into()
            }
        );
        let huge = parse_episode_list("0-18446744073709551615").unwrap();
        assert_eq!(huge.parts.len(), 1, "a range stays one part");
        for bad in ["7-5", "x", "1-x", "-3"] {
            match parse_episode_list(bad) {
                Err(ExportError::BadEpisodeList { part }) => assert_eq!(part, bad),
                other => panic!("{bad}: {other:?}"),
            }
        }
    }
}
