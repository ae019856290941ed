//! Writing a dataset: `DatasetWriter` owns the dataset's write lock and hands out
//! `EpisodeWriter`s, which buffer an episode's steps, stream its frames into video files in a
//! staging directory, and `commit` it atomically.
//!
//! A commit writes every file of the episode into `.staging/`, fsyncs them, writes the commit
//! record, fsyncs, renames the staging directory to `episodes/ep-N`, and fsyncs `episodes/`.
//! The rename is the commit point: a crash before it leaves only staging debris (removed by
//! the next writer), a crash after it leaves a complete episode. Nothing already committed is
//! ever rewritten except a commit record gaining a reward version or, once, pointing at the
//! shard that took its tables (`compact`), each an atomic replace; a compacted episode's reward
//! versions are written into its shard instead. Only one process writes a dataset at a time
//! (an OS file lock on `.lock`); within a process many threads may write episodes concurrently
//! through one `DatasetWriter`.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;

use super::error::{Result, StoreError};
use super::manifest::{
    self, COMMIT_FILE, CameraConfig, CommitRecord, DELETED_DIR, EPISODES_DIR, FileEntry, LOCK_FILE,
    LOOSE_FORMAT_VERSION, Manifest, Provenance, RewardVersion, STAGING_DIR, Shard,
};
use super::reader::Dataset;
use super::stats::{FeatureStats, StatsMap};
use super::tables::{self, StepColumns};
use super::video::VideoWriter;
use crate::spec::{CameraKind, EnvSpec};

/// What a new dataset is.
#[derive(Debug, Clone)]
pub struct DatasetConfig {
    pub env: EnvSpec,
    pub cameras: Vec<CameraConfig>,
    /// Camera frame rate as a rational; usually `1e9 / control_period_ns`.
    pub fps: (u32, u32),
    pub shard: Shard,
    /// The reward version the live environment produces (stored with every episode).
    pub live_reward: RewardVersion,
}

/// One camera frame offered to the writer, in the order of the dataset's cameras.
#[derive(Debug, Clone, Copy)]
pub enum Frame<'a> {
    /// RGB24, row-major, `width × height × 3` bytes.
    Rgb(&'a [u8]),
    /// Depth in millimetres, row-major, `width × height` values.
    Depth(&'a [f32]),
}

/// What an environment step produced, as the writer takes it.
#[derive(Debug, Clone, Copy)]
pub struct StepInput<'a> {
    /// The discrete action taken from the previous observation.
    pub action_index: u32,
    /// The action vector actually executed.
    pub action: &'a [f64],
    /// The live reward of this transition.
    pub reward: f64,
    /// The observation reached.
    pub observation: &'a [f32],
    /// The simulator-state record reached, flat in the spec's field order.
    pub sim_state: &'a [f64],
    pub frames: &'a [Frame<'a>],
    pub terminated: bool,
    pub truncated: bool,
}

/// The episode-table facts a writer cannot derive.
#[derive(Debug, Clone)]
pub struct EpisodeMeta {
    pub seed: u64,
    pub policy: String,
}

#[derive(Debug, Default)]
struct Ids {
    /// Ids committed or deleted: never handed out again.
    used: BTreeSet<u64>,
    in_flight: BTreeSet<u64>,
    next: u64,
}

/// The write handle of one dataset directory.
#[derive(Debug)]
pub struct DatasetWriter {
    dir: PathBuf,
    manifest: Mutex<Manifest>,
    ids: Mutex<Ids>,
    staging_counter: AtomicU64,
    _lock: fs::File,
}

impl DatasetWriter {
    /// Creates a new dataset in `dir`, which must not exist or be empty.
    pub fn create(dir: &Path, config: DatasetConfig) -> Result<Self> {
        config.env.validate().map_err(StoreError::Config)?;
        let mut names = BTreeSet::new();
        for c in &config.cameras {
            c.spec.validate().map_err(StoreError::Config)?;
            if !names.insert(c.spec.name.clone()) {
                return Err(StoreError::Config(format!(
                    "camera {} appears twice",
                    c.spec.name
                )));
            }
        }
        if config.shard.count == 0 || config.shard.index >= config.shard.count {
            return Err(StoreError::Config(format!(
                "shard {}/{} is not a valid K/N (0 <= K < N)",
                config.shard.index, config.shard.count
            )));
        }
        if config.fps.0 == 0 || config.fps.1 == 0 {
            return Err(StoreError::Config(format!(
                "frame rate {}/{} is not positive",
                config.fps.0, config.fps.1
            )));
        }
        manifest::validate_reward_name(&config.live_reward.name)?;
        if dir.join(manifest::MANIFEST_FILE).exists() {
            return Err(StoreError::AlreadyExists {
                path: dir.to_path_buf(),
            });
        }
        if let Ok(mut entries) = fs::read_dir(dir)
            && entries.next().is_some()
        {
            return Err(StoreError::Config(format!(
                "{} exists and is not empty; hint: choose a new directory",
                dir.display()
            )));
        }
        fs::create_dir_all(dir)
            .map_err(|e| StoreError::io("creating the dataset directory", dir, e))?;
        let lock = acquire_lock(dir)?;
        for sub in [EPISODES_DIR, STAGING_DIR, DELETED_DIR] {
            let p = dir.join(sub);
            fs::create_dir_all(&p)
                .map_err(|e| StoreError::io("creating a dataset subdirectory", &p, e))?;
        }
        let manifest = Manifest {
            format_version: LOOSE_FORMAT_VERSION,
            dataset_id: random_id(),
            env: config.env,
            cameras: config.cameras,
            fps: config.fps,
            shard: config.shard,
            live_reward: config.live_reward.name.clone(),
            reward_versions: vec![config.live_reward],
            provenance: vec![Provenance::current()],
        };
        manifest::write_manifest(dir, &manifest)?;
        manifest::sync_dir(dir)?;
        let ids = Ids {
            next: u64::from(manifest.shard.index),
            ..Ids::default()
        };
        tracing::debug!(dir = %dir.display(), id = %manifest.dataset_id, "created dataset");
        Ok(DatasetWriter {
            dir: dir.to_path_buf(),
            manifest: Mutex::new(manifest),
            ids: Mutex::new(ids),
            staging_counter: AtomicU64::new(0),
            _lock: lock,
        })
    }

    /// Opens an existing dataset for appending: takes the lock, clears staging debris of
    /// crashed writers and finishes interrupted deletes. Call `note_provenance` once the
    /// command is about to change something.
    pub fn open(dir: &Path) -> Result<Self> {
        // Read first: a directory that is no dataset must not gain a lock file.
        manifest::read_manifest(dir)?;
        let lock = acquire_lock(dir)?;
        let manifest = manifest::read_manifest(dir)?;
        let staging = dir.join(STAGING_DIR);
        if staging.exists() {
            for entry in fs::read_dir(&staging)
                .map_err(|e| StoreError::io("listing staging", &staging, e))?
            {
                let entry = entry.map_err(|e| StoreError::io("listing staging", &staging, e))?;
                tracing::info!(path = %entry.path().display(), "removing an uncommitted episode left by a crashed writer");
                fs::remove_dir_all(entry.path())
                    .map_err(|e| StoreError::io("removing staging debris", entry.path(), e))?;
            }
        } else {
            fs::create_dir_all(&staging)
                .map_err(|e| StoreError::io("creating staging", &staging, e))?;
        }
        let deleted = read_tombstones(dir)?;
        let episodes = manifest::episodes_dir(dir);
        let mut used: BTreeSet<u64> = deleted.clone();
        for entry in
            fs::read_dir(&episodes).map_err(|e| StoreError::io("listing episodes", &episodes, e))?
        {
            let entry = entry.map_err(|e| StoreError::io("listing episodes", &episodes, e))?;
            if let Some(id) = manifest::parse_episode_dir_name(&entry.file_name().to_string_lossy())
            {
                if deleted.contains(&id) {
                    fs::remove_dir_all(entry.path()).map_err(|e| {
                        StoreError::io("finishing an interrupted delete", entry.path(), e)
                    })?;
                    continue;
                }
                used.insert(id);
            }
        }
        let shard = manifest.shard;
        let next = next_in_shard(used.iter().next_back().map_or(0, |&m| m + 1), shard);
        Ok(DatasetWriter {
            dir: dir.to_path_buf(),
            manifest: Mutex::new(manifest),
            ids: Mutex::new(Ids {
                used,
                in_flight: BTreeSet::new(),
                next,
            }),
            staging_counter: AtomicU64::new(0),
            _lock: lock,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// A copy of the current manifest.
    pub fn manifest(&self) -> Manifest {
        lock(&self.manifest).clone()
    }

    /// Starts an episode. With `id`, that id is used (it must belong to this shard and be
    /// unused): recorders assign ids by episode number so results do not depend on which
    /// thread finishes first. Without, the next free id is taken.
    pub fn begin_episode(&self, meta: EpisodeMeta, id: Option<u64>) -> Result<EpisodeWriter<'_>> {
        let manifest = self.manifest();
        let id = {
            let mut ids = lock(&self.ids);
            let id = match id {
                Some(id) => {
                    if !manifest.shard.owns(id) {
                        return Err(StoreError::BadEpisode {
                            episode: id,
                            message: format!(
                                "id does not belong to shard {}/{} (ids of this shard are {} mod {})",
                                manifest.shard.index,
                                manifest.shard.count,
                                manifest.shard.index,
                                manifest.shard.count
                            ),
                        });
                    }
                    if ids.used.contains(&id) || ids.in_flight.contains(&id) {
                        return Err(StoreError::BadEpisode {
                            episode: id,
                            message: "id is already taken".into(),
                        });
                    }
                    id
                }
                None => {
                    let mut id = ids.next;
                    while ids.used.contains(&id) || ids.in_flight.contains(&id) {
                        id += u64::from(manifest.shard.count);
                    }
                    id
                }
            };
            ids.in_flight.insert(id);
            if id >= ids.next {
                ids.next = id + u64::from(manifest.shard.count);
            }
            id
        };
        let n = self.staging_counter.fetch_add(1, Ordering::Relaxed);
        let staging = self.dir.join(STAGING_DIR).join(format!(
            "{}-{}-{n}",
            manifest::episode_dir_name(id),
            std::process::id()
        ));
        let result = (|| {
            fs::create_dir_all(&staging).map_err(|e| {
                StoreError::io("creating an episode's staging directory", &staging, e)
            })?;
            let ext_fps = manifest.fps;
            let mut videos = Vec::with_capacity(manifest.cameras.len());
            for c in &manifest.cameras {
                let path = staging.join(manifest::video_file(
                    &c.spec.name,
                    c.profile.file_extension(),
                ));
                videos.push(VideoWriter::create(&path, &c.spec, &c.profile, ext_fps)?);
            }
            Ok(videos)
        })();
        let videos = match result {
            Ok(v) => v,
            Err(e) => {
                let _ = fs::remove_dir_all(&staging);
                lock(&self.ids).in_flight.remove(&id);
                return Err(e);
            }
        };
        Ok(EpisodeWriter {
            ds: self,
            manifest,
            id,
            meta,
            staging,
            cols: StepColumns {
                episode_id: id,
                ..StepColumns::default()
            },
            rewards: Vec::new(),
            videos,
            ended: false,
            poisoned: None,
            done: false,
        })
    }

    /// Deletes a committed episode. Its id is never reused and no other id changes.
    pub fn delete_episode(&self, id: u64) -> Result<()> {
        let ep_dir = manifest::episodes_dir(&self.dir).join(manifest::episode_dir_name(id));
        if !ep_dir.join(COMMIT_FILE).exists() {
            return Err(StoreError::NoSuchEpisode {
                path: self.dir.clone(),
                episode: id,
            });
        }
        let deleted = self.dir.join(DELETED_DIR);
        fs::create_dir_all(&deleted)
            .map_err(|e| StoreError::io("creating deleted/", &deleted, e))?;
        manifest::write_synced(&deleted.join(id.to_string()), b"")?;
        manifest::sync_dir(&deleted)?;
        fs::remove_dir_all(&ep_dir)
            .map_err(|e| StoreError::io("removing a deleted episode", &ep_dir, e))?;
        lock(&self.ids).used.insert(id);
        Ok(())
    }

    /// Stores a reward version for one committed episode beside its steps; see
    /// `write_rewards_batch`. Returns whether anything changed.
    pub fn write_rewards(
        &self,
        id: u64,
        version: &RewardVersion,
        rewards: &[f64],
        force: bool,
    ) -> Result<bool> {
        Ok(self
            .write_rewards_batch(version, &[(id, rewards.to_vec())], force)?
            .written
            == 1)
    }

    /// Stores a reward version for many committed episodes beside their steps. Per episode:
    /// the reward table is written under a hidden temporary name, then renamed into place, then
    /// the commit record is atomically replaced by one that lists it. Durability is batched
    /// (one `syncfs` per phase instead of an fsync per file), and the phases are ordered so a
    /// crash leaves each episode with either its old commit record or the new one and a
    /// complete table. Rewards equal to those already stored change nothing; different rewards
    /// under an existing name are refused (before anything is written) unless `force`.
    /// Compacted episodes are grouped by shard: one new reward table and one `shard.json`
    /// replacement per shard, whatever the number of members (see `compact`).
    pub fn write_rewards_batch(
        &self,
        version: &RewardVersion,
        items: &[(u64, Vec<f64>)],
        force: bool,
    ) -> Result<BatchOutcome> {
        manifest::validate_reward_name(&version.name)?;
        let name = manifest::reward_file(&version.name);
        // Phase 0: check and encode everything; nothing is written if any episode refuses.
        let mut prepared = Vec::with_capacity(items.len());
        let mut unchanged = 0;
        let mut compacted: BTreeMap<String, Vec<(u64, &[f64])>> = BTreeMap::new();
        // Commit records are many small files: read them in parallel. A compacted episode's
        // rewards go to its shard, so its record needs no full parse.
        let heads: Vec<Result<(Vec<u8>, manifest::CommitHead)>> = items
            .par_iter()
            .map(|(id, _)| {
                let path = manifest::episodes_dir(&self.dir)
                    .join(manifest::episode_dir_name(*id))
                    .join(COMMIT_FILE);
                let bytes = fs::read(&path)
                    .map_err(|e| StoreError::io("reading a commit record", &path, e))?;
                let head = manifest::parse_commit_head(&path, &bytes)?;
                Ok((bytes, head))
            })
            .collect();
        for ((id, rewards), head) in items.iter().zip(heads) {
            let id = *id;
            let ep_dir = manifest::episodes_dir(&self.dir).join(manifest::episode_dir_name(id));
            let commit_path = ep_dir.join(COMMIT_FILE);
            let (bytes, head) = head?;
            if rewards.len() != head.length as usize {
                return Err(StoreError::BadEpisode {
                    episode: id,
                    message: format!(
                        "{} rewards for an episode of {} steps",
                        rewards.len(),
                        head.length
                    ),
                });
            }
            if let Some((k, r)) = rewards.iter().enumerate().find(|(_, r)| !r.is_finite()) {
                return Err(StoreError::BadStep {
                    episode: id,
                    step: k as u64,
                    field: format!("reward {}", version.name),
                    message: format!("is {r}"),
                });
            }
            if let Some(c) = head.compacted {
                compacted
                    .entry(c.shard)
                    .or_default()
                    .push((id, rewards.as_slice()));
                continue;
            }
            let record = manifest::parse_commit(&commit_path, &bytes)?;
            let bytes = tables::encode_rewards(rewards, &version.name, &version.params_sha256)
                .map_err(|e| StoreError::parquet(ep_dir.join(&name), e))?;
            let sha = manifest::sha256_hex(&bytes);
            if let Some(existing) = record.file(&name) {
                if existing.sha256 == sha {
                    unchanged += 1;
                    continue;
                }
                if !force {
                    return Err(StoreError::BadEpisode {
                        episode: id,
                        message: format!(
                            "reward version {:?} already holds different rewards; hint: pass --force to replace it, or --name to store it under another name",
                            version.name
                        ),
                    });
                }
            }
            prepared.push((ep_dir, commit_path, record, rewards, bytes, sha));
        }
        let mut shard_plans = Vec::with_capacity(compacted.len());
        for (shard, members) in compacted {
            let plan =
                super::compact::plan_shard_rewards(&self.dir, &shard, version, &members, force)?;
            unchanged += plan.unchanged;
            shard_plans.push(plan);
        }
        let mut written_shard_members = 0;
        for plan in shard_plans {
            written_shard_members += super::compact::write_shard_rewards(plan)?;
        }
        if prepared.is_empty() {
            return Ok(BatchOutcome {
                written: written_shard_members,
                unchanged,
            });
        }
        let tmp_name = format!(".{name}.tmp-{}", std::process::id());
        let ep_dirs: Vec<PathBuf> = prepared.iter().map(|p| p.0.clone()).collect();
        // Phase 1: every table under its temporary name, then their fsyncs, in parallel.
        let mut written = Vec::with_capacity(prepared.len());
        for (ep_dir, _, _, _, bytes, _) in &prepared {
            let tmp = ep_dir.join(&tmp_name);
            fs::write(&tmp, bytes)
                .map_err(|e| StoreError::io("writing a reward table", &tmp, e))?;
            written.push(tmp);
        }
        sync_paths(&written)?;
        // Phase 2: tables into place and new commit records under temporary names, synced.
        let commit_tmp = format!(".{COMMIT_FILE}.tmp-{}", std::process::id());
        written.clear();
        for (ep_dir, _, record, rewards, bytes, sha) in &mut prepared {
            let final_path = ep_dir.join(&name);
            fs::rename(ep_dir.join(&tmp_name), &final_path).map_err(|e| {
                StoreError::io("renaming a reward table into place", &final_path, e)
            })?;
            record.files.retain(|f| f.name != name);
            record.files.push(FileEntry {
                name: name.clone(),
                size_bytes: bytes.len() as u64,
                sha256: sha.clone(),
            });
            record.files.sort_by(|a, b| a.name.cmp(&b.name));
            record
                .returns
                .insert(version.name.clone(), rewards.iter().sum());
            let mut stats = FeatureStats::default();
            for &r in rewards.iter() {
                stats.push(r);
            }
            record
                .stats
                .insert(format!("reward.{}", version.name), stats);
            let json =
                serde_json::to_vec_pretty(&*record).map_err(|e| StoreError::BadManifest {
                    path: ep_dir.join(COMMIT_FILE),
                    message: e.to_string(),
                })?;
            let tmp = ep_dir.join(&commit_tmp);
            fs::write(&tmp, json)
                .map_err(|e| StoreError::io("writing a commit record", &tmp, e))?;
            written.push(tmp);
        }
        written.extend(ep_dirs.iter().cloned());
        sync_paths(&written)?;
        // Phase 3: the commit points, then the directories that hold them.
        for (ep_dir, commit_path, ..) in &prepared {
            fs::rename(ep_dir.join(&commit_tmp), commit_path)
                .map_err(|e| StoreError::io("replacing a commit record", commit_path, e))?;
        }
        sync_paths(&ep_dirs)?;
        Ok(BatchOutcome {
            written: prepared.len() + written_shard_members,
            unchanged,
        })
    }

    /// Atomically replaces the commit records of many episodes (`(episode directory, new
    /// record)`), with batched durability: every record under a temporary name, their fsyncs,
    /// the renames, then the directories' fsyncs. Each episode has its old record or its new
    /// one whenever the process stops.
    pub(crate) fn replace_commits(&self, items: &[(PathBuf, &CommitRecord)]) -> Result<()> {
        if items.is_empty() {
            return Ok(());
        }
        let commit_tmp = format!(".{COMMIT_FILE}.tmp-{}", std::process::id());
        let mut written = Vec::with_capacity(items.len());
        for (ep_dir, record) in items {
            let json = serde_json::to_vec_pretty(record).map_err(|e| StoreError::BadManifest {
                path: ep_dir.join(COMMIT_FILE),
                message: e.to_string(),
            })?;
            let tmp = ep_dir.join(&commit_tmp);
            fs::write(&tmp, json)
                .map_err(|e| StoreError::io("writing a commit record", &tmp, e))?;
            written.push(tmp);
        }
        sync_paths(&written)?;
        let dirs: Vec<PathBuf> = items.iter().map(|(d, _)| d.clone()).collect();
        for ep_dir in &dirs {
            let path = ep_dir.join(COMMIT_FILE);
            fs::rename(ep_dir.join(&commit_tmp), &path)
                .map_err(|e| StoreError::io("replacing a commit record", &path, e))?;
        }
        sync_paths(&dirs)
    }

    /// Raises the manifest's format version to `version` (never lowers it).
    pub(crate) fn require_format_version(&self, version: u32) -> Result<()> {
        let mut m = lock(&self.manifest);
        if m.format_version >= version {
            return Ok(());
        }
        m.format_version = version;
        manifest::write_manifest(&self.dir, &m)
    }

    /// Copies episode `id` of dataset `src` into this one under the same id (see
    /// `import_episode`). A compacted episode becomes a loose one: its rows are read from the
    /// shard (checked) and written as the episode's own tables.
    pub fn import_from(&self, src: &Dataset, id: u64) -> Result<()> {
        let record = src.episode(id)?;
        if record.compacted.is_none() {
            return self.import_episode(&src.episode_dir(id), record);
        }
        let m = src.manifest();
        let mut files: Vec<(String, Vec<u8>)> = Vec::new();
        let path = src.episode_dir(id).join(manifest::steps_file());
        files.push((
            manifest::steps_file().to_string(),
            tables::encode_steps(&m.env, &src.read_step_columns(id)?)
                .map_err(|e| StoreError::parquet(&path, e))?,
        ));
        for v in record.returns.keys() {
            let rewards = src.read_rewards(id, v)?;
            let sha = m
                .reward_versions
                .iter()
                .find(|r| &r.name == v)
                .map_or(String::new(), |r| r.params_sha256.clone());
            let name = manifest::reward_file(v);
            files.push((
                name.clone(),
                tables::encode_rewards(&rewards, v, &sha)
                    .map_err(|e| StoreError::parquet(src.episode_dir(id).join(&name), e))?,
            ));
        }
        for c in &m.cameras {
            let name = manifest::frame_index_file(&c.spec.name);
            files.push((
                name.clone(),
                tables::encode_frame_index(&src.frame_index(id, &c.spec.name)?)
                    .map_err(|e| StoreError::parquet(src.episode_dir(id).join(&name), e))?,
            ));
        }
        let mut loose = record.clone();
        loose.format_version = LOOSE_FORMAT_VERSION;
        loose.compacted = None;
        loose.files.retain(|f| !manifest::is_table_file(&f.name));
        for (name, bytes) in &files {
            loose.files.push(FileEntry {
                name: name.clone(),
                size_bytes: bytes.len() as u64,
                sha256: manifest::sha256_hex(bytes),
            });
        }
        loose.files.sort_by(|a, b| a.name.cmp(&b.name));
        self.import_with(&src.episode_dir(id), &loose, &files)
    }

    /// Copies a committed episode of another dataset into this one under the same id, with the
    /// same commit protocol as a fresh episode (staging, fsync, rename). Every file is checked
    /// against its SHA-256 while it is copied.
    pub fn import_episode(&self, src_episode_dir: &Path, record: &CommitRecord) -> Result<()> {
        if record.compacted.is_some() {
            return Err(StoreError::BadEpisode {
                episode: record.episode_id,
                message: "is compacted: its tables are in a shard; import it with import_from"
                    .into(),
            });
        }
        self.import_with(src_episode_dir, record, &[])
    }

    /// `import_episode`, with some of the record's files given in memory instead of copied.
    fn import_with(
        &self,
        src_episode_dir: &Path,
        record: &CommitRecord,
        given: &[(String, Vec<u8>)],
    ) -> Result<()> {
        let id = record.episode_id;
        {
            let mut ids = lock(&self.ids);
            let shard = lock(&self.manifest).shard;
            if !shard.owns(id) {
                return Err(StoreError::BadEpisode {
                    episode: id,
                    message: format!(
                        "id does not belong to shard {}/{}",
                        shard.index, shard.count
                    ),
                });
            }
            if ids.used.contains(&id) || ids.in_flight.contains(&id) {
                return Err(StoreError::BadEpisode {
                    episode: id,
                    message: "id is already taken in the output".into(),
                });
            }
            ids.in_flight.insert(id);
        }
        let n = self.staging_counter.fetch_add(1, Ordering::Relaxed);
        let staging = self.dir.join(STAGING_DIR).join(format!(
            "{}-{}-{n}",
            manifest::episode_dir_name(id),
            std::process::id()
        ));
        let result = (|| {
            fs::create_dir_all(&staging)
                .map_err(|e| StoreError::io("creating a staging directory", &staging, e))?;
            for entry in &record.files {
                if let Some((_, bytes)) = given.iter().find(|(n, _)| *n == entry.name) {
                    manifest::write_synced(&staging.join(&entry.name), bytes)?;
                    continue;
                }
                let src = src_episode_dir.join(&entry.name);
                let bytes = manifest::read_checked(&src, entry)?;
                manifest::write_synced(&staging.join(&entry.name), &bytes)?;
            }
            let json = serde_json::to_vec_pretty(record).map_err(|e| StoreError::BadManifest {
                path: staging.join(COMMIT_FILE),
                message: e.to_string(),
            })?;
            manifest::write_synced(&staging.join(COMMIT_FILE), &json)?;
            manifest::sync_dir(&staging)?;
            let episodes = manifest::episodes_dir(&self.dir);
            let target = episodes.join(manifest::episode_dir_name(id));
            fs::rename(&staging, &target)
                .map_err(|e| StoreError::io("committing an episode", &target, e))?;
            manifest::sync_dir(&episodes)
        })();
        let mut ids = lock(&self.ids);
        ids.in_flight.remove(&id);
        match result {
            Ok(()) => {
                ids.used.insert(id);
                Ok(())
            }
            Err(e) => {
                let _ = fs::remove_dir_all(&staging);
                Err(e)
            }
        }
    }

    /// The first id after every id this dataset ever used (committed, in flight, deleted or in
    /// an unreadable episode directory), rounded up to a multiple of the shard count: where a
    /// run appended to the dataset starts, so shard K/N of it still owns the ids `≡ K mod N`.
    pub fn append_base_id(&self) -> u64 {
        let ids = lock(&self.ids);
        let n = u64::from(lock(&self.manifest).shard.count);
        let max = ids.used.iter().chain(ids.in_flight.iter()).max().copied();
        max.map_or(0, |m| (m + 1).div_ceil(n) * n)
    }

    /// Records the running command in the manifest's provenance.
    pub fn note_provenance(&self) -> Result<()> {
        self.add_provenance(&[Provenance::current()])
    }

    /// Appends provenance entries (for merges, which carry their inputs' history).
    pub fn add_provenance(&self, entries: &[Provenance]) -> Result<()> {
        let mut m = lock(&self.manifest);
        m.provenance.extend_from_slice(entries);
        manifest::write_manifest(&self.dir, &m)
    }

    /// Registers a reward version in the manifest (after its tables are written), replacing
    /// an entry of the same name. Returns whether the manifest changed.
    pub fn register_reward_version(&self, version: RewardVersion) -> Result<bool> {
        let mut m = lock(&self.manifest);
        if let Some(existing) = m
            .reward_versions
            .iter_mut()
            .find(|v| v.name == version.name)
        {
            if *existing == version {
                return Ok(false);
            }
            *existing = version;
        } else {
            m.reward_versions.push(version);
        }
        manifest::write_manifest(&self.dir, &m)?;
        Ok(true)
    }
}

/// What a batch of reward writes did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BatchOutcome {
    pub written: usize,
    pub unchanged: usize,
}

/// Fsyncs files and directories from several threads at once, so the file system can group
/// their journal commits (a `syncfs` would also flush every other process's dirty data).
fn sync_paths(paths: &[PathBuf]) -> Result<()> {
    const THREADS: usize = 16;
    if paths.is_empty() {
        return Ok(());
    }
    let chunk = paths.len().div_ceil(THREADS);
    std::thread::scope(|s| {
        let handles: Vec<_> = paths
            .chunks(chunk)
            .map(|part| {
                s.spawn(move || -> Result<()> {
                    for p in part {
                        let f = fs::File::open(p)
                            .map_err(|e| StoreError::io("opening a file to sync it", p, e))?;
                        f.sync_all()
                            .map_err(|e| StoreError::io("syncing a file", p, e))?;
                    }
                    Ok(())
                })
            })
            .collect();
        for h in handles {
            h.join()
                .unwrap_or_else(|_| Err(StoreError::Config("a sync thread panicked".into())))?;
        }
        Ok(())
    })
}

/// One episode being written. Dropping it without `commit` discards it.
pub struct EpisodeWriter<'w> {
    ds: &'w DatasetWriter,
    manifest: Manifest,
    id: u64,
    meta: EpisodeMeta,
    staging: PathBuf,
    cols: StepColumns,
    rewards: Vec<f64>,
    videos: Vec<VideoWriter>,
    ended: bool,
    /// Set when a frame could not be written: the episode can no longer be committed.
    poisoned: Option<String>,
    done: bool,
}

impl EpisodeWriter<'_> {
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Steps (actions) written so far.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Writes the first row: the observation and simulator state after `reset`.
    pub fn reset(
        &mut self,
        observation: &[f32],
        sim_state: &[f64],
        frames: &[Frame<'_>],
    ) -> Result<()> {
        if self.cols.rows() != 0 {
            return Err(StoreError::BadEpisode {
                episode: self.id,
                message: "reset written twice".into(),
            });
        }
        self.check_row(0, observation, sim_state, frames)?;
        self.push_row(observation, sim_state, frames)
    }

    /// Writes one transition: the action taken from the last row, its reward and the new row.
    pub fn step(&mut self, s: StepInput<'_>) -> Result<()> {
        let step = self.cols.rows() as u64;
        if step == 0 {
            return Err(StoreError::BadEpisode {
                episode: self.id,
                message: "step written before reset".into(),
            });
        }
        if self.ended {
            return Err(StoreError::BadStep {
                episode: self.id,
                step,
                field: "step".into(),
                message: "written after the episode ended (terminated or truncated)".into(),
            });
        }
        let spec = &self.manifest.env;
        let bad = |field: String, message: String| StoreError::BadStep {
            episode: self.id,
            step,
            field,
            message,
        };
        if s.action_index >= spec.action.n_actions() {
            return Err(bad(
                "action_index".into(),
                format!(
                    "{} is out of range 0..{}",
                    s.action_index,
                    spec.action.n_actions()
                ),
            ));
        }
        if s.action.len() != spec.action.dim() {
            return Err(bad(
                "action".into(),
                format!(
                    "has {} values, the action space has {} dimensions",
                    s.action.len(),
                    spec.action.dim()
                ),
            ));
        }
        if let Some((i, v)) = s.action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(bad(format!("action[{i}]"), format!("is {v}")));
        }
        if !s.reward.is_finite() {
            return Err(bad("reward".into(), format!("is {}", s.reward)));
        }
        self.check_row(step, s.observation, s.sim_state, s.frames)?;
        // Validated: from here on the episode changes.
        let last = self.cols.rows() - 1;
        self.cols.action_index[last] = Some(s.action_index);
        let a = spec.action.dim();
        self.cols.action[last * a..(last + 1) * a].copy_from_slice(s.action);
        self.rewards.push(s.reward);
        self.push_row(s.observation, s.sim_state, s.frames)?;
        if s.terminated || s.truncated {
            self.ended = true;
            self.cols.terminated = s.terminated;
            self.cols.truncated = s.truncated;
        }
        Ok(())
    }

    fn check_row(
        &self,
        step: u64,
        observation: &[f32],
        sim_state: &[f64],
        frames: &[Frame<'_>],
    ) -> Result<()> {
        let spec = &self.manifest.env;
        let bad = |field: String, message: String| StoreError::BadStep {
            episode: self.id,
            step,
            field,
            message,
        };
        if observation.len() != spec.state_dim as usize {
            return Err(bad(
                "observation".into(),
                format!(
                    "has {} values, state_dim is {}",
                    observation.len(),
                    spec.state_dim
                ),
            ));
        }
        if let Some((i, v)) = observation.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            let name = spec
                .state_names
                .get(i)
                .map_or(String::new(), |n| format!(" ({n})"));
            return Err(bad(format!("observation[{i}]{name}"), format!("is {v}")));
        }
        if sim_state.len() != spec.sim_state_len() {
            return Err(bad(
                "sim_state".into(),
                format!(
                    "has {} values, the record has {}",
                    sim_state.len(),
                    spec.sim_state_len()
                ),
            ));
        }
        let mut offset = 0;
        for f in &spec.sim_state_fields {
            for (j, &v) in sim_state[offset..offset + f.len as usize]
                .iter()
                .enumerate()
            {
                if !v.is_finite() || !f.dtype.holds(v) {
                    let field = if f.len == 1 {
                        format!("sim_state.{}", f.name)
                    } else {
                        format!("sim_state.{}[{j}]", f.name)
                    };
                    return Err(bad(
                        field,
                        format!("value {v} is not a finite {:?}", f.dtype),
                    ));
                }
            }
            offset += f.len as usize;
        }
        if frames.len() != self.manifest.cameras.len() {
            return Err(bad(
                "frames".into(),
                format!(
                    "{} frames for {} cameras",
                    frames.len(),
                    self.manifest.cameras.len()
                ),
            ));
        }
        for (frame, cam) in frames.iter().zip(&self.manifest.cameras) {
            let px = cam.spec.width_px as usize * cam.spec.height_px as usize;
            let (ok, got) = match (frame, cam.spec.kind) {
                (Frame::Rgb(b), CameraKind::Rgb) => (b.len() == px * 3, b.len()),
                (Frame::Depth(d), CameraKind::Depth) => (d.len() == px, d.len()),
                (Frame::Rgb(b), CameraKind::Depth) => (false, b.len()),
                (Frame::Depth(d), CameraKind::Rgb) => (false, d.len()),
            };
            if !ok {
                return Err(bad(
                    format!("frame of camera {}", cam.spec.name),
                    format!(
                        "has {got} values, expected a {:?} frame of {}x{}",
                        cam.spec.kind, cam.spec.width_px, cam.spec.height_px
                    ),
                ));
            }
        }
        if let Some(p) = &self.poisoned {
            return Err(StoreError::BadEpisode {
                episode: self.id,
                message: format!("cannot continue after an earlier failure: {p}"),
            });
        }
        Ok(())
    }

    fn push_row(
        &mut self,
        observation: &[f32],
        sim_state: &[f64],
        frames: &[Frame<'_>],
    ) -> Result<()> {
        let spec = &self.manifest.env;
        let row = self.cols.rows() as i64;
        self.cols
            .time_ns
            .push(row.saturating_mul(spec.control_period_ns as i64));
        self.cols.observation.extend_from_slice(observation);
        self.cols.sim_state.extend_from_slice(sim_state);
        self.cols.action_index.push(None);
        self.cols
            .action
            .extend(std::iter::repeat_n(0.0, spec.action.dim()));
        for (video, frame) in self.videos.iter_mut().zip(frames) {
            let r = match frame {
                Frame::Rgb(b) => video.push_rgb(b),
                Frame::Depth(d) => video.push_depth(d),
            };
            if let Err(e) = r {
                self.poisoned = Some(e.to_string());
                return Err(e.into());
            }
        }
        Ok(())
    }

    /// Makes the episode visible, atomically. It must have ended (terminated or truncated).
    pub fn commit(mut self, success: bool) -> Result<CommitRecord> {
        let id = self.id;
        if let Some(p) = &self.poisoned {
            return Err(StoreError::BadEpisode {
                episode: id,
                message: format!("cannot commit after an earlier failure: {p}"),
            });
        }
        if !self.ended {
            return Err(StoreError::BadEpisode {
                episode: id,
                message: format!(
                    "committed after {} steps without terminating or truncating",
                    self.rewards.len()
                ),
            });
        }
        let rows = self.cols.rows();
        let spec = self.manifest.env.clone();
        let mut files = Vec::new();
        let mut frames = BTreeMap::new();
        let videos = std::mem::take(&mut self.videos);
        for (video, cam) in videos.into_iter().zip(&self.manifest.cameras) {
            let index = video.finish()?;
            let video_name = manifest::video_file(&cam.spec.name, cam.profile.file_extension());
            if index.len() != rows {
                return Err(StoreError::BadEpisode {
                    episode: id,
                    message: format!(
                        "camera {} has {} frames for {rows} steps",
                        cam.spec.name,
                        index.len()
                    ),
                });
            }
            let video_path = self.staging.join(&video_name);
            let (size_bytes, sha256) = manifest::hash_file(&video_path)?;
            files.push(FileEntry {
                name: video_name,
                size_bytes,
                sha256,
            });
            let index_name = manifest::frame_index_file(&cam.spec.name);
            let bytes = tables::encode_frame_index(&index)
                .map_err(|e| StoreError::parquet(self.staging.join(&index_name), e))?;
            files.push(self.write_file(&index_name, &bytes)?);
            frames.insert(cam.spec.name.clone(), rows as u32);
        }
        let steps = tables::encode_steps(&spec, &self.cols)
            .map_err(|e| StoreError::parquet(self.staging.join(manifest::steps_file()), e))?;
        files.push(self.write_file(manifest::steps_file(), &steps)?);
        let live = self
            .manifest
            .reward_versions
            .iter()
            .find(|v| v.name == self.manifest.live_reward)
            .cloned()
            .ok_or_else(|| {
                StoreError::Config(format!(
                    "live reward {} is not registered",
                    self.manifest.live_reward
                ))
            })?;
        let reward_name = manifest::reward_file(&live.name);
        let rewards = tables::encode_rewards(&self.rewards, &live.name, &live.params_sha256)
            .map_err(|e| StoreError::parquet(self.staging.join(&reward_name), e))?;
        files.push(self.write_file(&reward_name, &rewards)?);
        files.sort_by(|a, b| a.name.cmp(&b.name));
        let record = CommitRecord {
            format_version: LOOSE_FORMAT_VERSION,
            episode_id: id,
            env: spec.name.clone(),
            seed: self.meta.seed,
            policy: self.meta.policy.clone(),
            length: self.rewards.len() as u32,
            terminated: self.cols.terminated,
            truncated: self.cols.truncated,
            success,
            returns: BTreeMap::from([(live.name.clone(), self.rewards.iter().sum())]),
            frames,
            files,
            stats: episode_stats(&spec, &self.cols, &live.name, &self.rewards),
            compacted: None,
        };
        let json = serde_json::to_vec_pretty(&record).map_err(|e| StoreError::BadManifest {
            path: self.staging.join(COMMIT_FILE),
            message: e.to_string(),
        })?;
        manifest::write_synced(&self.staging.join(COMMIT_FILE), &json)?;
        manifest::sync_dir(&self.staging)?;
        let episodes = manifest::episodes_dir(&self.ds.dir);
        let target = episodes.join(manifest::episode_dir_name(id));
        fs::rename(&self.staging, &target)
            .map_err(|e| StoreError::io("committing an episode", &target, e))?;
        self.done = true;
        manifest::sync_dir(&episodes)?;
        {
            let mut ids = lock(&self.ds.ids);
            ids.in_flight.remove(&id);
            ids.used.insert(id);
        }
        tracing::debug!(episode = id, steps = record.length, "committed episode");
        Ok(record)
    }

    fn write_file(&self, name: &str, bytes: &[u8]) -> Result<FileEntry> {
        manifest::write_synced(&self.staging.join(name), bytes)?;
        Ok(FileEntry {
            name: name.to_string(),
            size_bytes: bytes.len() as u64,
            sha256: manifest::sha256_hex(bytes),
        })
    }
}

impl Drop for EpisodeWriter<'_> {
    fn drop(&mut self) {
        if self.done {
            return;
        }
        // Discarded (aborted, failed or interrupted): remove what it wrote and free its id.
        for video in self.videos.drain(..) {
            video.abandon();
        }
        if let Err(e) = fs::remove_dir_all(&self.staging) {
            tracing::warn!(path = %self.staging.display(), error = %e, "could not remove a discarded episode's staging directory");
        }
        lock(&self.ds.ids).in_flight.remove(&self.id);
    }
}

fn episode_stats(spec: &EnvSpec, c: &StepColumns, reward: &str, rewards: &[f64]) -> StatsMap {
    let mut out = StatsMap::new();
    let s = spec.state_dim as usize;
    for i in 0..s {
        let name = spec.state_names.get(i).map_or_else(
            || format!("observation[{i}]"),
            |n| format!("observation.{n}"),
        );
        let st = out.entry(name).or_default();
        for row in c.observation.chunks_exact(s) {
            st.push(f64::from(row[i]));
        }
    }
    let a = spec.action.dim();
    for (i, d) in spec.action.dims.iter().enumerate() {
        let st = out.entry(format!("action.{}", d.name)).or_default();
        for (row, idx) in c.action.chunks_exact(a).zip(&c.action_index) {
            if idx.is_some() {
                st.push(row[i]);
            }
        }
    }
    let width = spec.sim_state_len();
    let mut offset = 0;
    for f in &spec.sim_state_fields {
        for j in 0..f.len as usize {
            let name = if f.len == 1 {
                format!("sim_state.{}", f.name)
            } else {
                format!("sim_state.{}[{j}]", f.name)
            };
            let st = out.entry(name).or_default();
            for row in c.sim_state.chunks_exact(width.max(1)) {
                st.push(row[offset + j]);
            }
        }
        offset += f.len as usize;
    }
    let st = out.entry(format!("reward.{reward}")).or_default();
    for &r in rewards {
        st.push(r);
    }
    out
}

fn next_in_shard(from: u64, shard: Shard) -> u64 {
    let n = u64::from(shard.count);
    let k = u64::from(shard.index);
    let base = from - from % n + k;
    if base >= from { base } else { base + n }
}

fn read_tombstones(dir: &Path) -> Result<BTreeSet<u64>> {
    let deleted = dir.join(DELETED_DIR);
    let mut out = BTreeSet::new();
    if !deleted.exists() {
        return Ok(out);
    }
    for entry in
        fs::read_dir(&deleted).map_err(|e| StoreError::io("listing deleted/", &deleted, e))?
    {
        let entry = entry.map_err(|e| StoreError::io("listing deleted/", &deleted, e))?;
        if let Ok(id) = entry.file_name().to_string_lossy().parse::<u64>() {
            out.insert(id);
        }
    }
    Ok(out)
}

pub(crate) fn tombstones(dir: &Path) -> Result<BTreeSet<u64>> {
    read_tombstones(dir)
}

fn acquire_lock(dir: &Path) -> Result<fs::File> {
    use std::io::{Read, Seek, Write};
    let path = dir.join(LOCK_FILE);
    let mut f = fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| StoreError::io("opening the lock file", &path, e))?;
    match f.try_lock() {
        Ok(()) => {}
        Err(fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = f.read_to_string(&mut holder);
            let holder = holder.trim();
            let holder = if holder.is_empty() {
                String::new()
            } else {
                format!(" ({holder})")
            };
            return Err(StoreError::Locked {
                path: dir.to_path_buf(),
                holder,
            });
        }
        Err(fs::TryLockError::Error(e)) => {
            return Err(StoreError::io("locking the dataset", &path, e));
        }
    }
    let _ = f.set_len(0);
    let _ = f.seek(std::io::SeekFrom::Start(0));
    let _ = write!(f, "pid {}", std::process::id());
    Ok(f)
}

fn random_id() -> String {
    use rand::RngCore;
    let mut bytes = [0u8; 16];
    rand::rng().fill_bytes(&mut bytes);
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic while holding these locks leaves plain data that is still consistent.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_ids_follow_the_residue() {
        let s = Shard { index: 2, count: 4 };
        assert_eq!(next_in_shard(0, s), 2);
        assert_eq!(next_in_shard(2, s), 2);
        assert_eq!(next_in_shard(3, s), 6);
        assert_eq!(next_in_shard(7, Shard::default()), 7);
    }
}
