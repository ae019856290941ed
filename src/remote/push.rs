//! `push`: a verified local dataset's committed episodes uploaded to a remote dataset, each
//! by the commit rule of the module (claim, files, commit record last), in id order.
//!
//! The manifest is written with a conditional put: into an empty prefix it starts the remote
//! dataset; over an existing one it must describe the same dataset (equal but for its
//! provenance: the local dataset is a mirror of that remote, grown by `record --append`), else
//! nothing is written. The remote manifest is never replaced. An episode whose commit
//! record is there already with the same bytes is skipped, so a push killed half-way is
//! finished by pushing again; one whose id another writer holds stops the push, naming the id,
//! before anything is written under it. Tombstones and the dataset card go last.

use std::fs;
use std::path::Path;

use bytes::Bytes;
use serde::Serialize;
use sha2::{Digest, Sha256};

use super::{PutNew, Remote, RemoteError, Result, claim_rel};
use crate::store::{self, Dataset, manifest};

/// What a push did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PushSummary {
    pub url: String,
    /// Episodes committed remotely by this push.
    pub episodes_uploaded: usize,
    /// Episodes that were there already, byte for byte.
    pub episodes_present: usize,
    pub files_uploaded: usize,
    pub bytes_uploaded: u64,
}

fn read(path: &Path, what: &'static str) -> Result<Bytes> {
    fs::read(path)
        .map(Bytes::from)
        .map_err(|e| RemoteError::io(what, path, e))
}

/// Pushes the dataset at `dir` to `remote`; `on_episode` is called after each episode.
pub fn push(dir: &Path, remote: &Remote, on_episode: &dyn Fn()) -> Result<PushSummary> {
    // Held to the end: no writer changes the dataset, and no cache trim evicts its files
    // (a recording staged in a mirror), while it is uploaded.
    let _lock = store::DatasetWriter::open(dir)?;
    let report = store::verify(dir)?;
    if let Some(first) = report.problems.first() {
        return Err(RemoteError::LocalDamaged {
            count: report.problems.len(),
            first: format!("{}: {}", first.path.display(), first.message),
            path: dir.to_path_buf(),
        });
    }
    let ds = Dataset::open(dir)?;
    if let Some(r) = ds.episodes().iter().find(|r| r.compacted.is_some()) {
        return Err(RemoteError::Compacted {
            id: r.episode_id,
            path: dir.to_path_buf(),
        });
    }
    let url = remote.url().clone();
    let manifest_bytes = read(&dir.join(manifest::MANIFEST_FILE), "reading the manifest")?;
    if remote.put_new_or(manifest::MANIFEST_FILE, manifest_bytes, super::same_dataset)?
        == PutNew::OtherThere
    {
        return Err(RemoteError::OtherDataset {
            url: url.to_string(),
        });
    }
    let mut summary = PushSummary {
        url: url.to_string(),
        ..PushSummary::default()
    };
    for record in ds.episodes() {
        push_episode(&ds, record, remote, &mut summary)?;
        on_episode();
    }
    for id in manifest::read_tombstones(dir)? {
        let rel = format!("{}/{id}", manifest::DELETED_DIR);
        let tombstone = read(&dir.join(&rel), "reading a tombstone")?;
        remote.put(&rel, tombstone)?;
    }
    let card = dir.join(store::CARD_FILE);
    if card.is_file() {
        remote.put(store::CARD_FILE, read(&card, "reading the dataset card")?)?;
    }
    Ok(summary)
}

fn push_episode(
    ds: &Dataset,
    record: &store::CommitRecord,
    remote: &Remote,
    summary: &mut PushSummary,
) -> Result<()> {
    let id = record.episode_id;
    let ep_dir = ds.episode_dir(id);
    let ep_rel = format!(
        "{}/{}",
        manifest::EPISODES_DIR,
        manifest::episode_dir_name(id)
    );
    let commit_rel = format!("{ep_rel}/{}", manifest::COMMIT_FILE);
    let commit = read(
        &ep_dir.join(manifest::COMMIT_FILE),
        "reading a commit record",
    )?;
    let taken = || RemoteError::IdTaken {
        id,
        url: remote.url().to_string(),
    };
    match remote.get(&commit_rel)? {
        Some(there) if there == commit => {
            summary.episodes_present += 1;
            return Ok(());
        }
        Some(_) => return Err(taken()),
        None => {}
    }
    // The claim names the commit record it is for, so a second try of this push (after a
    // kill) recognises its own claim and finishes the episode.
    let token = Bytes::from(format!("{:x}\n", Sha256::digest(&commit)));
    if remote.put_new_or_same(&claim_rel(id), token)? == PutNew::OtherThere {
        return Err(taken());
    }
    let mut files = Vec::with_capacity(record.files.len());
    for f in &record.files {
        let bytes = read(&ep_dir.join(&f.name), "reading an episode file")?;
        summary.bytes_uploaded += bytes.len() as u64;
        files.push((format!("{ep_rel}/{}", f.name), bytes));
    }
    summary.files_uploaded += files.len();
    remote.put_many(files)?;
    if remote.put_new_or_same(&commit_rel, commit)? == PutNew::OtherThere {
        return Err(taken());
    }
    tracing::debug!(episode = id, "uploaded episode {id} to {}", remote.url());
    summary.episodes_uploaded += 1;
    Ok(())
}
