//! The dataset manifest (`manifest.json`) and the per-episode commit records
//! (`episodes/ep-N/commit.json`), with the file-system primitives that make writing them
//! crash-safe: write to a temporary name, fsync, rename, fsync the directory.
//!
//! The manifest is split in two on purpose. `manifest.json` holds what is true of the whole
//! dataset (format version, id, environment spec, cameras and codec profiles, reward versions,
//! provenance) and is rewritten rarely. Each committed episode carries its own commit record
//! (its row of the episode table plus the size and SHA-256 of every file it owns), so that a
//! commit costs O(1) whatever the dataset's length, and is atomic by one directory rename.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::error::{Result, StoreError};
use super::stats::FeatureStats;
use super::video::CodecProfile;
use crate::spec::{CameraSpec, EnvSpec};

/// The newest on-disk format version this build reads and writes: 3, whose reward tables name
/// each row's episode (`episode_id`). Version 2 added compacted shards (`shards/`); version 1
/// is loose episodes only. Every older version stays readable, and a dataset's manifest is
/// raised to 3 before the first table of the new layout is committed into it, so an older hbl
/// refuses it with a hint instead of misreading it.
pub const FORMAT_VERSION: u32 = 3;
/// The version of a loose episode's commit record as this build writes it (its reward tables
/// have `episode_id`).
pub const LOOSE_FORMAT_VERSION: u32 = 3;
pub const MANIFEST_FILE: &str = "manifest.json";
pub const COMMIT_FILE: &str = "commit.json";
pub const EPISODES_DIR: &str = "episodes";
pub const STAGING_DIR: &str = ".staging";
pub const DELETED_DIR: &str = "deleted";
pub const LOCK_FILE: &str = ".lock";
pub const SHARDS_DIR: &str = "shards";
pub const SHARD_FILE: &str = "shard.json";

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
    /// SHA-256 of each fixed-size chunk, for a video of more than one chunk (absent in records
    /// written before hbl kept them): what lets a reader check a part of the file it fetched
    /// alone, such as one GOP of a remote video.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunks: Option<ChunkDigests>,
}

impl FileEntry {
    /// The entry of `bytes` named `name`, without chunk digests (tables, read whole).
    pub fn of_bytes(name: &str, bytes: &[u8]) -> Self {
        Self {
            name: name.to_string(),
            size_bytes: bytes.len() as u64,
            sha256: sha256_hex(bytes),
            chunks: None,
        }
    }
}

/// The SHA-256 of each `chunk_bytes` bytes of a file (the last chunk shorter).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChunkDigests {
    pub chunk_bytes: u64,
    pub sha256: Vec<String>,
}

/// The smallest chunk of a video's digests: 16 KiB, a few frames of a 64 px episode.
pub const MIN_CHUNK_BYTES: u64 = 16 << 10;
/// The most chunks a file is cut into (their digests take 67 bytes each in its commit record).
pub const MAX_CHUNKS: u64 = 256;

impl ChunkDigests {
    /// The chunk size of a file of `size_bytes`: a power of two of at least `MIN_CHUNK_BYTES`,
    /// large enough for at most `MAX_CHUNKS` chunks.
    pub fn chunk_bytes_for(size_bytes: u64) -> u64 {
        size_bytes
            .div_ceil(MAX_CHUNKS)
            .max(MIN_CHUNK_BYTES)
            .next_power_of_two()
    }

    /// How many chunks the file has.
    pub fn len(&self) -> usize {
        self.sha256.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sha256.is_empty()
    }

    /// The bytes of chunk `c` of a file of `size_bytes`.
    pub fn range(&self, c: usize, size_bytes: u64) -> std::ops::Range<u64> {
        let start = (c as u64).saturating_mul(self.chunk_bytes);
        start.min(size_bytes)..start.saturating_add(self.chunk_bytes).min(size_bytes)
    }

    /// The bytes of chunks `run` of a file of `size_bytes`.
    pub fn run_range(&self, run: &std::ops::Range<usize>, size_bytes: u64) -> std::ops::Range<u64> {
        self.range(run.start, size_bytes).start..self.range(run.end - 1, size_bytes).end
    }

    /// The first chunk of `run` whose bytes, in `bytes` (the run's, back to back), do not hash to
    /// its digest, with the digest they hash to; `None` when all do.
    pub fn first_mismatch(
        &self,
        run: &std::ops::Range<usize>,
        bytes: &[u8],
        size_bytes: u64,
    ) -> Option<(usize, String)> {
        let start = self.run_range(run, size_bytes).start;
        run.clone().find_map(|c| {
            let r = self.range(c, size_bytes);
            let chunk = bytes.get((r.start - start) as usize..(r.end - start) as usize)?;
            let actual = sha256_hex(chunk);
            (actual != self.sha256[c]).then_some((c, actual))
        })
    }

    /// Whether they describe a file of `size_bytes` (their count matches its size).
    pub fn fit(&self, size_bytes: u64) -> bool {
        self.chunk_bytes > 0 && self.len() as u64 == size_bytes.div_ceil(self.chunk_bytes)
    }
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
    /// Undiscounted return per reward version (`"inf"` where finite rewards overflow).
    #[serde(with = "super::stats::non_finite_map")]
    pub returns: BTreeMap<String, f64>,
    /// Frames per camera (always `length + 1`).
    pub frames: BTreeMap<String, u32>,
    pub files: Vec<FileEntry>,
    /// Per-feature statistics of this episode, merged exactly into dataset statistics.
    pub stats: BTreeMap<String, FeatureStats>,
    /// Set once the episode is compacted (format version 2): its step, reward and frame-index
    /// tables are then rows of a shard's tables, and `files` lists only what stays in the
    /// episode directory (the videos). Absent for a loose episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub compacted: Option<CompactedRef>,
}

impl CommitRecord {
    pub fn file(&self, name: &str) -> Option<&FileEntry> {
        self.files.iter().find(|f| f.name == name)
    }
}

/// Where a compacted episode's tables are: its rows of a shard under `shards/`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CompactedRef {
    /// The shard's directory name (`shard-000003`).
    pub shard: String,
    /// The episode's first row in every table of the shard.
    pub row_offset: u64,
    /// Its row count (`length + 1`), the same in every table.
    pub rows: u64,
}

/// `shards/shard-NNNNNN/shard.json`: the members of a shard, the files that hold their tables,
/// and their reward versions.
///
/// Every table of a shard holds the members' rows in member order, in the same row groups (each
/// a run of whole episodes, `row_groups` members long); each file lists the SHA-256 of every row
/// group's bytes and of its footer, so a reader checks one row group, not the whole shard,
/// before it decodes an episode. A compacted episode's returns and reward statistics live here,
/// not in its commit record, so adding a reward version to a shard rewrites two files, whatever
/// the number of members.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardManifest {
    pub format_version: u32,
    /// The directory name, `shard-NNNNNN`.
    pub name: String,
    /// Members in id order (deleted ones included: their rows stay, unread).
    pub episodes: Vec<ShardMember>,
    /// Number of members in each row group, in order (they sum to the member count).
    pub row_groups: Vec<u32>,
    /// Every file of the shard but this one, sorted by name.
    pub files: Vec<ShardFile>,
    /// Reward version → where it is and what it sums to per member.
    pub rewards: BTreeMap<String, ShardReward>,
}

/// One member of a shard.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardMember {
    pub episode_id: u64,
    pub row_offset: u64,
    pub rows: u64,
    /// Digest of the loose tables the member was built from (`tables_digest`): a re-run of an
    /// interrupted compaction points an episode at its shard copy only if they still match.
    pub source_sha256: String,
}

/// A reward version of a shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardReward {
    /// The table (`reward-<name>.parquet`, or `reward-<name>+<n>.parquet` once rewritten, so
    /// a crash never leaves shard.json pointing at a half-replaced file).
    pub file: String,
    /// Per member: its undiscounted return, or null where the member lacks the version (its
    /// rows are then null).
    #[serde(with = "super::stats::non_finite_opt_vec")]
    pub returns: Vec<Option<f64>>,
    /// Per member: statistics of its rewards (the `reward.<name>` feature), null where absent.
    pub stats: Vec<Option<FeatureStats>>,
}

/// One table file of a shard.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardFile {
    pub name: String,
    pub size_bytes: u64,
    pub sha256: String,
    /// Where the footer region starts (just after the last row group).
    pub tail_offset: u64,
    /// SHA-256 of the bytes from `tail_offset` to the end (the Parquet footer).
    pub tail_sha256: String,
    /// SHA-256 of each row group's bytes, in order.
    pub row_groups: Vec<String>,
}

impl ShardManifest {
    pub fn file(&self, name: &str) -> Option<&ShardFile> {
        self.files.iter().find(|f| f.name == name)
    }

    /// Member index of an episode.
    pub fn member(&self, id: u64) -> Option<usize> {
        self.episodes
            .binary_search_by_key(&id, |m| m.episode_id)
            .ok()
    }

    /// Whether member `i` holds reward version `name`.
    pub fn has_reward(&self, i: usize, name: &str) -> bool {
        self.rewards
            .get(name)
            .and_then(|r| r.returns.get(i))
            .is_some_and(Option::is_some)
    }

    /// Copies member `i`'s returns and reward statistics into an episode's record.
    pub fn fill_rewards(&self, i: usize, record: &mut CommitRecord) {
        for (name, r) in &self.rewards {
            if let Some(Some(ret)) = r.returns.get(i) {
                record.returns.insert(name.clone(), *ret);
            }
            if let Some(Some(st)) = r.stats.get(i) {
                record.stats.insert(format!("reward.{name}"), *st);
            }
        }
    }
}

/// The tables of an episode (steps, rewards, frame indexes), as opposed to its videos.
pub fn is_table_file(name: &str) -> bool {
    name == steps_file()
        || (name.starts_with("reward-") && name.ends_with(".parquet"))
        || (name.starts_with("cam-") && name.ends_with(".index.parquet"))
}

/// A digest of the table entries of a commit record (name and SHA-256 of each, in name order).
pub fn tables_digest(record: &CommitRecord) -> String {
    let mut names: Vec<&FileEntry> = record
        .files
        .iter()
        .filter(|f| is_table_file(&f.name))
        .collect();
    names.sort_by(|a, b| a.name.cmp(&b.name));
    let mut text = String::new();
    for f in names {
        text.push_str(&f.name);
        text.push(' ');
        text.push_str(&f.sha256);
        text.push('\n');
    }
    sha256_hex(text.as_bytes())
}

/// Directory name of a shard.
pub fn shard_dir_name(n: u64) -> String {
    format!("shard-{n:06}")
}

/// Parses `shard-000003` back into 3.
pub fn parse_shard_dir_name(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("shard-")?;
    if digits.len() < 6 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

pub fn shards_dir(dir: &Path) -> PathBuf {
    dir.join(SHARDS_DIR)
}

pub fn read_shard_manifest(shard_dir: &Path) -> Result<ShardManifest> {
    let path = shard_dir.join(SHARD_FILE);
    let bytes = read_limited(&path, "a shard manifest", MAX_JSON_BYTES)?;
    let m: ShardManifest = serde_json::from_slice(&bytes).map_err(|e| StoreError::BadManifest {
        path: path.clone(),
        message: e.to_string(),
    })?;
    if m.format_version > FORMAT_VERSION {
        return Err(StoreError::NewerFormat {
            path,
            found: m.format_version,
            supported: FORMAT_VERSION,
        });
    }
    check_shard_names(&m)
        .and_then(|()| check_shard_counts(&m))
        .map_err(|message| StoreError::BadManifest { path, message })?;
    Ok(m)
}

pub fn shard_manifest_json(path: &Path, m: &ShardManifest) -> Result<Vec<u8>> {
    serde_json::to_vec_pretty(m).map_err(|e| StoreError::BadManifest {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// The largest episode id: its directory name (`ep-` and 12 digits) must parse back.
pub const MAX_EPISODE_ID: u64 = 999_999_999_999;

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

/// The most bytes a JSON file of a dataset (manifest, commit record, shard manifest) may hold:
/// far above any real one, and a bound on what a hostile or damaged dataset makes us read.
pub const MAX_JSON_BYTES: u64 = 256 << 20;

/// A file name read from a commit record or shard manifest must be a plain name inside its own
/// directory: joined onto that directory it names a file there and nowhere else (no `/`, no
/// `..`, not absolute, not hidden like the writers' temporary files).
pub fn check_plain_file_name(name: &str) -> std::result::Result<(), String> {
    let mut parts = Path::new(name).components();
    let one_normal =
        matches!(parts.next(), Some(std::path::Component::Normal(_))) && parts.next().is_none();
    if one_normal
        && name.len() <= 255
        && !name.starts_with('.')
        && !name.contains(['/', '\\', '\0', ':'])
    {
        Ok(())
    } else {
        Err(format!(
            "file name {name:?} is not a plain file name inside its directory"
        ))
    }
}

/// Reads a whole file of at most `limit` bytes (a JSON file of the dataset), refusing anything
/// that is not a regular file (a device, a FIFO) or is larger, before reading it.
pub fn read_limited(path: &Path, what: &str, limit: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let f = open_regular(path, what)?;
    let mut bytes = Vec::new();
    f.take(limit.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| StoreError::io(format!("reading {what}"), path, e))?;
    if bytes.len() as u64 > limit {
        return Err(StoreError::BadManifest {
            path: path.to_path_buf(),
            message: format!("{what} is larger than {limit} bytes"),
        });
    }
    Ok(bytes)
}

/// Opens a file for reading after checking it is a regular file: a device or FIFO named by a
/// damaged dataset would otherwise be read without end or block forever.
pub(crate) fn open_regular(path: &Path, what: &str) -> Result<fs::File> {
    let meta =
        fs::metadata(path).map_err(|e| StoreError::io(format!("reading {what}"), path, e))?;
    if !meta.is_file() {
        return Err(StoreError::NotAFile {
            path: path.to_path_buf(),
        });
    }
    fs::File::open(path).map_err(|e| StoreError::io(format!("opening {what}"), path, e))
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
    let bytes = match read_limited(&path, "the manifest", MAX_JSON_BYTES) {
        Ok(b) => b,
        Err(StoreError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            return Err(StoreError::NotADataset {
                path: dir.to_path_buf(),
            });
        }
        Err(e) => return Err(e),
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
    check_manifest_names(&manifest).map_err(|message| StoreError::BadManifest {
        path: path.clone(),
        message,
    })?;
    check_fps(manifest.fps).map_err(|message| StoreError::BadManifest { path, message })?;
    Ok(manifest)
}

/// The most frames per second a dataset may declare: far above any camera, and low enough that
/// every consumer's integer types (LeRobot's `i32` fps, a 1/fps time base) hold it.
pub const MAX_FPS: u32 = 100_000;

/// A frame rate as a rational: both terms positive, at most `MAX_FPS` frames per second.
pub fn check_fps(fps: (u32, u32)) -> std::result::Result<(), String> {
    let (num, den) = fps;
    if num == 0 || den == 0 {
        return Err(format!("frame rate {num}/{den} is not positive"));
    }
    if u64::from(num) > u64::from(den) * u64::from(MAX_FPS) {
        return Err(format!(
            "frame rate {num}/{den} is above {MAX_FPS} frames per second"
        ));
    }
    Ok(())
}

/// Names of the manifest that become file names: the reward versions (camera names are
/// `CameraSpec::validate`'s identifiers), the live one among them.
fn check_manifest_names(manifest: &Manifest) -> std::result::Result<(), String> {
    let reward_name = |name: &str| validate_reward_name(name).map_err(|e| e.to_string());
    reward_name(&manifest.live_reward)?;
    for v in &manifest.reward_versions {
        reward_name(&v.name)?;
    }
    if !manifest
        .reward_versions
        .iter()
        .any(|v| v.name == manifest.live_reward)
    {
        return Err(format!(
            "the live reward version {} is not among the reward versions",
            manifest.live_reward
        ));
    }
    Ok(())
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
    let bytes = read_limited(path, "a commit record", MAX_JSON_BYTES)?;
    parse_commit(path, &bytes)
}

/// The few fields of a commit record a reward write needs, parsed without the rest.
#[derive(Debug, Clone, Deserialize)]
pub struct CommitHead {
    pub format_version: u32,
    pub length: u32,
    #[serde(default)]
    pub compacted: Option<CompactedRef>,
}

pub fn parse_commit_head(path: &Path, bytes: &[u8]) -> Result<CommitHead> {
    let head: CommitHead = serde_json::from_slice(bytes).map_err(|e| StoreError::BadManifest {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    if head.format_version > FORMAT_VERSION {
        return Err(StoreError::NewerFormat {
            path: path.to_path_buf(),
            found: head.format_version,
            supported: FORMAT_VERSION,
        });
    }
    Ok(head)
}

pub fn parse_commit(path: &Path, bytes: &[u8]) -> Result<CommitRecord> {
    let record: CommitRecord =
        serde_json::from_slice(bytes).map_err(|e| StoreError::BadManifest {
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
    check_commit_names(&record).map_err(|message| StoreError::BadManifest {
        path: path.to_path_buf(),
        message,
    })?;
    Ok(record)
}

/// Every name of a commit record that becomes a path: its files, its reward versions, its shard.
fn check_commit_names(record: &CommitRecord) -> std::result::Result<(), String> {
    let mut seen = BTreeSet::new();
    for f in &record.files {
        check_plain_file_name(&f.name)?;
        if !seen.insert(f.name.as_str()) {
            return Err(format!("file {} is listed twice", f.name));
        }
    }
    for version in record.returns.keys() {
        validate_reward_name(version).map_err(|e| e.to_string())?;
    }
    if let Some(c) = &record.compacted
        && parse_shard_dir_name(&c.shard).is_none()
    {
        return Err(format!(
            "shard name {:?} is not a shard directory name (shard-NNNNNN)",
            c.shard
        ));
    }
    Ok(())
}

/// Every name of a shard manifest that becomes a path: its own, its files', its rewards'.
fn check_shard_names(m: &ShardManifest) -> std::result::Result<(), String> {
    if parse_shard_dir_name(&m.name).is_none() {
        return Err(format!(
            "shard name {:?} is not a shard directory name (shard-NNNNNN)",
            m.name
        ));
    }
    let mut seen = BTreeSet::new();
    for f in &m.files {
        check_plain_file_name(&f.name)?;
        if !seen.insert(f.name.as_str()) {
            return Err(format!("file {} is listed twice", f.name));
        }
    }
    for (version, r) in &m.rewards {
        validate_reward_name(version).map_err(|e| e.to_string())?;
        check_plain_file_name(&r.file)?;
        if m.file(&r.file).is_none() {
            return Err(format!(
                "reward version {version} names {}, which is not listed",
                r.file
            ));
        }
        if r.returns.len() != m.episodes.len() || r.stats.len() != m.episodes.len() {
            return Err(format!(
                "reward version {version} lists {} returns and {} statistics for {} members",
                r.returns.len(),
                r.stats.len(),
                m.episodes.len()
            ));
        }
    }
    Ok(())
}

/// The counts of a shard manifest, with checked arithmetic: members in id order with
/// contiguous rows (each an episode's `length + 1`, so at most 2^32), row groups that are
/// non-empty and hold exactly the members.
fn check_shard_counts(m: &ShardManifest) -> std::result::Result<(), String> {
    let mut offset = 0u64;
    for (i, member) in m.episodes.iter().enumerate() {
        if member.row_offset != offset || member.rows == 0 || member.rows > 1 << 32 {
            return Err(format!(
                "member {i} (episode {}) has rows {}+{}, expected to start at {offset}",
                member.episode_id, member.row_offset, member.rows
            ));
        }
        offset = offset
            .checked_add(member.rows)
            .ok_or_else(|| format!("member {i}'s rows overflow"))?;
        if i > 0 && m.episodes[i - 1].episode_id >= member.episode_id {
            return Err(format!(
                "members are not in id order at episode {}",
                member.episode_id
            ));
        }
    }
    let members: u64 = m.row_groups.iter().map(|&n| u64::from(n)).sum();
    if members != m.episodes.len() as u64 || m.row_groups.contains(&0) {
        return Err(format!(
            "row groups hold {members} members, the shard lists {}",
            m.episodes.len()
        ));
    }
    Ok(())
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
    hex(&Sha256::digest(bytes))
}

/// Size and SHA-256 of a file, streamed so memory stays bounded.
pub fn hash_file(path: &Path) -> Result<(u64, String)> {
    let f =
        fs::File::open(path).map_err(|e| StoreError::io("opening a file to hash it", path, e))?;
    hash_reader(path, f)
}

/// The entry of the file at `path` named `name`, with the digests of its chunks when it has
/// more than one (`ChunkDigests::chunk_bytes_for`): one pass over the file.
pub fn chunked_entry(path: &Path, name: &str) -> Result<FileEntry> {
    let f =
        fs::File::open(path).map_err(|e| StoreError::io("opening a file to hash it", path, e))?;
    chunked_entry_of(path, name, f)
}

/// `chunked_entry` of the file `f`, open at `path`.
fn chunked_entry_of(path: &Path, name: &str, mut f: fs::File) -> Result<FileEntry> {
    use std::io::Read;
    let size_bytes = f
        .metadata()
        .map_err(|e| StoreError::io("reading a file's size", path, e))?
        .len();
    let chunk_bytes = ChunkDigests::chunk_bytes_for(size_bytes);
    let mut whole = Sha256::new();
    let mut digests = Vec::new();
    let mut buf = vec![0u8; chunk_bytes as usize];
    let mut read = 0u64;
    loop {
        let mut filled = 0;
        while filled < buf.len() {
            let n = f
                .read(&mut buf[filled..])
                .map_err(|e| StoreError::io("reading a file to hash it", path, e))?;
            if n == 0 {
                break;
            }
            filled += n;
        }
        if filled == 0 {
            break;
        }
        whole.update(&buf[..filled]);
        digests.push(sha256_hex(&buf[..filled]));
        read += filled as u64;
        if filled < buf.len() {
            break;
        }
    }
    if read != size_bytes {
        return Err(StoreError::Size {
            path: path.to_path_buf(),
            expected: size_bytes,
            actual: read,
        });
    }
    Ok(FileEntry {
        name: name.to_string(),
        size_bytes,
        sha256: hex(&whole.finalize()),
        chunks: (digests.len() > 1).then_some(ChunkDigests {
            chunk_bytes,
            sha256: digests,
        }),
    })
}

fn hex(digest: &[u8]) -> String {
    let mut s = String::with_capacity(64);
    for b in digest {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

fn hash_reader(path: &Path, mut f: impl std::io::Read) -> Result<(u64, String)> {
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
    Ok((size, hex(&hasher.finalize())))
}

/// Reads a whole (small) episode file and checks it against its commit-record entry. Its size
/// is checked first, so the read is bounded by the listed size whatever is at the path.
pub fn read_checked(path: &Path, entry: &FileEntry) -> Result<Vec<u8>> {
    let bytes = read_listed(path, entry.size_bytes)?;
    check_bytes(path, entry, &bytes)?;
    Ok(bytes)
}

/// A whole listed file, read no further than its listed size (checked before reading).
pub fn read_listed(path: &Path, size_bytes: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let f = open_listed(path, size_bytes)?;
    let mut bytes = Vec::new();
    f.take(size_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| StoreError::io("reading a listed file", path, e))?;
    Ok(bytes)
}

/// Opens a listed file after checking it is a regular file of the listed size.
pub fn open_listed(path: &Path, size_bytes: u64) -> Result<fs::File> {
    let f = open_regular(path, "a listed file")?;
    let actual = f
        .metadata()
        .map_err(|e| StoreError::io("reading a file's size", path, e))?
        .len();
    if actual != size_bytes {
        return Err(StoreError::Size {
            path: path.to_path_buf(),
            expected: size_bytes,
            actual,
        });
    }
    Ok(f)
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

/// Checks a file on disk against its entry without holding it in memory, reading no more than
/// one byte past its listed size; its chunk digests too, where it lists them.
pub fn check_file(path: &Path, entry: &FileEntry) -> Result<()> {
    use std::io::Read;
    if let Some(chunks) = &entry.chunks {
        return check_chunked_file(path, entry, chunks);
    }
    let f = open_listed(path, entry.size_bytes)?;
    let (size, sha) = hash_reader(path, f.take(entry.size_bytes.saturating_add(1)))?;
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

/// `check_file` of an entry with chunk digests: the whole file's SHA-256 and each chunk's.
fn check_chunked_file(path: &Path, entry: &FileEntry, chunks: &ChunkDigests) -> Result<()> {
    check_chunk_layout(path, entry, chunks)?;
    let actual = chunked_entry_of(path, &entry.name, open_listed(path, entry.size_bytes)?)?;
    if actual.size_bytes != entry.size_bytes {
        return Err(StoreError::Size {
            path: path.to_path_buf(),
            expected: entry.size_bytes,
            actual: actual.size_bytes,
        });
    }
    if actual.sha256 != entry.sha256 {
        return Err(StoreError::Checksum {
            path: path.to_path_buf(),
            expected: entry.sha256.clone(),
            actual: actual.sha256,
        });
    }
    let digests = actual.chunks.map(|c| c.sha256).unwrap_or_default();
    for (c, (want, got)) in chunks.sha256.iter().zip(&digests).enumerate() {
        if want != got {
            return Err(chunk_mismatch(path, entry, chunks, c, got));
        }
    }
    Ok(())
}

/// Refuses chunk digests whose size or count do not fit the file they describe, or whose size is
/// not the one this build writes for the file (`ChunkDigests::chunk_bytes_for`).
pub fn check_chunk_layout(path: &Path, entry: &FileEntry, chunks: &ChunkDigests) -> Result<()> {
    if chunks.fit(entry.size_bytes)
        && chunks.chunk_bytes == ChunkDigests::chunk_bytes_for(entry.size_bytes)
    {
        return Ok(());
    }
    Err(StoreError::BadManifest {
        path: path.to_path_buf(),
        message: format!(
            "the commit record lists {} chunk digests of {} bytes for a file of {} bytes",
            chunks.len(),
            chunks.chunk_bytes,
            entry.size_bytes
        ),
    })
}

/// The error of chunk `c` of the file at `path` hashing to `actual`.
pub fn chunk_mismatch(
    path: &Path,
    entry: &FileEntry,
    chunks: &ChunkDigests,
    c: usize,
    actual: &str,
) -> StoreError {
    let range = chunks.range(c, entry.size_bytes);
    StoreError::RangeChecksum {
        path: path.to_path_buf(),
        what: format!("chunk {c} (bytes {}..{})", range.start, range.end),
        listed_in: "the commit record",
        expected: chunks.sha256.get(c).cloned().unwrap_or_default(),
        actual: actual.to_string(),
    }
}

pub fn episodes_dir(dir: &Path) -> PathBuf {
    dir.join(EPISODES_DIR)
}

/// The ids in `deleted/` (tombstones of deleted episodes).
pub fn read_tombstones(dir: &Path) -> Result<BTreeSet<u64>> {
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

    #[test]
    fn a_file_of_several_chunks_lists_their_digests_and_one_chunk_lists_none() {
        assert_eq!(ChunkDigests::chunk_bytes_for(0), MIN_CHUNK_BYTES);
        assert_eq!(ChunkDigests::chunk_bytes_for(100 << 20), 512 << 10);
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("cam-rgb.mp4");
        let bytes: Vec<u8> = (0..40_000u32).map(|i| (i * 7 % 251) as u8).collect();
        fs::write(&path, &bytes).unwrap();
        let entry = chunked_entry(&path, "cam-rgb.mp4").unwrap();
        assert_eq!(entry.sha256, sha256_hex(&bytes));
        let chunks = entry.chunks.clone().unwrap();
        assert_eq!((chunks.chunk_bytes, chunks.len()), (16384, 3));
        assert_eq!(chunks.range(2, 40_000), 32768..40_000);
        assert_eq!(chunks.sha256[2], sha256_hex(&bytes[32768..]));
        assert!(chunks.fit(40_000) && !chunks.fit(50_000));
        check_file(&path, &entry).unwrap();
        let run = 1..3;
        let part = &bytes[16384..];
        assert_eq!(chunks.run_range(&run, 40_000), 16384..40_000);
        assert_eq!(chunks.first_mismatch(&run, part, 40_000), None);
        let mut damaged = part.to_vec();
        damaged[20_000] ^= 1;
        assert_eq!(
            chunks.first_mismatch(&run, &damaged, 40_000).map(|m| m.0),
            Some(2)
        );
        // A digest that disagrees with the file is named by its chunk.
        let mut wrong = entry.clone();
        if let Some(c) = wrong.chunks.as_mut() {
            c.sha256[1] = "0".repeat(64);
        }
        let err = check_file(&path, &wrong).unwrap_err().to_string();
        assert!(err.contains("chunk 1 (bytes 16384..32768)"), "{err}");
        fs::write(&path, &bytes[..1000]).unwrap();
        assert!(chunked_entry(&path, "x").unwrap().chunks.is_none());
    }
}
