//! `push`: a verified local dataset's committed episodes uploaded to a remote dataset, each
//! by the commit rule of the module (claim, files, commit record last), in id order.
//!
//! The manifest is written with a conditional put: into an empty prefix it starts the remote
//! dataset; over an existing one it must describe the same dataset (equal but for its
//! provenance and reward versions: the local dataset is a mirror of that remote, grown by
//! `record --append` or reshaped), else nothing is written. An episode whose commit record is
//! there already with the same bytes is skipped, so a push killed half-way is finished by
//! pushing again; one whose id another writer holds stops the push, naming the id, before
//! anything is written under it. A committed episode is replaced only by one that adds files
//! to it (a reward version): the new files first, then its commit record by a conditional put
//! on the version that was compared (`If-Match`), and the manifest last, the same way, with the
//! reward versions the push adds; no object a commit record names is ever overwritten.
//! Tombstones and the dataset card go last. `update_in_place` is a pull, a change of the
//! mirror and this push under one hold of the mirror's lock (`hbl reshape s3://…`).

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
    /// Committed episodes replaced by this copy's, which adds files to them (a reward version).
    pub episodes_updated: usize,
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
    push_locked(dir, remote, on_episode)
}

/// Brings the mirror `mirror` of `remote` up to date (every file), runs `change` on it with its
/// writer, and pushes what `change` added (new files, the commit records and manifest that
/// list them), all under one hold of the mirror's lock, so no reader of the mirror sees the
/// change before the remote holds it, nor undoes it by pulling meanwhile.
pub fn update_in_place<T, E: From<RemoteError>>(
    remote: &Remote,
    mirror: &Path,
    change: impl FnOnce(&store::DatasetWriter) -> std::result::Result<T, E>,
    on_episode: &dyn Fn(),
) -> std::result::Result<(T, PushSummary), E> {
    let writer = super::pull::lock_for_pull(remote, mirror)?;
    super::pull::pull_locked(remote, mirror, super::PullFiles::All, &|| {})?;
    let changed = change(&writer)?;
    let pushed = push_locked(mirror, remote, on_episode)?;
    drop(writer);
    Ok((changed, pushed))
}

/// The push of `dir`, whose lock the caller holds.
fn push_locked(dir: &Path, remote: &Remote, on_episode: &dyn Fn()) -> Result<PushSummary> {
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
    let manifest_update = match remote.put_new_or(
        manifest::MANIFEST_FILE,
        manifest_bytes.clone(),
        super::same_dataset,
    )? {
        PutNew::OtherThere => {
            return Err(RemoteError::OtherDataset {
                url: url.to_string(),
            });
        }
        PutNew::Written => None,
        PutNew::SameThere => versions_to_add(remote, ds.manifest())?,
    };
    let mut summary = PushSummary {
        url: url.to_string(),
        ..PushSummary::default()
    };
    for record in ds.episodes() {
        push_episode(&ds, record, remote, &mut summary)?;
        on_episode();
    }
    // The manifest lists the new reward versions once every episode holds them.
    if let Some(etag) = manifest_update
        && !remote.put_if_match(manifest::MANIFEST_FILE, manifest_bytes, &etag)?
    {
        return Err(RemoteError::Changed {
            what: "manifest",
            url: url.join(manifest::MANIFEST_FILE),
        });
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
    match remote.get_tagged(&commit_rel)? {
        Some((there, _)) if there == commit => {
            summary.episodes_present += 1;
            return Ok(());
        }
        Some((there, etag)) => {
            let (_, theirs) = super::pull::remote_commit(remote, id, Some(there))?;
            if !same_episode(&theirs, record) {
                // Another recording under this id: another writer's.
                return Err(taken());
            }
            let added =
                added_files(&theirs, record).map_err(|message| RemoteError::EpisodeDiffers {
                    id,
                    message,
                    url: remote.url().join(&commit_rel),
                })?;
            // No claim guards an id that is committed already: each new file is put only where
            // there is none (or the same bytes, an earlier try's), so a concurrent writer's file
            // under the same name is never overwritten after its commit record names it.
            for f in added {
                let bytes = read(&ep_dir.join(&f.name), "reading an episode file")?;
                summary.bytes_uploaded += bytes.len() as u64;
                let rel = format!("{ep_rel}/{}", f.name);
                if remote.put_new_or_same(&rel, bytes)? == PutNew::OtherThere {
                    return Err(RemoteError::InTheWay {
                        url: remote.url().join(&rel),
                    });
                }
                summary.files_uploaded += 1;
            }
            let changed = || RemoteError::Changed {
                what: "commit record",
                url: remote.url().join(&commit_rel),
            };
            let etag = etag.ok_or_else(changed)?;
            if !remote.put_if_match(&commit_rel, commit, &etag)? {
                return Err(changed());
            }
            summary.episodes_updated += 1;
            return Ok(());
        }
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

/// The ETag of the remote manifest when `local` adds reward versions to it (it is to be
/// replaced once the episodes are pushed), `None` when it lists them all already; an error
/// when the remote holds a version `local` lacks or holds another way (this copy is behind it:
/// pull first).
fn versions_to_add(remote: &Remote, local: &store::Manifest) -> Result<Option<String>> {
    let url = remote.url().join(manifest::MANIFEST_FILE);
    let Some((bytes, etag)) = remote.get_tagged(manifest::MANIFEST_FILE)? else {
        return Err(RemoteError::Changed {
            what: "manifest",
            url,
        });
    };
    let theirs: store::Manifest =
        serde_json::from_slice(&bytes).map_err(|e| RemoteError::Corrupt {
            message: format!("the manifest does not parse: {e}"),
            url: url.clone(),
        })?;
    let missing: Vec<&str> = theirs
        .reward_versions
        .iter()
        .filter(|v| !local.reward_versions.contains(v))
        .map(|v| v.name.as_str())
        .collect();
    if !missing.is_empty() {
        return Err(RemoteError::ManifestBehind {
            versions: missing.join(", "),
            url,
        });
    }
    if local.reward_versions.len() == theirs.reward_versions.len() {
        return Ok(None);
    }
    etag.map(Some).ok_or(RemoteError::Changed {
        what: "manifest",
        url,
    })
}

/// Whether two commit records are of one recorded episode: equal but for their files, returns
/// and statistics (what a reward version adds to).
fn same_episode(a: &store::CommitRecord, b: &store::CommitRecord) -> bool {
    let rest = |r: &store::CommitRecord| store::CommitRecord {
        files: Vec::new(),
        returns: Default::default(),
        stats: Default::default(),
        ..r.clone()
    };
    rest(a) == rest(b)
}

/// The files `local` adds to the committed `remote` record of the same episode
/// (`same_episode`) when it is that record grown by files (a reward version: its table, its
/// return and its statistics), every file, return and statistic of `remote` kept as it is;
/// else what differs.
fn added_files<'a>(
    remote: &store::CommitRecord,
    local: &'a store::CommitRecord,
) -> std::result::Result<Vec<&'a store::FileEntry>, String> {
    for f in &remote.files {
        match local.file(&f.name) {
            Some(mine) if mine == f => {}
            Some(_) => return Err(format!("its {} differs", f.name)),
            None => return Err(format!("this copy lacks its {}", f.name)),
        }
    }
    for (name, value) in &remote.returns {
        if local.returns.get(name).map(|v| v.to_bits()) != Some(value.to_bits()) {
            return Err(format!("the return of reward version {name} differs"));
        }
    }
    // A reward version adds its feature's statistics (`reward.NAME`) beside the others.
    // Compared as written (a NaN statistic equals itself there).
    let written = |s: &store::FeatureStats| serde_json::to_value(s).ok();
    for (name, stats) in &remote.stats {
        if local.stats.get(name).and_then(written) != written(stats) {
            return Err(format!("the statistics of {name} differ"));
        }
    }
    Ok(local
        .files
        .iter()
        .filter(|f| remote.file(&f.name).is_none())
        .collect())
}
