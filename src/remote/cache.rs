//! The cache's size bound: the mirrors under a cache directory keep their commit records, and
//! their episode files — the part that grows — are evicted least recently used first until
//! the files total at most the bound. An evicted file is fetched again when a reader needs it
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
pub fn trim_cache(cache_dir: &Path, max_bytes: u64) -> Result<TrimSummary> {
    let mut files = Vec::new();
    collect_episode_files(cache_dir, &mut files)?;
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
    Ok(summary)
}

/// Every file of an episode directory (`…/episodes/ep-N/NAME`, commit records excepted) under
/// `dir`, with its last use (access time, else modification time) and size.
fn collect_episode_files(dir: &Path, out: &mut Vec<(PathBuf, SystemTime, u64)>) -> Result<()> {
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(RemoteError::io("listing the cache", dir, e)),
    };
    let in_episode = dir
        .file_name()
        .and_then(|n| manifest::parse_episode_dir_name(&n.to_string_lossy()))
        .is_some()
        && dir
            .parent()
            .and_then(Path::file_name)
            .is_some_and(|n| n == manifest::EPISODES_DIR);
    for entry in entries {
        let entry = entry.map_err(|e| RemoteError::io("listing the cache", dir, e))?;
        let meta = entry
            .metadata()
            .map_err(|e| RemoteError::io("reading a cached file's size", &entry.path(), e))?;
        let name = entry.file_name();
        if meta.is_dir() {
            if name != manifest::STAGING_DIR {
                collect_episode_files(&entry.path(), out)?;
            }
        } else if in_episode && meta.is_file() && name != manifest::COMMIT_FILE {
            let used = meta
                .accessed()
                .or_else(|_| meta.modified())
                .unwrap_or(SystemTime::UNIX_EPOCH);
            out.push((entry.path(), used, meta.len()));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_least_recently_used_episode_files_go_first_and_commit_records_stay() {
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

        let s = trim_cache(tmp.path(), 2000).unwrap();
        assert_eq!((s.files, s.bytes_before, s.files_removed), (2, 1600, 0));
        let s = trim_cache(tmp.path(), 700).unwrap();
        assert_eq!((s.files_removed, s.bytes_after), (1, 600));
        assert!(!old.join("cam-rgb.mp4").exists());
        assert!(old.join("commit.json").exists() && new.join("steps.parquet").exists());
        let s = trim_cache(tmp.path(), 0).unwrap();
        assert_eq!((s.files_removed, s.bytes_after), (1, 0));
        assert!(tmp.path().join("s3/b/p/manifest.json").exists());
    }
}
