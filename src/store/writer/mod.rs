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
//!
//! This file is the `DatasetWriter` lifecycle (create, open, begin, delete, the manifest);
//! `episode` is `EpisodeWriter` and its commit, `import` copies episodes of another dataset,
//! and reward versions written later are in `store::rewards`.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use super::error::{Result, StoreError};
use super::manifest::{
    self, COMMIT_FILE, CameraConfig, CommitRecord, DELETED_DIR, EPISODES_DIR, LOCK_FILE,
    LOOSE_FORMAT_VERSION, Manifest, Provenance, RewardVersion, STAGING_DIR, Shard,
};
use super::tables::StepColumns;
use super::video::VideoWriter;
use crate::spec::EnvSpec;

mod episode;
mod import;

pub use episode::EpisodeWriter;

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
        manifest::check_fps(config.fps).map_err(StoreError::Config)?;
        manifest::validate_reward_name(&config.live_reward.name)?;
        // Checked before the lock, so that a directory in use gains no lock file, and again
        // under it: another creator may have finished in between.
        refuse_occupied(dir, false)?;
        fs::create_dir_all(dir)
            .map_err(|e| StoreError::io("creating the dataset directory", dir, e))?;
        let lock = acquire_lock(dir)?;
        refuse_occupied(dir, true)?;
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
        let staged = match fs::symlink_metadata(&staging) {
            Ok(m) if m.is_dir() => true,
            Ok(_) => return Err(StoreError::StagingNotADirectory { path: staging }),
            Err(_) => false,
        };
        if staged {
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
        let deleted = manifest::read_tombstones(dir)?;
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
            if id > manifest::MAX_EPISODE_ID {
                return Err(StoreError::BadEpisode {
                    episode: id,
                    message: format!(
                        "id is past the largest episode id, {}",
                        manifest::MAX_EPISODE_ID
                    ),
                });
            }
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

/// Fsyncs files and directories from several threads at once, so the file system can group
/// their journal commits (a `syncfs` would also flush every other process's dirty data).
pub(super) fn sync_paths(paths: &[PathBuf]) -> Result<()> {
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

fn next_in_shard(from: u64, shard: Shard) -> u64 {
    let n = u64::from(shard.count);
    let k = u64::from(shard.index);
    let base = from - from % n + k;
    if base >= from { base } else { base + n }
}

/// Refuses a directory that holds a dataset, or anything at all but (`locked`: once we hold
/// it) the lock file.
fn refuse_occupied(dir: &Path, locked: bool) -> Result<()> {
    if dir.join(manifest::MANIFEST_FILE).exists() {
        return Err(StoreError::AlreadyExists {
            path: dir.to_path_buf(),
        });
    }
    if let Ok(entries) = fs::read_dir(dir)
        && entries
            .flatten()
            .any(|e| !(locked && e.file_name() == LOCK_FILE))
    {
        return Err(StoreError::Config(format!(
            "{} exists and is not empty; hint: choose a new directory",
            dir.display()
        )));
    }
    Ok(())
}

/// Takes the dataset's write lock: an advisory OS lock on `.lock` (`flock` on Linux), released
/// when the file is closed, also by a crash. The file then says who holds it (`pid N on HOST`),
/// for the message another writer gets; the lock itself is the OS's, not the file's text.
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
    // Overwrite, then cut: a writer refused meanwhile reads an old holder or the new one,
    // never an empty file (it may still find none in a lock file created a moment ago).
    let holder = format!("pid {} on {}", std::process::id(), host_name());
    let _ = f.seek(std::io::SeekFrom::Start(0));
    let _ = f.write_all(holder.as_bytes());
    let _ = f.set_len(holder.len() as u64);
    Ok(f)
}

/// This machine's name, for the lock file (`unknown host` where it cannot be read).
fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .or_else(|| std::env::var("COMPUTERNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "unknown host".into())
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
