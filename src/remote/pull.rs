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
use std::sync::atomic::{AtomicU64, Ordering};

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
    let writer = lock_for_pull(remote, dir)?;
    let summary = pull_locked(remote, dir, files, on_episode)?;
    drop(writer);
    Ok(summary)
}

/// Makes `dir` the mirror of `remote` (created, or checked to mirror it) and takes its lock:
/// what a pull holds while it writes into the mirror.
pub(super) fn lock_for_pull(remote: &Remote, dir: &Path) -> Result<store::DatasetWriter> {
    let url = remote.url();
    let manifest_bytes =
        remote
            .get(manifest::MANIFEST_FILE)?
            .ok_or_else(|| RemoteError::NotADataset {
                url: url.to_string(),
            })?;
    let replace_manifest = prepare_dir(dir, &manifest_bytes, &url.to_string())?;
    // Checks the remote manifest as any manifest is checked (version, spec, names).
    let writer = lock_mirror(dir)?;
    if replace_manifest {
        // A local append noted itself in the provenance: the remote's manifest wins.
        manifest::write_atomic(&dir.join(manifest::MANIFEST_FILE), &manifest_bytes)?;
    }
    Ok(writer)
}

/// The pull into `dir`, whose lock the caller holds (`lock_for_pull`).
pub(super) fn pull_locked(
    remote: &Remote,
    dir: &Path,
    files: PullFiles,
    on_episode: &dyn Fn(),
) -> Result<PullSummary> {
    let url = remote.url().clone();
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
    Ok(summary)
}

/// How long a pull waits for another pull (or a recording, a verify, a reshape) of the same
/// mirror to finish, unless `HBL_MIRROR_WAIT_S` says otherwise: a full pull or verify of a large
/// dataset can hold the mirror longer.
const LOCK_WAIT_S: u64 = 120;

/// `HBL_MIRROR_WAIT_S`, else `LOCK_WAIT_S`.
fn lock_wait() -> Result<std::time::Duration> {
    let Some(value) = std::env::var_os("HBL_MIRROR_WAIT_S") else {
        return Ok(std::time::Duration::from_secs(LOCK_WAIT_S));
    };
    let value = value.to_string_lossy().into_owned();
    let seconds: u64 = value.trim().parse().map_err(|_| RemoteError::BadSetting {
        name: "HBL_MIRROR_WAIT_S",
        value: value.clone(),
        expected: "a whole number of seconds",
    })?;
    Ok(std::time::Duration::from_secs(seconds))
}

/// Takes the mirror's writer lock, waiting up to `lock_wait()` while another process holds it
/// (two readers of one remote dataset pull into one mirror, one after the other); past that,
/// a `MirrorBusy` naming the holder and the ways out (a longer wait, a mirror of one's own).
fn lock_mirror(dir: &Path) -> Result<store::DatasetWriter> {
    let wait = lock_wait()?;
    let start = std::time::Instant::now();
    let mut said = false;
    loop {
        match store::DatasetWriter::open(dir) {
            Err(store::StoreError::Locked { holder, .. }) => {
                if start.elapsed() >= wait {
                    return Err(RemoteError::MirrorBusy {
                        dir: dir.to_path_buf(),
                        holder,
                        waited_s: start.elapsed().as_secs(),
                    });
                }
                if !said {
                    tracing::info!(dir = %dir.display(), "waiting up to {} s (HBL_MIRROR_WAIT_S) for another process using the mirror{holder}", wait.as_secs());
                    said = true;
                }
                std::thread::sleep(std::time::Duration::from_millis(250));
            }
            other => return Ok(other?),
        }
    }
}

/// Creates `dir` with the remote's manifest, or checks that it mirrors that manifest already.
/// True when the mirror's manifest is another version of the remote's (a local append noted
/// itself in its provenance) and is to be replaced by the remote's, under the mirror's lock.
fn prepare_dir(dir: &Path, manifest_bytes: &Bytes, url: &str) -> Result<bool> {
    let manifest_path = dir.join(manifest::MANIFEST_FILE);
    // Twice at most: a mirror created by another process meanwhile is read on the second.
    for _ in 0..2 {
        match fs::read(&manifest_path) {
            Ok(local) if local == manifest_bytes.as_ref() => return Ok(false),
            Ok(local) if super::same_dataset(&local, manifest_bytes) => return Ok(true),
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
        if create_mirror(dir, manifest_bytes)? {
            return Ok(false);
        }
    }
    Err(RemoteError::io(
        "reading the mirror's manifest",
        &manifest_path,
        std::io::Error::other("another process created and removed the mirror meanwhile"),
    ))
}

/// Creates an empty mirror (its directories and the remote's manifest) beside `dir` and renames
/// it into place, so that another process finds either no mirror or a whole one — never a
/// directory without its manifest, and it takes the mirror's lock only once the manifest is
/// there. False when another process's mirror appeared at `dir` first.
fn create_mirror(dir: &Path, manifest_bytes: &Bytes) -> Result<bool> {
    let has_manifest = || dir.join(manifest::MANIFEST_FILE).exists();
    let not_empty = fs::read_dir(dir).is_ok_and(|mut entries| entries.next().is_some());
    if not_empty {
        if has_manifest() {
            return Ok(false);
        }
        return Err(RemoteError::Store(store::StoreError::AlreadyExists {
            path: dir.to_path_buf(),
        }));
    }
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => Path::new(".").to_path_buf(),
    };
    fs::create_dir_all(&parent)
        .map_err(|e| RemoteError::io("creating the mirror's parent", &parent, e))?;
    let name = dir
        .file_name()
        .map_or_else(|| "mirror".into(), |n| n.to_string_lossy().into_owned());
    // Unique to this process and call: threads of one process may create one mirror at once.
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let staged = parent.join(format!(".{name}.creating-{}-{call}", std::process::id()));
    let built = (|| -> Result<()> {
        if staged.exists() {
            fs::remove_dir_all(&staged)
                .map_err(|e| RemoteError::io("removing a half-created mirror", &staged, e))?;
        }
        for sub in [
            manifest::EPISODES_DIR,
            manifest::DELETED_DIR,
            manifest::STAGING_DIR,
        ] {
            let p = staged.join(sub);
            fs::create_dir_all(&p).map_err(|e| RemoteError::io("creating the mirror", &p, e))?;
        }
        manifest::write_atomic(&staged.join(manifest::MANIFEST_FILE), manifest_bytes)?;
        Ok(())
    })();
    // Renaming onto an empty directory replaces it; onto another process's mirror it fails.
    let renamed = built.and_then(|()| {
        fs::rename(&staged, dir)
            .map_err(|e| RemoteError::io("moving the new mirror into place", dir, e))
    });
    match renamed {
        Ok(()) => Ok(true),
        Err(e) => {
            let _ = fs::remove_dir_all(&staged);
            if has_manifest() { Ok(false) } else { Err(e) }
        }
    }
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
    if let Some(chunks) = &f.chunks {
        // The digests a ranged reader checks parts against must describe these bytes too.
        let wrong = match chunks.fit(f.size_bytes) && !chunks.is_empty() {
            true => chunks.first_mismatch(&(0..chunks.len()), &bytes, f.size_bytes),
            false => Some((chunks.len(), String::new())),
        };
        if let Some((c, _)) = wrong {
            return Err(RemoteError::Corrupt {
                message: format!(
                    "its commit record's chunk digests do not describe it (chunk {c})"
                ),
                url,
            });
        }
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
    // A changed commit record (a reward version added to the remote's) lists mostly files the
    // mirror holds already: those that match it, hashed again, are kept (linked into the new
    // copy), not downloaded.
    let mut kept = Vec::new();
    let mut wanted = Vec::new();
    for f in &record.files {
        if held_whole(&target, f) {
            kept.push(f);
        } else if files == PullFiles::All {
            wanted.push(f);
        }
    }
    let mut checked = Vec::with_capacity(wanted.len());
    let mut bytes = 0;
    for (f, got) in wanted.iter().zip(checked_objects(remote, id, &wanted)?) {
        let got = got?;
        bytes += got.len() as u64;
        checked.push((*f, got));
    }
    store_episode(dir, id, &commit, &checked, &kept)?;
    Ok(Fetched::Downloaded {
        files: wanted.len(),
        bytes,
    })
}

/// Whether the episode directory `dir` holds `f` at its size.
fn held_at_size(dir: &Path, f: &store::FileEntry) -> bool {
    fs::metadata(dir.join(&f.name)).is_ok_and(|m| m.len() == f.size_bytes)
}

/// Whether the episode directory `dir` holds `f` whole: its size, then its SHA-256.
fn held_whole(dir: &Path, f: &store::FileEntry) -> bool {
    held_at_size(dir, f)
        && fs::read(dir.join(&f.name)).is_ok_and(|bytes| manifest::sha256_hex(&bytes) == f.sha256)
}

/// Puts episode `id` into the mirror `dir` (whose lock the caller holds) with its commit record,
/// the files given (already checked against it) and the files `kept` of the copy there now
/// (checked too: hard-linked, else copied): staged, synced, then renamed into place over any
/// stale copy. Files the record lists but neither holds are fetched when read.
pub(super) fn store_episode(
    dir: &Path,
    id: u64,
    commit: &Bytes,
    files: &[(&store::FileEntry, Bytes)],
    kept: &[&store::FileEntry],
) -> Result<()> {
    let ep = manifest::episode_dir_name(id);
    let target = manifest::episodes_dir(dir).join(&ep);
    let staging = dir.join(manifest::STAGING_DIR).join(format!("pull-{ep}"));
    if staging.exists() {
        fs::remove_dir_all(&staging)
            .map_err(|e| RemoteError::io("clearing a staged download", &staging, e))?;
    }
    fs::create_dir_all(&staging).map_err(|e| RemoteError::io("staging a download", &staging, e))?;
    for (f, bytes) in files {
        manifest::write_synced(&staging.join(&f.name), bytes)?;
    }
    for f in kept {
        let (from, to) = (target.join(&f.name), staging.join(&f.name));
        if fs::hard_link(&from, &to).is_err() {
            fs::copy(&from, &to)
                .map_err(|e| RemoteError::io("keeping a mirrored file", &from, e))?;
        }
    }
    manifest::write_synced(&staging.join(manifest::COMMIT_FILE), commit)?;
    manifest::sync_dir(&staging)?;
    if target.exists() {
        fs::remove_dir_all(&target)
            .map_err(|e| RemoteError::io("replacing a stale mirrored episode", &target, e))?;
    }
    fs::rename(&staging, &target)
        .map_err(|e| RemoteError::io("committing a downloaded episode", &target, e))?;
    manifest::sync_dir(&manifest::episodes_dir(dir))?;
    Ok(())
}

/// Whether the mirror `dir` holds episode `id` with this commit record and every file it lists
/// at its size.
pub(super) fn mirrored_whole(
    dir: &Path,
    id: u64,
    commit: &Bytes,
    record: &store::CommitRecord,
) -> bool {
    let target = manifest::episodes_dir(dir).join(manifest::episode_dir_name(id));
    fs::read(target.join(manifest::COMMIT_FILE)).is_ok_and(|local| local == commit.as_ref())
        && record.files.iter().all(|f| held_at_size(&target, f))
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
        .filter(|f| !held_at_size(target, f))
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
    fs::rename(&tmp, path)
        .map_err(|e| RemoteError::io("putting a fetched file in place", path, e))?;
    // A partial copy a frame reader left (`store::ranged`) is of no use beside the whole file.
    match fs::remove_file(store::partial_path(path)) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            tracing::debug!(path = %path.display(), error = %e, "a partial copy beside it stays");
        }
        _ => {}
    }
    Ok(())
}

/// A mirror's `FileSource`: fetches a listed file from the remote the first time a reader
/// needs it, checked against its commit record before it is put in place, or the chunks of a
/// video a random frame read needs (a range request), each checked against its digest.
#[derive(Debug)]
pub struct RemoteSource {
    remote: Remote,
    fetched: FetchCounts,
}

/// Requests a `RemoteSource` made and the bytes they brought, whole files and ranges apart.
#[derive(Debug, Default)]
pub struct FetchCounts {
    pub file_requests: AtomicU64,
    pub file_bytes: AtomicU64,
    pub range_requests: AtomicU64,
    pub range_bytes: AtomicU64,
}

impl RemoteSource {
    pub fn new(remote: Remote) -> Self {
        Self {
            remote,
            fetched: FetchCounts::default(),
        }
    }

    /// What it fetched so far.
    pub fn fetched(&self) -> &FetchCounts {
        &self.fetched
    }

    /// The bytes of each run of chunks of a video (concurrent range requests), each chunk
    /// checked against its digest.
    fn chunks(
        &self,
        id: u64,
        entry: &store::FileEntry,
        runs: &[std::ops::Range<usize>],
    ) -> Result<Vec<Bytes>> {
        let rel = file_rel(id, &entry.name);
        let url = self.remote.url().join(&rel);
        let corrupt = |message: String| RemoteError::Corrupt {
            message,
            url: url.clone(),
        };
        let digests = entry
            .chunks
            .as_ref()
            .ok_or_else(|| corrupt("its commit record lists no chunk digests".into()))?;
        let mut ranges = Vec::with_capacity(runs.len());
        for run in runs {
            if run.start >= run.end || run.end > digests.len() {
                return Err(corrupt(format!(
                    "chunks {run:?} of {} asked for",
                    digests.len()
                )));
            }
            ranges.push(digests.run_range(run, entry.size_bytes));
        }
        let fetched = self.remote.get_ranges(&rel, &ranges)?;
        self.fetched
            .range_requests
            .fetch_add(ranges.len() as u64, Ordering::Relaxed);
        let n: usize = fetched.iter().map(Bytes::len).sum();
        self.fetched
            .range_bytes
            .fetch_add(n as u64, Ordering::Relaxed);
        for ((run, range), bytes) in runs.iter().zip(&ranges).zip(&fetched) {
            if bytes.len() as u64 != range.end - range.start {
                return Err(corrupt(format!(
                    "bytes {}..{} came back as {} bytes",
                    range.start,
                    range.end,
                    bytes.len()
                )));
            }
            if let Some((c, _)) = digests.first_mismatch(run, bytes, entry.size_bytes) {
                let r = digests.range(c, entry.size_bytes);
                return Err(corrupt(format!(
                    "chunk {c} (bytes {}..{}): SHA-256 differs from its commit record's",
                    r.start, r.end
                )));
            }
        }
        Ok(fetched)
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
            .inspect(|bytes| {
                self.fetched.file_requests.fetch_add(1, Ordering::Relaxed);
                let n = bytes.as_ref().map_or(0, |b| b.len() as u64);
                self.fetched.file_bytes.fetch_add(n, Ordering::Relaxed);
            })
            .and_then(|bytes| checked_object(&self.remote, &rel, entry, bytes))
            .and_then(|bytes| write_into_place(dest, &bytes));
        tracing::debug!(episode = id, file = %entry.name, ok = fetched.is_ok(), "fetched from {}", self.remote.url());
        fetched.map_err(|e| e.to_string())
    }

    fn fetch_chunks(
        &self,
        id: u64,
        entry: &store::FileEntry,
        runs: &[std::ops::Range<usize>],
    ) -> Option<std::result::Result<Vec<Bytes>, String>> {
        let fetched = self.chunks(id, entry, runs);
        tracing::debug!(episode = id, file = %entry.name, ?runs, ok = fetched.is_ok(), "fetched parts from {}", self.remote.url());
        Some(fetched.map_err(|e| e.to_string()))
    }

    fn reads_ranges(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest_of(name: &str) -> Bytes {
        Bytes::from(format!("{{\"name\": \"{name}\"}}"))
    }

    fn leftovers(parent: &Path) -> Vec<String> {
        fs::read_dir(parent)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".creating-"))
            .collect()
    }

    #[test]
    fn a_new_mirror_appears_whole_and_leaves_nothing_beside_it() {
        let tmp = tempfile::tempdir().unwrap();
        let bytes = manifest_of("a");
        // An empty directory (as the CLI creates it) and one that does not exist yet.
        let empty = tmp.path().join("empty");
        fs::create_dir_all(&empty).unwrap();
        for dir in [empty, tmp.path().join("absent")] {
            assert!(!prepare_dir(&dir, &bytes, "s3://b/p").unwrap());
            assert_eq!(fs::read(dir.join(manifest::MANIFEST_FILE)).unwrap(), bytes);
            for sub in [
                manifest::EPISODES_DIR,
                manifest::DELETED_DIR,
                manifest::STAGING_DIR,
            ] {
                assert!(dir.join(sub).is_dir(), "{sub} missing in {}", dir.display());
            }
            // Found again: the same manifest, nothing to replace.
            assert!(!prepare_dir(&dir, &bytes, "s3://b/p").unwrap());
        }
        assert_eq!(leftovers(tmp.path()), Vec::<String>::new());
    }

    #[test]
    fn a_mirror_made_by_another_process_first_is_used_and_a_foreign_directory_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let bytes = manifest_of("a");
        let dir = tmp.path().join("m");
        assert!(create_mirror(&dir, &bytes).unwrap());
        // The loser of the race finds the winner's mirror and does not touch it.
        fs::write(dir.join("marker"), b"winner").unwrap();
        assert!(!create_mirror(&dir, &bytes).unwrap());
        assert_eq!(fs::read(dir.join("marker")).unwrap(), b"winner");
        let foreign = tmp.path().join("foreign");
        fs::create_dir_all(&foreign).unwrap();
        fs::write(foreign.join("notes.txt"), b"mine").unwrap();
        match prepare_dir(&foreign, &bytes, "s3://b/p") {
            Err(RemoteError::Store(store::StoreError::AlreadyExists { path })) => {
                assert_eq!(path, foreign)
            }
            other => panic!("a non-empty directory without a manifest: {other:?}"),
        }
        assert_eq!(fs::read(foreign.join("notes.txt")).unwrap(), b"mine");
        assert_eq!(leftovers(tmp.path()), Vec::<String>::new());
    }

    #[test]
    fn readers_creating_one_mirror_at_once_all_find_it_whole() {
        let tmp = tempfile::tempdir().unwrap();
        let bytes = manifest_of("a");
        let dir = tmp.path().join("m");
        fs::create_dir_all(&dir).unwrap();
        let results: Vec<Result<bool>> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..8)
                .map(|_| s.spawn(|| prepare_dir(&dir, &bytes, "s3://b/p")))
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for r in results {
            assert!(!r.unwrap(), "the manifest is the remote's");
        }
        assert_eq!(fs::read(dir.join(manifest::MANIFEST_FILE)).unwrap(), bytes);
        assert_eq!(leftovers(tmp.path()), Vec::<String>::new());
    }
}
