//! `pull`: a remote dataset mirrored into a local directory, which every verb then reads as a
//! local dataset.
//!
//! The mirror holds the remote's manifest, tombstones, card and committed episodes, nothing
//! else: an episode is downloaded into `.staging/` (under the dataset lock), each object checked
//! against its commit record's size and SHA-256, and renamed into `episodes/` whole, as a local
//! writer commits; an episode whose local commit record is byte-identical to the remote's is
//! kept as it is; a local episode the remote does not hold (tombstoned there, or a local
//! append whose push lost its ids) is removed, so the mirror is what the remote serves.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use bytes::Bytes;
use serde::Serialize;

use super::{Remote, RemoteError, Result};
use crate::store::{self, manifest};

/// What a pull did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PullSummary {
    pub url: String,
    pub dir: PathBuf,
    /// Committed episodes the mirror now holds.
    pub episodes: usize,
    pub episodes_downloaded: usize,
    /// Episodes already mirrored unchanged.
    pub episodes_reused: usize,
    /// Local episodes removed because the remote does not hold them.
    pub episodes_removed: usize,
    pub files_downloaded: usize,
    pub bytes_downloaded: u64,
}

/// The remote's committed episodes: id → the names of the objects in its directory.
pub(super) fn committed_episodes(remote: &Remote) -> Result<BTreeMap<u64, BTreeSet<String>>> {
    let mut by_id: BTreeMap<u64, BTreeSet<String>> = BTreeMap::new();
    for obj in remote.list(manifest::EPISODES_DIR)? {
        let mut parts = obj.rel.splitn(3, '/');
        let (_, Some(ep), Some(name)) = (parts.next(), parts.next(), parts.next()) else {
            continue;
        };
        if let Some(id) = manifest::parse_episode_dir_name(ep) {
            by_id.entry(id).or_default().insert(name.to_string());
        }
    }
    by_id.retain(|_, names| names.contains(manifest::COMMIT_FILE));
    Ok(by_id)
}

/// The ids the remote's `deleted/` names.
pub(super) fn remote_tombstones(remote: &Remote) -> Result<BTreeSet<u64>> {
    Ok(remote
        .list(manifest::DELETED_DIR)?
        .iter()
        .filter_map(|o| o.rel.rsplit('/').next()?.parse::<u64>().ok())
        .collect())
}

/// Which files a pull brings into the mirror.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PullFiles {
    /// Every listed file: the mirror is a complete dataset.
    All,
    /// Commit records only: the files are fetched when a reader first needs them, through
    /// `RemoteSource` (register it for the mirror).
    CommitRecordsOnly,
}

/// Mirrors `remote` into `dir` (new, empty, or an earlier mirror of the same dataset), every
/// file included.
pub fn pull(remote: &Remote, dir: &Path, on_episode: &dyn Fn()) -> Result<PullSummary> {
    pull_with(remote, dir, PullFiles::All, on_episode)
}

/// Mirrors `remote` into `dir` with the files `files` says.
pub fn pull_with(
    remote: &Remote,
    dir: &Path,
    files: PullFiles,
    on_episode: &dyn Fn(),
) -> Result<PullSummary> {
    let url = remote.url().clone();
    let manifest_bytes =
        remote
            .get(manifest::MANIFEST_FILE)?
            .ok_or_else(|| RemoteError::NotADataset {
                url: url.to_string(),
            })?;
    prepare_dir(dir, &manifest_bytes, &url.to_string())?;
    // Checks the remote manifest as any manifest is checked (version, spec, names).
    let writer = lock_mirror(dir)?;
    let mut summary = PullSummary {
        url: url.to_string(),
        dir: dir.to_path_buf(),
        ..PullSummary::default()
    };
    let tombstones = remote_tombstones(remote)?;
    for id in &tombstones {
        let rel = format!("{}/{id}", manifest::DELETED_DIR);
        let path = dir.join(&rel);
        if !path.exists() {
            let tombstone = remote.get(&rel)?.unwrap_or_default();
            manifest::write_synced(&path, &tombstone)?;
        }
    }
    let committed = committed_episodes(remote)?;
    let episodes_dir = manifest::episodes_dir(dir);
    for_each_live_commit(remote, &committed, &tombstones, |id, commit| {
        match fetch_episode(remote, dir, id, commit, files)? {
            Fetched::Reused => summary.episodes_reused += 1,
            Fetched::Downloaded { files, bytes } => {
                summary.episodes_downloaded += 1;
                summary.files_downloaded += files;
                summary.bytes_downloaded += bytes;
            }
        }
        summary.episodes += 1;
        on_episode();
        Ok(())
    })?;
    for entry in fs::read_dir(&episodes_dir)
        .map_err(|e| RemoteError::io("listing the mirror's episodes", &episodes_dir, e))?
    {
        let entry = entry
            .map_err(|e| RemoteError::io("listing the mirror's episodes", &episodes_dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let keep = manifest::parse_episode_dir_name(&name)
            .is_some_and(|id| committed.contains_key(&id) && !tombstones.contains(&id));
        if !keep {
            fs::remove_dir_all(entry.path()).map_err(|e| {
                RemoteError::io(
                    "removing an episode the remote does not hold",
                    &entry.path(),
                    e,
                )
            })?;
            summary.episodes_removed += 1;
        }
    }
    if let Some(card) = remote.get(store::CARD_FILE)? {
        manifest::write_atomic(&dir.join(store::CARD_FILE), &card)?;
    }
    drop(writer);
    Ok(summary)
}

/// How long a pull waits for another pull (or a recording) of the same mirror to finish.
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(120);

/// Takes the mirror's writer lock, waiting up to `LOCK_WAIT` while another process holds it
/// (two readers of one remote dataset pull into one mirror, one after the other).
fn lock_mirror(dir: &Path) -> Result<store::DatasetWriter> {
    let start = std::time::Instant::now();
    let mut said = false;
    loop {
        match store::DatasetWriter::open(dir) {
            Err(store::StoreError::Locked { .. }) if start.elapsed() < LOCK_WAIT => {
                if !said {
                    tracing::info!(dir = %dir.display(), "waiting for another process using the mirror");
                    said = true;
                }
                std::thread::sleep(std::time::Duration::from_millis(250));
            }
            other => return Ok(other?),
        }
    }
}

/// Creates `dir` with the remote's manifest, or checks that it mirrors that manifest already.
fn prepare_dir(dir: &Path, manifest_bytes: &Bytes, url: &str) -> Result<()> {
    let manifest_path = dir.join(manifest::MANIFEST_FILE);
    match fs::read(&manifest_path) {
        Ok(local) if local == manifest_bytes.as_ref() => return Ok(()),
        Ok(local) if super::same_dataset(&local, manifest_bytes) => {
            // A local append noted itself in the provenance: the remote's manifest wins.
            manifest::write_atomic(&manifest_path, manifest_bytes)?;
            return Ok(());
        }
        Ok(_) => {
            return Err(RemoteError::MirrorOfOther {
                url: url.to_string(),
                dir: dir.to_path_buf(),
            });
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => {
            return Err(RemoteError::io(
                "reading the mirror's manifest",
                &manifest_path,
                e,
            ));
        }
    }
    let not_empty = fs::read_dir(dir).is_ok_and(|mut entries| entries.next().is_some());
    if not_empty {
        return Err(RemoteError::Store(store::StoreError::AlreadyExists {
            path: dir.to_path_buf(),
        }));
    }
    for sub in [
        manifest::EPISODES_DIR,
        manifest::DELETED_DIR,
        manifest::STAGING_DIR,
    ] {
        let p = dir.join(sub);
        fs::create_dir_all(&p).map_err(|e| RemoteError::io("creating the mirror", &p, e))?;
    }
    manifest::write_atomic(&manifest_path, manifest_bytes)?;
    Ok(())
}

enum Fetched {
    Reused,
    Downloaded { files: usize, bytes: u64 },
}

/// Commit records fetched together (their requests `CONCURRENT_REQUESTS` at a time).
const COMMIT_CHUNK: usize = 64;

/// Calls `f` with each committed, not deleted episode's id and commit record bytes (`None`
/// where it vanished since the listing), in id order. The records are fetched a chunk at a
/// time: their requests in flight together, memory bounded.
pub(super) fn for_each_live_commit(
    remote: &Remote,
    committed: &BTreeMap<u64, BTreeSet<String>>,
    tombstones: &BTreeSet<u64>,
    mut f: impl FnMut(u64, Option<Bytes>) -> Result<()>,
) -> Result<()> {
    let live: Vec<u64> = committed
        .keys()
        .copied()
        .filter(|id| !tombstones.contains(id))
        .collect();
    for chunk in live.chunks(COMMIT_CHUNK) {
        let commits = fetch_commits(remote, chunk)?;
        for (&id, commit) in chunk.iter().zip(commits) {
            f(id, commit)?;
        }
    }
    Ok(())
}

/// The path of episode `id`'s commit record inside the dataset.
pub(super) fn commit_rel(id: u64) -> String {
    format!(
        "{}/{}/{}",
        manifest::EPISODES_DIR,
        manifest::episode_dir_name(id),
        manifest::COMMIT_FILE
    )
}

/// The commit records of remote episodes `ids`, fetched together (each `None` where it
/// vanished since the listing), in the order asked.
fn fetch_commits(remote: &Remote, ids: &[u64]) -> Result<Vec<Option<Bytes>>> {
    let rels: Vec<String> = ids.iter().map(|&id| commit_rel(id)).collect();
    remote.get_many(&rels)
}

/// The commit record of remote episode `id` (its bytes as fetched), parsed with the store's
/// checks of hostile input.
pub(super) fn remote_commit(
    remote: &Remote,
    id: u64,
    bytes: Option<Bytes>,
) -> Result<(Bytes, store::CommitRecord)> {
    let url = remote.url().join(&commit_rel(id));
    let bytes = bytes.ok_or_else(|| RemoteError::Corrupt {
        message: "the commit record vanished while it was read".into(),
        url: url.clone(),
    })?;
    if bytes.len() as u64 > manifest::MAX_JSON_BYTES {
        return Err(RemoteError::Corrupt {
            message: "the commit record is larger than 256 MiB".into(),
            url,
        });
    }
    let record = manifest::parse_commit(Path::new(&url), &bytes)?;
    if record.episode_id != id {
        return Err(RemoteError::Corrupt {
            message: format!(
                "the commit record says episode {}, its name says {id}",
                record.episode_id
            ),
            url,
        });
    }
    if record.compacted.is_some() {
        return Err(RemoteError::Corrupt {
            message: "a compacted commit record (remote datasets hold loose episodes)".into(),
            url,
        });
    }
    Ok((bytes, record))
}

/// The objects a commit record lists, fetched together, each checked against its size and
/// SHA-256 (in the record's order).
pub(super) fn checked_objects(
    remote: &Remote,
    id: u64,
    files: &[&store::FileEntry],
) -> Result<Vec<Result<Bytes>>> {
    let rels: Vec<String> = files.iter().map(|f| file_rel(id, &f.name)).collect();
    let got = remote.get_many(&rels)?;
    Ok(files
        .iter()
        .zip(rels.iter().zip(got))
        .map(|(f, (rel, bytes))| checked_object(remote, rel, f, bytes))
        .collect())
}

/// The path of episode `id`'s file `name` inside the dataset.
pub(super) fn file_rel(id: u64, name: &str) -> String {
    format!(
        "{}/{}/{name}",
        manifest::EPISODES_DIR,
        manifest::episode_dir_name(id)
    )
}

/// One listed object of an episode (`None`: absent), checked against its commit record's size
/// and SHA-256.
pub(super) fn checked_object(
    remote: &Remote,
    rel: &str,
    f: &store::FileEntry,
    bytes: Option<Bytes>,
) -> Result<Bytes> {
    let url = remote.url().join(rel);
    let bytes = bytes.ok_or_else(|| RemoteError::Corrupt {
        message: "missing (its commit record lists it)".into(),
        url: url.clone(),
    })?;
    if bytes.len() as u64 != f.size_bytes {
        return Err(RemoteError::Corrupt {
            message: format!(
                "size {} bytes, its commit record says {}",
                bytes.len(),
                f.size_bytes
            ),
            url,
        });
    }
    if manifest::sha256_hex(&bytes) != f.sha256 {
        return Err(RemoteError::Corrupt {
            message: "SHA-256 differs from its commit record's".into(),
            url,
        });
    }
    Ok(bytes)
}

fn fetch_episode(
    remote: &Remote,
    dir: &Path,
    id: u64,
    commit: Option<Bytes>,
    files: PullFiles,
) -> Result<Fetched> {
    let (commit, record) = remote_commit(remote, id, commit)?;
    let ep = manifest::episode_dir_name(id);
    let target = manifest::episodes_dir(dir).join(&ep);
    let local_commit = target.join(manifest::COMMIT_FILE);
    if fs::read(&local_commit).is_ok_and(|local| local == commit.as_ref()) {
        return match files {
            PullFiles::CommitRecordsOnly => Ok(Fetched::Reused),
            PullFiles::All => complete_episode(remote, &target, id, &record),
        };
    }
    let staging = dir.join(manifest::STAGING_DIR).join(format!("pull-{ep}"));
    if staging.exists() {
        fs::remove_dir_all(&staging)
            .map_err(|e| RemoteError::io("clearing a staged download", &staging, e))?;
    }
    fs::create_dir_all(&staging).map_err(|e| RemoteError::io("staging a download", &staging, e))?;
    let wanted: Vec<&store::FileEntry> = match files {
        PullFiles::All => record.files.iter().collect(),
        PullFiles::CommitRecordsOnly => Vec::new(),
    };
    let mut bytes_total = 0;
    for (f, bytes) in wanted.iter().zip(checked_objects(remote, id, &wanted)?) {
        let bytes = bytes?;
        bytes_total += bytes.len() as u64;
        manifest::write_synced(&staging.join(&f.name), &bytes)?;
    }
    manifest::write_synced(&staging.join(manifest::COMMIT_FILE), &commit)?;
    manifest::sync_dir(&staging)?;
    if target.exists() {
        fs::remove_dir_all(&target)
            .map_err(|e| RemoteError::io("replacing a stale mirrored episode", &target, e))?;
    }
    fs::rename(&staging, &target)
        .map_err(|e| RemoteError::io("committing a downloaded episode", &target, e))?;
    manifest::sync_dir(&manifest::episodes_dir(dir))?;
    Ok(Fetched::Downloaded {
        files: wanted.len(),
        bytes: bytes_total,
    })
}

/// Downloads the files a mirrored episode lacks (fetched lazily so far, or evicted from the
/// cache), each into place by a rename.
fn complete_episode(
    remote: &Remote,
    target: &Path,
    id: u64,
    record: &store::CommitRecord,
) -> Result<Fetched> {
    let missing: Vec<&store::FileEntry> = record
        .files
        .iter()
        .filter(|f| fs::metadata(target.join(&f.name)).map_or(true, |m| m.len() != f.size_bytes))
        .collect();
    if missing.is_empty() {
        return Ok(Fetched::Reused);
    }
    let mut bytes_total = 0;
    for (f, bytes) in missing.iter().zip(checked_objects(remote, id, &missing)?) {
        let bytes = bytes?;
        bytes_total += bytes.len() as u64;
        write_into_place(&target.join(&f.name), &bytes)?;
    }
    Ok(Fetched::Downloaded {
        files: missing.len(),
        bytes: bytes_total,
    })
}

/// Writes `bytes` to `path` whole or not at all: a temporary file of this process and thread
/// beside it, synced, then renamed over it.
pub(super) fn write_into_place(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!(
        ".{name}.fetch-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    manifest::write_synced(&tmp, bytes)?;
    fs::rename(&tmp, path).map_err(|e| RemoteError::io("putting a fetched file in place", path, e))
}

/// A mirror's `FileSource`: fetches a listed file from the remote the first time a reader
/// needs it, checked against its commit record before it is put in place.
#[derive(Debug)]
pub struct RemoteSource {
    remote: Remote,
}

impl RemoteSource {
    pub fn new(remote: Remote) -> Self {
        Self { remote }
    }
}

impl store::FileSource for RemoteSource {
    fn fetch(
        &self,
        id: u64,
        entry: &store::FileEntry,
        dest: &Path,
    ) -> std::result::Result<(), String> {
        let rel = file_rel(id, &entry.name);
        let fetched = self
            .remote
            .get(&rel)
            .and_then(|bytes| checked_object(&self.remote, &rel, entry, bytes))
            .and_then(|bytes| write_into_place(dest, &bytes));
        tracing::debug!(episode = id, file = %entry.name, ok = fetched.is_ok(), "fetched from {}", self.remote.url());
        fetched.map_err(|e| e.to_string())
    }
}
