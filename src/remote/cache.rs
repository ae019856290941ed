//! The cache's size bound: the mirrors under a cache directory keep their commit records, and
//! their episode files — the part that grows — are evicted least recently used first until
//! the files total at most the bound (a partial copy of a video counted by the bytes it holds);
//! a mirror another process has locked (a recording staged there, not yet uploaded) is not
//! touched. An evicted file is fetched again when a reader needs it
//! (`RemoteSource`) or a full pull completes the episode, so eviction loses nothing.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use serde::Serialize;

use super::{RemoteError, Result};
use crate::store::manifest;

/// What a trim found and did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TrimSummary {
    pub files: usize,
    pub bytes_before: u64,
    pub files_removed: usize,
    pub bytes_after: u64,
}

/// Evicts episode files of the mirrors under `cache_dir` until they total at most `max_bytes`.
/// A mirror whose lock another process holds (a recording staged there before its upload, a
/// pull) is left alone; the others are locked while their files are evicted.
pub fn trim_cache(cache_dir: &Path, max_bytes: u64) -> Result<TrimSummary> {
    let mut mirrors = Vec::new();
    find_mirrors(cache_dir, &mut mirrors)?;
    let mut files = Vec::new();
    let mut locks = Vec::new();
    for mirror in mirrors {
        match lock(&mirror)? {
            Some(held) => locks.push(held),
            None => {
                tracing::debug!(mirror = %mirror.display(), "in use by another process: not trimmed");
                continue;
            }
        }
        collect_episode_files(&manifest::episodes_dir(&mirror), &mut files)?;
    }
    let bytes_before: u64 = files.iter().map(|f| f.2).sum();
    let mut summary = TrimSummary {
        files: files.len(),
        bytes_before,
        files_removed: 0,
        bytes_after: bytes_before,
    };
    if bytes_before <= max_bytes {
        return Ok(summary);
    }
    files.sort_by(|a, b| a.1.cmp(&b.1).then_with(|| a.0.cmp(&b.0)));
    for (path, _, size) in files {
        if summary.bytes_after <= max_bytes {
            break;
        }
        match fs::remove_file(&path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(RemoteError::io("evicting a cached file", &path, e)),
        }
        summary.bytes_after -= size;
        summary.files_removed += 1;
    }
    drop(locks);
    Ok(summary)
}

/// The dataset's lock file, locked by this process (`None`: another holds it). A mirror that
/// never had a writer has no lock file and needs none.
fn lock(mirror: &Path) -> Result<Option<Option<fs::File>>> {
    let path = mirror.join(manifest::LOCK_FILE);
    let file = match fs::OpenOptions::new().read(true).write(true).open(&path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Some(None)),
        Err(e) => return Err(RemoteError::io("opening a mirror's lock file", &path, e)),
    };
    match file.try_lock() {
        Ok(()) => Ok(Some(Some(file))),
        Err(fs::TryLockError::WouldBlock) => Ok(None),
        Err(fs::TryLockError::Error(e)) => {
            Err(RemoteError::io("locking a mirror to trim it", &path, e))
        }
    }
}

/// The dataset directories (holding a manifest) under `dir`.
fn find_mirrors(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    if dir.join(manifest::MANIFEST_FILE).is_file() {
        out.push(dir.to_path_buf());
        return Ok(());
    }
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(RemoteError::io("listing the cache", dir, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| RemoteError::io("listing the cache", dir, e))?;
        if entry.file_type().is_ok_and(|t| t.is_dir()) {
            find_mirrors(&entry.path(), out)?;
        }
    }
    Ok(())
}

/// Every file of the episode directories in `episodes` (commit records excepted), with its last
/// use (access time, else modification time) and size.
fn collect_episode_files(episodes: &Path, out: &mut Vec<(PathBuf, SystemTime, u64)>) -> Result<()> {
    let entries = match fs::read_dir(episodes) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(RemoteError::io("listing the cache", episodes, e)),
    };
    for ep in entries {
        let ep = ep.map_err(|e| RemoteError::io("listing the cache", episodes, e))?;
        if manifest::parse_episode_dir_name(&ep.file_name().to_string_lossy()).is_none() {
            continue;
        }
        let files = fs::read_dir(ep.path())
            .map_err(|e| RemoteError::io("listing the cache", &ep.path(), e))?;
        for f in files {
            let f = f.map_err(|e| RemoteError::io("listing the cache", &ep.path(), e))?;
            let meta = f
                .metadata()
                .map_err(|e| RemoteError::io("reading a cached file's size", &f.path(), e))?;
            if meta.is_file() && f.file_name() != manifest::COMMIT_FILE {
                let used = meta
                    .accessed()
                    .or_else(|_| meta.modified())
                    .unwrap_or(SystemTime::UNIX_EPOCH);
                // A partial copy of a video (`.partial-*`) is sparse: what it holds on disk.
                let size = if f
                    .file_name()
                    .to_string_lossy()
                    .starts_with(crate::store::PARTIAL_PREFIX)
                {
                    let on_disk = std::os::unix::fs::MetadataExt::blocks(&meta).saturating_mul(512);
                    meta.len().min(on_disk)
                } else {
                    meta.len()
                };
                out.push((f.path(), used, size));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_least_recently_used_episode_files_go_first_and_busy_mirrors_and_commit_records_stay() {
        let tmp = tempfile::tempdir().unwrap();
        let ep = |id: u64| {
            let d = tmp
                .path()
                .join("s3/b/p/episodes")
                .join(manifest::episode_dir_name(id));
            fs::create_dir_all(&d).unwrap();
            d
        };
        let old = ep(0);
        fs::write(old.join("commit.json"), b"{}").unwrap();
        fs::write(old.join("cam-rgb.mp4"), vec![0u8; 1000]).unwrap();
        let f = fs::File::options()
            .write(true)
            .open(old.join("cam-rgb.mp4"))
            .unwrap();
        let long_ago = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_000_000);
        f.set_times(
            fs::FileTimes::new()
                .set_accessed(long_ago)
                .set_modified(long_ago),
        )
        .unwrap();
        let new = ep(1);
        fs::write(new.join("steps.parquet"), vec![0u8; 600]).unwrap();
        fs::write(tmp.path().join("s3/b/p/manifest.json"), vec![0u8; 5000]).unwrap();
        // A second mirror whose lock another holder has: never trimmed.
        let busy = tmp.path().join("s3/b/busy");
        fs::create_dir_all(busy.join("episodes/ep-000000000000")).unwrap();
        fs::write(busy.join("manifest.json"), b"{}").unwrap();
        fs::write(
            busy.join("episodes/ep-000000000000/steps.parquet"),
            vec![0u8; 9000],
        )
        .unwrap();
        let held = fs::File::create(busy.join(manifest::LOCK_FILE)).unwrap();
        held.lock().unwrap();

        let s = trim_cache(tmp.path(), 2000).unwrap();
        assert_eq!((s.files, s.bytes_before, s.files_removed), (2, 1600, 0));
        let s = trim_cache(tmp.path(), 700).unwrap();
        assert_eq!((s.files_removed, s.bytes_after), (1, 600));
        assert!(!old.join("cam-rgb.mp4").exists());
        assert!(old.join("commit.json").exists() && new.join("steps.parquet").exists());
        let s = trim_cache(tmp.path(), 0).unwrap();
        assert_eq!((s.files_removed, s.bytes_after), (1, 0));
        assert!(tmp.path().join("s3/b/p/manifest.json").exists());
        assert!(busy.join("episodes/ep-000000000000/steps.parquet").exists());
        drop(held);
        let s = trim_cache(tmp.path(), 0).unwrap();
        assert_eq!((s.files_removed, s.bytes_after), (1, 0));
    }

    #[test]
    fn a_partial_copy_counts_the_bytes_it_holds_not_its_length() {
        let tmp = tempfile::tempdir().unwrap();
        let ep = tmp.path().join("s3/b/p/episodes/ep-000000000000");
        fs::create_dir_all(&ep).unwrap();
        fs::write(tmp.path().join("s3/b/p/manifest.json"), b"{}").unwrap();
        let partial = fs::File::create(ep.join(".partial-cam-rgb.mp4")).unwrap();
        partial.set_len(64 << 20).unwrap();
        std::os::unix::fs::FileExt::write_all_at(&partial, &[7u8; 4096], 1 << 20).unwrap();
        partial.sync_all().unwrap();
        let s = trim_cache(tmp.path(), 1 << 20).unwrap();
        assert_eq!(s.files, 1);
        assert!(
            s.bytes_before <= 64 << 10,
            "a 64 MiB partial copy holding 4 KiB counts {} bytes",
            s.bytes_before
        );
        assert_eq!(s.files_removed, 0);
    }
}
