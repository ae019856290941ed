//! The dataset manifest (`manifest.json`) and the per-episode commit records
//! (`episodes/ep-N/commit.json`), with the file-system primitives that make writing them
//! crash-safe: write to a temporary name, fsync, rename, fsync the directory.
//!
//! The manifest is split in two on purpose. `manifest.json` holds what is true of the whole
//! dataset (format version, id, environment spec, cameras and codec profiles, reward versions,
//! provenance) and is rewritten rarely. Each committed episode carries its own commit record
//! (its row of the episode table plus the size and SHA-256 of every file it owns), so that a
//! commit costs O(1) whatever the dataset's length, and is atomic by one directory rename.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::error::{Result, StoreError};
use super::stats::FeatureStats;
use super::video::CodecProfile;
use crate::spec::{CameraSpec, EnvSpec};

/// The on-disk format version this build writes and the newest it reads.
pub const FORMAT_VERSION: u32 = 1;
pub const MANIFEST_FILE: &str = "manifest.json";
pub const COMMIT_FILE: &str = "commit.json";
pub const EPISODES_DIR: &str = "episodes";
pub const STAGING_DIR: &str = ".staging";
pub const DELETED_DIR: &str = "deleted";
pub const LOCK_FILE: &str = ".lock";

/// Dataset-level facts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    /// Random 128-bit id in hex, fixed at creation.
    pub dataset_id: String,
    pub env: EnvSpec,
    pub cameras: Vec<CameraConfig>,
    /// Frames per second of every camera stream, as a rational (numerator, denominator).
    pub fps: (u32, u32),
    /// Episode ids this dataset may hold: `id % count == index`, so shards merge without
    /// renumbering.
    pub shard: Shard,
    /// The reward version the live environment produced while recording.
    pub live_reward: String,
    /// Every reward version stored beside the steps, in the order they were added.
    pub reward_versions: Vec<RewardVersion>,
    /// One entry per command that changed the dataset.
    pub provenance: Vec<Provenance>,
}

/// A camera stream and the codec profile it is stored with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraConfig {
    #[serde(flatten)]
    pub spec: CameraSpec,
    pub profile: CodecProfile,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Default for Shard {
    fn default() -> Self {
        Shard { index: 0, count: 1 }
    }
}

impl Shard {
    pub fn owns(&self, episode_id: u64) -> bool {
        episode_id % u64::from(self.count) == u64::from(self.index)
    }
}

/// A named reward version: where its numbers came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardVersion {
    /// Name used on the command line and in file names (`v1`, `v2`, `my-weights`).
    pub name: String,
    /// The reward function's registry name and version (e.g. `needle/v1`).
    pub function: String,
    /// The parameters as JSON (may be `{}`).
    pub params: serde_json::Value,
    /// SHA-256 of the function name and canonical parameter JSON.
    pub params_sha256: String,
}

impl RewardVersion {
    pub fn new(name: &str, function: &str, params: serde_json::Value) -> Self {
        let digest = sha256_hex(format!("{function}\n{params}").as_bytes());
        RewardVersion {
            name: name.into(),
            function: function.into(),
            params,
            params_sha256: digest,
        }
    }
}

/// Who changed the dataset, with what, when.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub hbl_version: String,
    pub command_line: Vec<String>,
    pub time_unix_s: u64,
}

impl Provenance {
    /// The running process's version, arguments and wall-clock time.
    pub fn current() -> Self {
        let time_unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        Provenance {
            hbl_version: env!("CARGO_PKG_VERSION").to_string(),
            command_line: std::env::args().collect(),
            time_unix_s,
        }
    }
}

/// One file owned by an episode.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    /// Name inside the episode directory.
    pub name: String,
    pub size_bytes: u64,
    pub sha256: String,
}

/// One row of the episode table, plus the files that hold the episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommitRecord {
    pub format_version: u32,
    /// Stable id; never reused or renumbered.
    pub episode_id: u64,
    pub env: String,
    pub seed: u64,
    pub policy: String,
    /// Number of actions taken (the step table has `length + 1` rows).
    pub length: u32,
    pub terminated: bool,
    pub truncated: bool,
    pub success: bool,
    /// Undiscounted return per reward version.
    pub returns: BTreeMap<String, f64>,
    /// Frames per camera (always `length + 1`).
    pub frames: BTreeMap<String, u32>,
    pub files: Vec<FileEntry>,
    /// Per-feature statistics of this episode, merged exactly into dataset statistics.
    pub stats: BTreeMap<String, FeatureStats>,
}

impl CommitRecord {
    pub fn file(&self, name: &str) -> Option<&FileEntry> {
        self.files.iter().find(|f| f.name == name)
    }
}

/// Directory name of an episode: zero-padded so a listing sorts by id.
pub fn episode_dir_name(id: u64) -> String {
    format!("ep-{id:012}")
}

/// Parses `ep-000000000042` back into 42.
pub fn parse_episode_dir_name(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("ep-")?;
    if digits.len() != 12 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

pub fn steps_file() -> &'static str {
    "steps.parquet"
}

pub fn reward_file(name: &str) -> String {
    format!("reward-{name}.parquet")
}

pub fn video_file(camera: &str, ext: &str) -> String {
    format!("cam-{camera}.{ext}")
}

pub fn frame_index_file(camera: &str) -> String {
    format!("cam-{camera}.index.parquet")
}

/// Reward version names become file names: keep them tame.
pub fn validate_reward_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_' || b == b'.')
        && !name.starts_with('.');
    if ok {
        Ok(())
    } else {
        Err(StoreError::Config(format!(
            "reward version name {name:?} must be 1-64 of [A-Za-z0-9._-], not starting with '.'"
        )))
    }
}

pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = match fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(StoreError::NotADataset {
                path: dir.to_path_buf(),
            });
        }
        Err(e) => return Err(StoreError::io("reading the manifest", &path, e)),
    };
    // Check the version before the full schema, so a newer format says so instead of
    // failing on a field it added.
    let value: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| StoreError::BadManifest {
            path: path.clone(),
            message: e.to_string(),
        })?;
    let found = value
        .get("format_version")
        .and_then(|v| v.as_u64())
        .ok_or_else(|| StoreError::BadManifest {
            path: path.clone(),
            message: "no integer format_version".into(),
        })?;
    if found > u64::from(FORMAT_VERSION) {
        return Err(StoreError::NewerFormat {
            path,
            found: found as u32,
            supported: FORMAT_VERSION,
        });
    }
    let manifest: Manifest =
        serde_json::from_value(value).map_err(|e| StoreError::BadManifest {
            path: path.clone(),
            message: e.to_string(),
        })?;
    manifest
        .env
        .validate()
        .map_err(|message| StoreError::BadManifest {
            path: path.clone(),
            message,
        })?;
    for c in &manifest.cameras {
        c.spec
            .validate()
            .map_err(|message| StoreError::BadManifest {
                path: path.clone(),
                message,
            })?;
    }
    if manifest.shard.count == 0 || manifest.shard.index >= manifest.shard.count {
        return Err(StoreError::BadManifest {
            path,
            message: format!(
                "shard {}/{} is not a valid K/N",
                manifest.shard.index, manifest.shard.count
            ),
        });
    }
    Ok(manifest)
}

pub fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<()> {
    let path = dir.join(MANIFEST_FILE);
    let json = serde_json::to_vec_pretty(manifest).map_err(|e| StoreError::BadManifest {
        path: path.clone(),
        message: e.to_string(),
    })?;
    write_atomic(&path, &json)
}

pub fn read_commit(path: &Path) -> Result<CommitRecord> {
    let bytes = fs::read(path).map_err(|e| StoreError::io("reading a commit record", path, e))?;
    let record: CommitRecord =
        serde_json::from_slice(&bytes).map_err(|e| StoreError::BadManifest {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    if record.format_version > FORMAT_VERSION {
        return Err(StoreError::NewerFormat {
            path: path.to_path_buf(),
            found: record.format_version,
            supported: FORMAT_VERSION,
        });
    }
    Ok(record)
}

/// Writes `bytes` to `path` so that a crash leaves either the old file or the new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let parent = path.parent().unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    {
        let mut f = fs::File::create(&tmp)
            .map_err(|e| StoreError::io("creating a temporary file", &tmp, e))?;
        f.write_all(bytes)
            .map_err(|e| StoreError::io("writing a temporary file", &tmp, e))?;
        f.sync_all()
            .map_err(|e| StoreError::io("syncing a temporary file", &tmp, e))?;
    }
    fs::rename(&tmp, path).map_err(|e| StoreError::io("renaming into place", path, e))?;
    sync_dir(parent)
}

/// Writes a new file and fsyncs it (for files inside a staging directory).
pub fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = fs::File::create(path).map_err(|e| StoreError::io("creating a file", path, e))?;
    f.write_all(bytes)
        .map_err(|e| StoreError::io("writing a file", path, e))?;
    f.sync_all()
        .map_err(|e| StoreError::io("syncing a file", path, e))
}

pub fn sync_dir(dir: &Path) -> Result<()> {
    let f = fs::File::open(dir)
        .map_err(|e| StoreError::io("opening a directory to sync it", dir, e))?;
    f.sync_all()
        .map_err(|e| StoreError::io("syncing a directory", dir, e))
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    let mut s = String::with_capacity(64);
    for b in digest {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

/// Size and SHA-256 of a file, streamed so memory stays bounded.
pub fn hash_file(path: &Path) -> Result<(u64, String)> {
    use std::io::Read;
    let mut f =
        fs::File::open(path).map_err(|e| StoreError::io("opening a file to hash it", path, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut size = 0u64;
    loop {
        let n = f
            .read(&mut buf)
            .map_err(|e| StoreError::io("reading a file to hash it", path, e))?;
        if n == 0 {
            break;
        }
        size += n as u64;
        hasher.update(&buf[..n]);
    }
    let digest = hasher.finalize();
    let mut s = String::with_capacity(64);
    for b in digest {
        s.push_str(&format!("{b:02x}"));
    }
    Ok((size, s))
}

/// Reads a whole (small) episode file and checks it against its commit-record entry.
pub fn read_checked(path: &Path, entry: &FileEntry) -> Result<Vec<u8>> {
    let bytes = fs::read(path).map_err(|e| StoreError::io("reading an episode file", path, e))?;
    check_bytes(path, entry, &bytes)?;
    Ok(bytes)
}

pub fn check_bytes(path: &Path, entry: &FileEntry, bytes: &[u8]) -> Result<()> {
    if bytes.len() as u64 != entry.size_bytes {
        return Err(StoreError::Size {
            path: path.to_path_buf(),
            expected: entry.size_bytes,
            actual: bytes.len() as u64,
        });
    }
    let actual = sha256_hex(bytes);
    if actual != entry.sha256 {
        return Err(StoreError::Checksum {
            path: path.to_path_buf(),
            expected: entry.sha256.clone(),
            actual,
        });
    }
    Ok(())
}

/// Checks a file on disk against its entry without holding it in memory.
pub fn check_file(path: &Path, entry: &FileEntry) -> Result<()> {
    let (size, sha) = hash_file(path)?;
    if size != entry.size_bytes {
        return Err(StoreError::Size {
            path: path.to_path_buf(),
            expected: entry.size_bytes,
            actual: size,
        });
    }
    if sha != entry.sha256 {
        return Err(StoreError::Checksum {
            path: path.to_path_buf(),
            expected: entry.sha256.clone(),
            actual: sha,
        });
    }
    Ok(())
}

pub fn episodes_dir(dir: &Path) -> PathBuf {
    dir.join(EPISODES_DIR)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_dir_names_round_trip_and_sort() {
        assert_eq!(episode_dir_name(42), "ep-000000000042");
        assert_eq!(parse_episode_dir_name("ep-000000000042"), Some(42));
        assert_eq!(parse_episode_dir_name("ep-42"), None);
        assert_eq!(parse_episode_dir_name("ep-00000000004x"), None);
        assert!(episode_dir_name(9) < episode_dir_name(10));
    }

    #[test]
    fn reward_names_are_file_safe() {
        assert!(validate_reward_name("v2").is_ok());
        assert!(validate_reward_name("my.weights-3").is_ok());
        assert!(validate_reward_name("../x").is_err());
        assert!(validate_reward_name("").is_err());
        assert!(validate_reward_name(".hidden").is_err());
    }

    #[test]
    fn reward_version_hash_depends_on_params() {
        let a = RewardVersion::new("v2", "needle/v2", serde_json::json!({"alpha": 10.0}));
        let b = RewardVersion::new("v2", "needle/v2", serde_json::json!({"alpha": 11.0}));
        assert_ne!(a.params_sha256, b.params_sha256);
        assert_eq!(a.params_sha256.len(), 64);
    }
}
