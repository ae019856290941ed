//! Reading a dataset: open it, list its episodes, read an episode's steps (as Arrow record
//! batches, as columns, as typed rows, or only the observations), its reward versions, its
//! transitions, and its camera frames sequentially or by frame number.
//!
//! Readers take no lock and see only committed episodes. A loose episode's Parquet file is read
//! whole into memory (one episode's worth), checked against the SHA-256 in its commit record,
//! and decoded from there, so a flipped bit is an error, never silently different data. A
//! compacted episode's rows are read from its shard the same way, one row group checked against
//! its SHA-256 in `shard.json` (see `shard`). Every method serves loose and compacted episodes
//! alike. Memory is bounded by one episode plus a bounded cache of shard footers, whatever the
//! dataset's length.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_schema::SchemaRef;
use bytes::Bytes;
use rayon::prelude::*;

use super::error::{Result, StoreError, schema_or_parquet};
use super::manifest::{self, COMMIT_FILE, CameraConfig, CommitRecord, Manifest};
use super::ranged::{self, PartialFile};
use super::shard::{ShardCache, ShardHandle};
use super::source::{self, FileSource};
use super::stats::{StatsMap, merge_maps};
use super::tables::{self, StepColumns, col};
use super::video::{FrameIndexEntry, VideoError, VideoReader};

/// An open dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    dir: PathBuf,
    manifest: Manifest,
    episodes: Vec<CommitRecord>,
    damaged: Vec<(PathBuf, String)>,
    /// Shards read so far (shared by clones).
    shards: Arc<ShardCache>,
    /// Where listed files not on disk come from (a lazily mirrored remote dataset).
    source: Option<Arc<dyn FileSource>>,
    /// The step-table schema of the manifest's environment, built once: an episode read
    /// otherwise spent a fifth of its time building it (many small allocations).
    steps_schema: SchemaRef,
}

/// A table of an episode, wherever it is stored.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Table<'a> {
    Steps,
    /// A reward version, by name.
    Reward(&'a str),
    /// A camera's frame index, by camera name.
    FrameIndex(&'a str),
}

/// One step-table row, typed.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRow {
    pub step_index: u32,
    pub time_ns: i64,
    pub is_first: bool,
    pub is_last: bool,
    pub terminated: bool,
    pub truncated: bool,
    /// The action taken from this observation; `None` on the last row.
    pub action_index: Option<u32>,
    pub action: Option<Vec<f64>>,
    pub observation: Vec<f32>,
    pub sim_state: Vec<f64>,
}

/// One transition `(s, a, r, s', terminated, truncated)` of an episode, borrowed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition<'a> {
    pub episode_id: u64,
    pub step_index: u32,
    pub observation: &'a [f32],
    pub action_index: u32,
    pub action: &'a [f64],
    pub reward: f64,
    pub next_observation: &'a [f32],
    /// The episode ended in a terminal state here (bootstrap masked).
    pub terminated: bool,
    /// The episode was cut here (time limit): bootstrap from `next_observation`.
    pub truncated: bool,
    pub sim_state: &'a [f64],
    pub next_sim_state: &'a [f64],
}

/// An episode's steps and one reward version, loaded.
#[derive(Debug, Clone)]
pub struct EpisodeData {
    pub state_dim: usize,
    pub action_dim: usize,
    pub sim_state_len: usize,
    pub steps: StepColumns,
    pub rewards: Vec<f64>,
}

impl EpisodeData {
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// The transitions in step order.
    pub fn transitions(&self) -> impl Iterator<Item = Transition<'_>> + '_ {
        let (s, a, w) = (self.state_dim, self.action_dim, self.sim_state_len);
        let t = self.len();
        (0..t).map(move |k| Transition {
            episode_id: self.steps.episode_id,
            step_index: k as u32,
            observation: &self.steps.observation[k * s..(k + 1) * s],
            action_index: self.steps.action_index[k].unwrap_or(0),
            action: &self.steps.action[k * a..(k + 1) * a],
            reward: self.rewards[k],
            next_observation: &self.steps.observation[(k + 1) * s..(k + 2) * s],
            terminated: k + 1 == t && self.steps.terminated,
            truncated: k + 1 == t && self.steps.truncated,
            sim_state: &self.steps.sim_state[k * w..(k + 1) * w],
            next_sim_state: &self.steps.sim_state[(k + 1) * w..(k + 2) * w],
        })
    }
}

impl Dataset {
    /// Opens a dataset directory. Episodes whose commit record cannot be read are listed in
    /// `damaged()` (and reported by `verify`) rather than failing the whole dataset.
    pub fn open(dir: &Path) -> Result<Self> {
        let manifest = manifest::read_manifest(dir)?;
        let deleted = manifest::read_tombstones(dir)?;
        let episodes_dir = manifest::episodes_dir(dir);
        let mut names: Vec<(u64, PathBuf)> = Vec::new();
        let mut damaged = Vec::new();
        let entries = match fs::read_dir(&episodes_dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(Dataset {
                    dir: dir.to_path_buf(),
                    steps_schema: tables::steps_schema(&manifest.env),
                    manifest,
                    episodes: vec![],
                    damaged: vec![],
                    shards: Arc::new(ShardCache::new(dir)),
                    source: source::source_of(dir),
                });
            }
            Err(e) => return Err(StoreError::io("listing episodes", &episodes_dir, e)),
        };
        for entry in entries {
            let entry = entry.map_err(|e| StoreError::io("listing episodes", &episodes_dir, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            match manifest::parse_episode_dir_name(&name) {
                Some(id) if deleted.contains(&id) => {}
                Some(id) => names.push((id, entry.path())),
                None => damaged.push((
                    entry.path(),
                    "not an episode directory (expected ep-NNNNNNNNNNNN)".to_string(),
                )),
            }
        }
        names.sort();
        let mut episodes = Vec::with_capacity(names.len());
        // Commit records are many small files: read them in parallel, keep them in id order.
        let read: Vec<(u64, PathBuf, Result<CommitRecord>)> = names
            .into_par_iter()
            .map(|(id, path)| {
                let r = manifest::read_commit(&path.join(COMMIT_FILE));
                (id, path, r)
            })
            .collect();
        for (id, path, read) in read {
            match read {
                Ok(r) if r.episode_id == id => episodes.push(r),
                Ok(r) => damaged.push((
                    path,
                    format!(
                        "commit record says episode {}, directory says {id}",
                        r.episode_id
                    ),
                )),
                Err(e) => {
                    tracing::warn!(episode = id, error = %e, "skipping an episode whose commit record cannot be read");
                    damaged.push((path.join(COMMIT_FILE), e.to_string()));
                }
            }
        }
        // A compacted episode's reward versions are its shard's.
        let shards = Arc::new(ShardCache::new(dir));
        let mut complete = Vec::with_capacity(episodes.len());
        for mut record in episodes {
            match fill_from_shard(&shards, &mut record) {
                Ok(()) => complete.push(record),
                Err(e) => {
                    tracing::warn!(episode = record.episode_id, error = %e, "skipping an episode whose shard cannot be read");
                    damaged.push((
                        manifest::episodes_dir(dir)
                            .join(manifest::episode_dir_name(record.episode_id))
                            .join(COMMIT_FILE),
                        e.to_string(),
                    ));
                }
            }
        }
        Ok(Dataset {
            dir: dir.to_path_buf(),
            steps_schema: tables::steps_schema(&manifest.env),
            manifest,
            episodes: complete,
            damaged,
            shards,
            source: source::source_of(dir),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The episode table, sorted by id.
    pub fn episodes(&self) -> &[CommitRecord] {
        &self.episodes
    }

    /// Adds an episode committed after this dataset was opened (by a writer of the same
    /// directory, e.g. live episodes recorded during `replay-train --record`), keeping the
    /// table sorted; an id already listed is replaced.
    pub fn add_committed(&mut self, mut record: CommitRecord) {
        if let Err(e) = fill_from_shard(&self.shards, &mut record) {
            tracing::warn!(episode = record.episode_id, error = %e, "an added episode's shard cannot be read");
        }
        match self
            .episodes
            .binary_search_by_key(&record.episode_id, |e| e.episode_id)
        {
            Ok(i) => self.episodes[i] = record,
            Err(i) => self.episodes.insert(i, record),
        }
    }

    /// Episodes found on disk whose commit record is unreadable, with the reason.
    pub fn damaged(&self) -> &[(PathBuf, String)] {
        &self.damaged
    }

    /// Total number of transitions over all episodes.
    pub fn total_steps(&self) -> u64 {
        self.episodes.iter().map(|e| u64::from(e.length)).sum()
    }

    pub fn episode(&self, id: u64) -> Result<&CommitRecord> {
        self.episodes
            .binary_search_by_key(&id, |e| e.episode_id)
            .map(|i| &self.episodes[i])
            .map_err(|_| StoreError::NoSuchEpisode {
                path: self.dir.clone(),
                episode: id,
            })
    }

    pub fn episode_dir(&self, id: u64) -> PathBuf {
        manifest::episodes_dir(&self.dir).join(manifest::episode_dir_name(id))
    }

    /// The shard directories (relative to the dataset, `shards/shard-000003`) that hold the
    /// tables of listed episodes, once each, in name order.
    pub fn shard_dirs(&self) -> Vec<String> {
        let names: BTreeSet<&str> = self
            .episodes
            .iter()
            .filter_map(|e| e.compacted.as_ref().map(|c| c.shard.as_str()))
            .collect();
        names
            .into_iter()
            .map(|n| format!("{}/{n}", manifest::SHARDS_DIR))
            .collect()
    }

    /// Every file of the shards that hold listed episodes, relative to the dataset directory
    /// (each shard's `shard.json` first, then its tables): what a copy of the dataset needs
    /// besides the manifest, tombstones and episode directories.
    pub fn shard_files(&self) -> Result<Vec<String>> {
        let mut out = Vec::new();
        for rel in self.shard_dirs() {
            let name = rel.rsplit('/').next().unwrap_or_default();
            let handle = self.shards.handle(name)?;
            out.push(format!("{rel}/{}", manifest::SHARD_FILE));
            for f in &handle.manifest().files {
                out.push(format!("{rel}/{}", f.name));
            }
        }
        Ok(out)
    }

    /// Bytes stored for the listed episodes: their files, and every file of their shards
    /// (rows of deleted members included).
    pub fn stored_bytes(&self) -> Result<u64> {
        let mut bytes: u64 = self
            .episodes
            .iter()
            .flat_map(|e| e.files.iter())
            .map(|f| f.size_bytes)
            .sum();
        for rel in self.shard_files()? {
            let path = self.dir.join(&rel);
            bytes += fs::metadata(&path)
                .map_err(|e| StoreError::io("reading a shard file's size", &path, e))?
                .len();
        }
        Ok(bytes)
    }

    /// One of the episode's tables as Arrow batches, checked; only `columns` if given.
    pub(crate) fn table_batches(
        &self,
        id: u64,
        table: Table<'_>,
        columns: Option<&[&str]>,
    ) -> Result<(PathBuf, Vec<RecordBatch>)> {
        let record = self.episode(id)?;
        let Some(c) = &record.compacted else {
            let (name, schema) = match table {
                Table::Steps => (
                    manifest::steps_file().to_string(),
                    self.steps_schema.clone(),
                ),
                Table::Reward(v) => (manifest::reward_file(v), tables::reward_schema()),
                Table::FrameIndex(cam) => (
                    manifest::frame_index_file(cam),
                    tables::frame_index_schema(),
                ),
            };
            let path = self.episode_dir(id).join(&name);
            let entry = record.file(&name).ok_or_else(|| StoreError::BadEpisode {
                episode: id,
                message: format!("commit record lists no file {name}"),
            })?;
            source::ensure(self.source.as_ref(), id, entry, &path)?;
            let bytes = Bytes::from(manifest::read_checked(&path, entry)?);
            let batches = tables::read_batches(bytes, &schema, columns)
                .map_err(|e| schema_or_parquet(&path, e))?;
            return Ok((path, batches));
        };
        let read = |handle: &ShardHandle| -> Result<(PathBuf, Vec<RecordBatch>)> {
            let shard = handle.manifest();
            let bad = |message: String| StoreError::BadEpisode {
                episode: id,
                message,
            };
            let member = shard
                .member(id)
                .ok_or_else(|| bad(format!("shard {} does not list this episode", c.shard)))?;
            let m = &shard.episodes[member];
            if m.row_offset != c.row_offset
                || m.rows != c.rows
                || c.rows != u64::from(record.length) + 1
            {
                return Err(bad(format!(
                    "commit record says rows {}+{} of shard {}, shard.json says {}+{} ({} steps)",
                    c.row_offset, c.rows, c.shard, m.row_offset, m.rows, record.length
                )));
            }
            let frame_index_file;
            let (name, schema): (&str, SchemaRef) = match table {
                Table::Steps => (manifest::steps_file(), self.steps_schema.clone()),
                Table::Reward(v) => (
                    shard
                        .rewards
                        .get(v)
                        .filter(|_| shard.has_reward(member, v))
                        .map(|r| r.file.as_str())
                        .ok_or_else(|| {
                            bad(format!(
                                "shard {} holds no reward version {v:?} for it",
                                c.shard
                            ))
                        })?,
                    tables::reward_schema(),
                ),
                Table::FrameIndex(cam) => {
                    frame_index_file = manifest::frame_index_file(cam);
                    (
                        frame_index_file.as_str(),
                        tables::shard_frame_index_schema(),
                    )
                }
            };
            let (path, batches) = handle.read(name, &schema, member, columns)?;
            if let Table::FrameIndex(_) = table {
                tables::check_episode_id(&batches, id)
                    .map_err(|e| StoreError::parquet(&path, e))?;
            }
            Ok((path, batches))
        };
        match read(self.shards.handle(&c.shard)?.as_ref()) {
            Ok(r) => Ok(r),
            Err(first) => {
                // The cached shard.json may be older than the commit record (a reward version
                // added since): reread it once before giving up.
                tracing::debug!(episode = id, error = %first, "shard read failed; rereading shard.json");
                self.shards.invalidate(&c.shard);
                read(self.shards.handle(&c.shard)?.as_ref())
            }
        }
    }

    /// Brings every loose episode's step table and its reward table `version` (where it has
    /// one) onto disk, checked, where the dataset's source fetches files (a lazy mirror), so
    /// that readers of the files themselves (SQL) find them; videos stay where they are. The
    /// number of files fetched.
    pub fn fetch_tables(&self, version: &str) -> Result<usize> {
        let Some(source) = self.source.as_ref() else {
            return Ok(0);
        };
        let reward = manifest::reward_file(version);
        let wanted: Vec<(u64, &manifest::FileEntry)> = self
            .episodes
            .iter()
            .filter(|r| r.compacted.is_none())
            .flat_map(|r| {
                [manifest::steps_file(), reward.as_str()]
                    .into_iter()
                    .filter_map(|name| r.file(name).map(|f| (r.episode_id, f)))
            })
            .filter(|(id, f)| !self.episode_dir(*id).join(&f.name).exists())
            .collect();
        wanted.par_iter().try_for_each(|&(id, entry)| {
            let path = self.episode_dir(id).join(&entry.name);
            source::ensure(Some(source), id, entry, &path)?;
            manifest::check_file(&path, entry)
        })?;
        Ok(wanted.len())
    }

    /// The episode's step table as Arrow record batches.
    pub fn read_steps(&self, id: u64) -> Result<Vec<RecordBatch>> {
        Ok(self.table_batches(id, Table::Steps, None)?.1)
    }

    /// The episode's step table as columns.
    pub fn read_step_columns(&self, id: u64) -> Result<StepColumns> {
        let (path, batches) = self.table_batches(id, Table::Steps, None)?;
        let cols = tables::decode_steps(&self.manifest.env, &batches)
            .map_err(|e| StoreError::parquet(&path, e))?;
        let record = self.episode(id)?;
        if cols.rows() != record.length as usize + 1 || cols.episode_id != id {
            return Err(StoreError::BadEpisode {
                episode: id,
                message: format!(
                    "step table has {} rows of episode {}, the commit record says {} rows of episode {id}",
                    cols.rows(),
                    cols.episode_id,
                    u64::from(record.length) + 1
                ),
            });
        }
        Ok(cols)
    }

    /// The episode's step table as typed rows.
    pub fn read_step_rows(&self, id: u64) -> Result<Vec<StepRow>> {
        let c = self.read_step_columns(id)?;
        let env = &self.manifest.env;
        let (s, a, w) = (
            env.state_dim as usize,
            env.action.dim(),
            env.sim_state_len(),
        );
        let n = c.rows();
        Ok((0..n)
            .map(|k| StepRow {
                step_index: k as u32,
                time_ns: c.time_ns[k],
                is_first: k == 0,
                is_last: k + 1 == n,
                terminated: k + 1 == n && c.terminated,
                truncated: k + 1 == n && c.truncated,
                action_index: c.action_index[k],
                action: c.action_index[k].map(|_| c.action[k * a..(k + 1) * a].to_vec()),
                observation: c.observation[k * s..(k + 1) * s].to_vec(),
                sim_state: c.sim_state[k * w..(k + 1) * w].to_vec(),
            })
            .collect())
    }

    /// Appends the episode's observations (`(length + 1) × state_dim` floats) to `out`,
    /// reading only that column.
    pub fn read_observations(&self, id: u64, out: &mut Vec<f32>) -> Result<()> {
        let (path, batches) = self.table_batches(id, Table::Steps, Some(&[col::OBSERVATION]))?;
        tables::decode_observations(&self.manifest.env, &batches, out)
            .map_err(|e| StoreError::parquet(&path, e))
    }

    /// The rewards of one version for each of the episode's transitions.
    pub fn read_rewards(&self, id: u64, version: &str) -> Result<Vec<f64>> {
        let record = self.episode(id)?;
        let name = manifest::reward_file(version);
        let listed = match &record.compacted {
            None => record.file(&name).is_some(),
            Some(_) => record.returns.contains_key(version),
        };
        if !listed {
            return Err(StoreError::NoSuchReward {
                episode: id,
                name: version.into(),
                known: record
                    .returns
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        }
        let (path, batches) = self.table_batches(id, Table::Reward(version), None)?;
        tables::decode_rewards(&batches, id, record.length as usize + 1)
            .map_err(|e| StoreError::parquet(&path, e))
    }

    /// An episode's steps with one reward version, ready to iterate as transitions.
    pub fn load_episode(&self, id: u64, reward_version: &str) -> Result<EpisodeData> {
        let env = &self.manifest.env;
        Ok(EpisodeData {
            state_dim: env.state_dim as usize,
            action_dim: env.action.dim(),
            sim_state_len: env.sim_state_len(),
            steps: self.read_step_columns(id)?,
            rewards: self.read_rewards(id, reward_version)?,
        })
    }

    /// The camera's configuration, or an error listing the cameras there are.
    pub fn camera(&self, name: &str) -> Result<&CameraConfig> {
        self.manifest
            .cameras
            .iter()
            .find(|c| c.spec.name == name)
            .ok_or_else(|| StoreError::NoSuchCamera {
                name: name.into(),
                known: self
                    .manifest
                    .cameras
                    .iter()
                    .map(|c| c.spec.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// The per-frame index of one camera of one episode.
    pub fn frame_index(&self, id: u64, camera: &str) -> Result<Vec<FrameIndexEntry>> {
        self.camera(camera)?;
        let (path, batches) = self.table_batches(id, Table::FrameIndex(camera), None)?;
        let index =
            tables::decode_frame_index(&batches).map_err(|e| StoreError::parquet(&path, e))?;
        let record = self.episode(id)?;
        if index.len() != record.length as usize + 1 {
            return Err(StoreError::BadEpisode {
                episode: id,
                message: format!(
                    "camera {camera} has {} frames for {} steps",
                    index.len(),
                    u64::from(record.length) + 1
                ),
            });
        }
        Ok(index)
    }

    /// Opens one camera of one episode for decoding, after checking its video's checksum.
    pub fn frames(&self, id: u64, camera: &str) -> Result<FrameReader> {
        let cam = self.camera(camera)?.clone();
        let index = self.frame_index(id, camera)?;
        let name = manifest::video_file(camera, cam.profile.file_extension());
        let record = self.episode(id)?;
        let entry = record.file(&name).ok_or_else(|| StoreError::BadEpisode {
            episode: id,
            message: format!("commit record lists no file {name}"),
        })?;
        let path = self.episode_dir(id).join(&name);
        if let Some(source) = self.source.as_ref().filter(|_| !path.exists())
            && let Some(partial) = PartialFile::open(source, id, entry, &path)?
        {
            let mut reader = FrameReader::new(id, None, index, cam);
            reader.partial = Some(partial);
            return Ok(reader);
        }
        source::ensure(self.source.as_ref(), id, entry, &path)?;
        manifest::check_file(&path, entry)?;
        let reader = VideoReader::open(&path, &cam.spec)?;
        Ok(FrameReader::new(id, Some(reader), index, cam))
    }

    /// Statistics of every feature over all episodes, merged in id order.
    pub fn stats(&self) -> StatsMap {
        let mut out = StatsMap::new();
        for e in &self.episodes {
            merge_maps(&mut out, &e.stats);
        }
        out
    }

    /// Reward versions present in every episode.
    pub fn common_reward_versions(&self) -> BTreeSet<String> {
        let mut it = self.episodes.iter();
        let Some(first) = it.next() else {
            return BTreeSet::new();
        };
        let mut set: BTreeSet<String> = first.returns.keys().cloned().collect();
        for e in it {
            set.retain(|k| e.returns.contains_key(k));
        }
        set
    }
}

/// Fills a compacted episode's returns and reward statistics from its shard.
fn fill_from_shard(shards: &ShardCache, record: &mut CommitRecord) -> Result<()> {
    let Some(c) = &record.compacted else {
        return Ok(());
    };
    let handle = shards.handle(&c.shard)?;
    let shard = handle.manifest();
    let member = shard
        .member(record.episode_id)
        .ok_or_else(|| StoreError::BadEpisode {
            episode: record.episode_id,
            message: format!("compacted into shard {}, which does not list it", c.shard),
        })?;
    shard.fill_rewards(member, record);
    Ok(())
}

/// A `FrameReader` without a decoder, which opening one always gives it.
fn no_decoder(episode: u64, camera: &str) -> StoreError {
    StoreError::BadEpisode {
        episode,
        message: format!("camera {camera}: no decoder was opened"),
    }
}

/// Decodes one camera of one episode: sequentially (the playback path) or frame `k` directly.
///
/// A video of a lazily mirrored dataset that is not on disk yet is read in parts where it can be
/// (`ranged`): a frame read by number fetches the container's head and tail and its GOP,
/// `prefetch` what the frames about to be read need in one go (a range request per run of
/// missing chunks, at once), and a sequential read from the start the rest of the file.
pub struct FrameReader {
    episode: u64,
    /// `None` until the first read of a video read in parts.
    reader: Option<VideoReader>,
    index: Vec<FrameIndexEntry>,
    camera: CameraConfig,
    /// The partial copy being read, until it is complete.
    partial: Option<PartialFile>,
    /// The last frame returned.
    last: Option<u32>,
}

impl FrameReader {
    fn new(
        episode: u64,
        reader: Option<VideoReader>,
        index: Vec<FrameIndexEntry>,
        camera: CameraConfig,
    ) -> Self {
        Self {
            episode,
            reader,
            index,
            camera,
            partial: None,
            last: None,
        }
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    pub fn camera(&self) -> &CameraConfig {
        &self.camera
    }

    pub fn index(&self) -> &[FrameIndexEntry] {
        &self.index
    }

    /// Fetches in one go, where the video is read in parts, what reading frames `frames` needs
    /// (nothing otherwise).
    pub fn prefetch(&mut self, frames: std::ops::Range<u32>) -> Result<()> {
        self.make_present(frames.start as usize..frames.end as usize)
    }

    /// Decodes the next frame as RGB24 into `out`; false after the last frame.
    pub fn next_rgb(&mut self, out: &mut [u8]) -> Result<bool> {
        if self.partial.is_some() {
            return self.next_in_parts(|r, k| r.read_rgb(k, out));
        }
        let got = self.reader()?.next_rgb(out)?;
        self.advance(got);
        Ok(got)
    }

    /// Decodes the next depth frame (millimetres) into `out`; false after the last frame.
    pub fn next_depth(&mut self, out: &mut [f32]) -> Result<bool> {
        if self.partial.is_some() {
            return self.next_in_parts(|r, k| r.read_depth(k, out));
        }
        let got = self.reader()?.next_depth(out)?;
        self.advance(got);
        Ok(got)
    }

    /// Decodes frame `k` as RGB24 into `out`.
    pub fn read_rgb(&mut self, k: u32, out: &mut [u8]) -> Result<()> {
        self.read_with(k, |r, index| r.read_frame_rgb(index, k, out))
    }

    /// Decodes depth frame `k` (millimetres) into `out`.
    pub fn read_depth(&mut self, k: u32, out: &mut [f32]) -> Result<()> {
        self.read_with(k, |r, index| r.read_frame_depth(index, k, out))
    }

    /// The decoder: of the whole file, or of the partial copy once `make_present` opened it.
    fn reader(&mut self) -> Result<&mut VideoReader> {
        self.open_reader()?;
        let (episode, camera) = (self.episode, &self.camera.spec.name);
        self.reader
            .as_mut()
            .ok_or_else(|| no_decoder(episode, camera))
    }

    /// Opens the decoder where it is not open yet: only a video read in parts starts without
    /// one, and its head is fetched first.
    fn open_reader(&mut self) -> Result<()> {
        if self.reader.is_none() {
            self.make_present(0..1)?;
        }
        Ok(())
    }

    fn advance(&mut self, got: bool) {
        if got {
            self.last = Some(self.last.map_or(0, |k| k + 1));
        }
    }

    /// The next frame of a video read in parts: the whole file first when nothing was read yet
    /// (a sequential read of the episode), else the frame after the last one read.
    fn next_in_parts(&mut self, read: impl FnOnce(&mut Self, u32) -> Result<()>) -> Result<bool> {
        let k = self.last.map_or(0, |k| k + 1);
        if k as usize >= self.index.len() {
            return Ok(false);
        }
        if k == 0 {
            self.make_present(0..self.index.len())?;
        }
        read(self, k)?;
        Ok(true)
    }

    /// Decodes frame `k` with `decode`, the bytes it needs fetched first where the video is
    /// read in parts. Should decoding a partial copy fail, the rest of the file is fetched and
    /// the frame decoded from the whole, checked file.
    fn read_with(
        &mut self,
        k: u32,
        mut decode: impl FnMut(
            &mut VideoReader,
            &[FrameIndexEntry],
        ) -> std::result::Result<(), VideoError>,
    ) -> Result<()> {
        if self.partial.is_some() {
            self.make_present(k as usize..k as usize + 1)?;
            if self.partial.is_some() {
                match self.decode(&mut decode)? {
                    Ok(()) => {
                        self.last = Some(k);
                        return Ok(());
                    }
                    // What the bytes of a partial copy can cause; a wrong frame number, kind or
                    // buffer is the caller's, and says so without fetching anything.
                    Err(e @ (VideoError::Ffmpeg { .. } | VideoError::Corrupt { .. })) => {
                        tracing::debug!(k, error = %e, "decoding a partial copy failed; fetching the whole file");
                        self.make_present(0..self.index.len())?;
                    }
                    Err(e) => return Err(e.into()),
                }
            }
        }
        self.decode(&mut decode)??;
        self.last = Some(k);
        Ok(())
    }

    /// Runs `decode` on the decoder and the index: the decoder's own error inside.
    fn decode(
        &mut self,
        decode: &mut impl FnMut(
            &mut VideoReader,
            &[FrameIndexEntry],
        ) -> std::result::Result<(), VideoError>,
    ) -> Result<std::result::Result<(), VideoError>> {
        self.open_reader()?;
        match self.reader.as_mut() {
            Some(reader) => Ok(decode(reader, &self.index)),
            None => Err(no_decoder(self.episode, &self.camera.spec.name)),
        }
    }

    /// Fetches what frames `frames` need into the partial copy, reopening the decoder on it when
    /// anything arrived. Every frame (a sequential read) brings the rest of the file, in one
    /// request where nothing was fetched yet; once complete, the copy is put in place and the decoder
    /// reads the whole, checked file. Every caller then decodes a frame by number, which
    /// positions a new decoder.
    fn make_present(&mut self, frames: std::ops::Range<usize>) -> Result<()> {
        let Some(partial) = &mut self.partial else {
            return Ok(());
        };
        let n = self.index.len();
        let frames = frames.start..frames.end.min(n);
        if frames.is_empty() {
            // Frames the video does not have: the read that follows names them.
            return Ok(());
        }
        // Every frame, or a layout the index cannot split, or a copy completed elsewhere: the
        // whole file.
        let ranges = (frames != (0..n) && !partial.completed_elsewhere())
            .then(|| ranged::frame_ranges(&self.index, frames, partial.size_bytes()))
            .flatten();
        let Some(ranges) = ranges else {
            return self.open_whole();
        };
        let fetched = partial.ensure(&ranges)?;
        if partial.is_complete() {
            return self.open_whole();
        }
        if fetched || self.reader.is_none() {
            match VideoReader::open_single_threaded(partial.path(), &self.camera.spec) {
                Ok(reader) => self.reader = Some(reader),
                // Another reader completed the copy and renamed it meanwhile.
                Err(_) if partial.completed_elsewhere() => return self.open_whole(),
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }

    /// Completes the partial copy (or finds it completed) and opens the whole, checked file.
    fn open_whole(&mut self) -> Result<()> {
        let Some(partial) = self.partial.take() else {
            return Ok(());
        };
        let path = partial.complete()?;
        self.reader = Some(VideoReader::open(&path, &self.camera.spec)?);
        Ok(())
    }
}
