//! `verify` of a remote dataset: every object a commit record lists is downloaded and checked
//! against its size and SHA-256 (the mirror is not trusted: an object may have changed since it
//! was pulled), objects under `episodes/` that no commit record names are leftovers of killed
//! uploads (removed with `clean`), and the mirror, brought up to date, then gets the local
//! `verify` of schemas and frame counts. Problems are named by the object's URL.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::pull::{
    checked_objects, commit_rel, committed_episodes, for_each_live_commit, lock_for_pull,
    mirrored_whole, pull_locked, remote_commit, remote_tombstones, store_episode,
};
use super::{CLAIMS_DIR, Remote, RemoteError, Result};
use crate::store::{self, CommitRecord, Problem, manifest};

/// What a remote verify looked at and found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RemoteVerifyReport {
    pub url: String,
    pub episodes_checked: usize,
    pub episodes_ok: usize,
    pub files_checked: usize,
    pub bytes_checked: u64,
    /// Objects under `episodes/` no commit record names (a killed upload's, or a deleted
    /// episode's), as URLs.
    pub leftovers: Vec<String>,
    /// How many of them this run removed (with `clean`).
    pub leftovers_removed: usize,
    /// How many `clean` kept because they are younger than its minimum age: an upload may
    /// still be on its way to their commit record.
    pub leftovers_recent: usize,
    /// Episodes the mirror lacked, put into it from the bytes just checked (not downloaded
    /// a second time by the pull that brings the mirror up to date).
    pub episodes_mirrored: usize,
    /// Ids claimed by a writer that never committed them: never reused, harmless.
    pub unused_claims: Vec<u64>,
    pub problems: Vec<Problem>,
}

impl RemoteVerifyReport {
    pub fn is_ok(&self) -> bool {
        self.problems.is_empty()
    }

    fn problem(&mut self, url: String, message: impl Into<String>) {
        self.problems.push(Problem {
            path: PathBuf::from(url),
            message: message.into(),
        });
    }
}

/// Verifies `remote`, keeping its mirror in `mirror` up to date; with `clean: Some(age)`,
/// removes the leftovers it found that were written at least `age` ago (a younger one may be
/// an upload in progress, whose commit record is still to come: object storage has no lock).
pub fn verify(
    remote: &Remote,
    mirror: &Path,
    clean: Option<std::time::Duration>,
) -> Result<RemoteVerifyReport> {
    let url = remote.url().clone();
    if remote.get(manifest::MANIFEST_FILE)?.is_none() {
        return Err(RemoteError::NotADataset {
            url: url.to_string(),
        });
    }
    let mut report = RemoteVerifyReport {
        url: url.to_string(),
        ..RemoteVerifyReport::default()
    };
    // The mirror is locked throughout: an episode checked whole goes into it from the bytes
    // just hashed, so the pull at the end downloads none of it again.
    let writer = lock_for_pull(remote, mirror)?;
    let tombstones = remote_tombstones(remote)?;
    let committed = committed_episodes(remote)?;
    // Each live episode's commit record, read once (None: unreadable, reported below).
    let mut records = BTreeMap::new();
    for_each_live_commit(remote, &committed, &tombstones, |id, commit| {
        report.episodes_checked += 1;
        let record = match check_episode(remote, id, commit, &mut report) {
            Some(Checked::Whole {
                commit,
                record,
                files,
            }) => {
                report.episodes_ok += 1;
                if !mirrored_whole(mirror, id, &commit, &record) {
                    let files: Vec<_> = record.files.iter().zip(files).collect();
                    store_episode(mirror, id, &commit, &files, &[])?;
                    report.episodes_mirrored += 1;
                }
                Some(record)
            }
            Some(Checked::Damaged(record)) => Some(record),
            None => None,
        };
        records.insert(id, record);
        Ok(())
    })?;
    let mut leftovers = Vec::new();
    for obj in remote.list(manifest::EPISODES_DIR)? {
        let mut parts = obj.rel.splitn(3, '/');
        let (_, ep, name) = (parts.next(), parts.next(), parts.next());
        let id = ep.and_then(manifest::parse_episode_dir_name);
        let named = match (id.and_then(|id| records.get(&id)), name) {
            (Some(Some(record)), Some(name)) => {
                name == manifest::COMMIT_FILE || record.file(name).is_some()
            }
            // An unreadable commit record is a problem already; its files are not leftovers.
            (Some(None), _) => true,
            _ => false,
        };
        if !named {
            report.leftovers.push(url.join(&obj.rel));
            leftovers.push(obj);
        }
    }
    for obj in remote.list(CLAIMS_DIR)? {
        let id = obj
            .rel
            .rsplit('/')
            .next()
            .and_then(manifest::parse_episode_dir_name);
        if let Some(id) = id.filter(|id| !committed.contains_key(id)) {
            report.unused_claims.push(id);
        }
    }
    if let Some(min_age) = clean {
        let now = std::time::SystemTime::now();
        for obj in &leftovers {
            let age = now.duration_since(obj.last_modified).unwrap_or_default();
            if age < min_age {
                report.leftovers_recent += 1;
                continue;
            }
            remote.delete(&obj.rel)?;
            report.leftovers_removed += 1;
        }
    }
    if report.is_ok() {
        pull_locked(remote, mirror, super::PullFiles::All, &|| {})?;
        drop(writer);
        let local = store::verify(mirror)?;
        for p in local.problems {
            let rel = p.path.strip_prefix(mirror).unwrap_or(&p.path);
            report.problem(url.join(&rel.to_string_lossy()), p.message);
        }
    }
    Ok(report)
}

/// One committed episode's objects as checked against its commit record.
enum Checked {
    /// Every object as the record says: the record's bytes, the record, the objects in its order.
    Whole {
        commit: bytes::Bytes,
        record: CommitRecord,
        files: Vec<bytes::Bytes>,
    },
    /// A readable record with an object missing or damaged (reported).
    Damaged(CommitRecord),
}

/// Checks one committed episode's objects (None when its commit record is unreadable); every
/// problem found goes into `report`.
fn check_episode(
    remote: &Remote,
    id: u64,
    commit: Option<bytes::Bytes>,
    report: &mut RemoteVerifyReport,
) -> Option<Checked> {
    let ep = manifest::episode_dir_name(id);
    let (commit, record) = match remote_commit(remote, id, commit) {
        Ok(r) => r,
        Err(e) => {
            report.problem(remote.url().join(&commit_rel(id)), e.to_string());
            return None;
        }
    };
    let files: Vec<&store::FileEntry> = record.files.iter().collect();
    let checked = match checked_objects(remote, id, &files) {
        Ok(c) => c,
        Err(e) => {
            report.problem(
                remote
                    .url()
                    .join(&format!("{}/{ep}", manifest::EPISODES_DIR)),
                e.to_string(),
            );
            return Some(Checked::Damaged(record));
        }
    };
    let mut whole = Vec::with_capacity(checked.len());
    for (f, result) in record.files.iter().zip(checked) {
        match result {
            Ok(bytes) => {
                report.files_checked += 1;
                report.bytes_checked += bytes.len() as u64;
                whole.push(bytes);
            }
            Err(RemoteError::Corrupt { message, url }) => report.problem(url, message),
            Err(e) => {
                let rel = format!("{}/{ep}/{}", manifest::EPISODES_DIR, f.name);
                report.problem(remote.url().join(&rel), e.to_string());
            }
        }
    }
    if whole.len() == record.files.len() {
        Some(Checked::Whole {
            commit,
            record,
            files: whole,
        })
    } else {
        Some(Checked::Damaged(record))
    }
}
