//! `compact`: folds loose episodes' tables into size-bounded shards (format version 2). Reward
//! versions are written into shards later by `rewards`.
//!
//! A shard (`shards/shard-NNNNNN/`) holds, for a run of episodes in id order, one
//! `steps.parquet`, one `reward-<name>.parquet` per reward version and one
//! `cam-<camera>.index.parquet` per camera, all with the same row groups of whole episodes, and
//! a `shard.json` naming the members, their row ranges, the size and SHA-256 of every file, of
//! its footer and of each of its row groups, and the members' returns and reward statistics.
//! Videos stay in the episode directories.
//!
//! Crash safety: a shard is built in `.staging/`, fsynced and renamed into `shards/`; only then
//! is each member's commit record atomically replaced by one that points at the shard; only then
//! are the member's loose tables deleted. The commit record decides which copy is read: a loose
//! record reads the loose tables (a shard that lists it is not yet its home), a compacted one
//! reads the shard (loose tables still beside it are leftovers). A killed compaction therefore
//! leaves every episode readable; the next `compact` adopts members of a shard already in place
//! whose loose tables are unchanged since (same table digest), removes leftovers and shards with
//! no live member, and compacts what is still loose. A reward version goes into a shard as a new
//! table under a new name, then `shard.json` is replaced: that rename is its commit point
//! (`rewards`).

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use bytes::Bytes;
use serde::Serialize;

use super::error::{Result, StoreError};
use super::manifest::{
    self, COMMIT_FILE, CommitRecord, CompactedRef, Manifest, RewardVersion, SHARD_FILE,
    STAGING_DIR, ShardManifest, ShardMember, ShardReward,
};
use super::reader::Dataset;
use super::shard;
use super::stats::FeatureStats;
use super::tables::{self, RowGroupFile};
use super::writer::DatasetWriter;

/// The format version of a compacted dataset, shard or commit record.
pub const COMPACTED_FORMAT_VERSION: u32 = manifest::FORMAT_VERSION;

/// Default rows per row group of a shard's tables (rounded up to whole episodes): small enough
/// that reading one episode decodes little, large enough that footers stay small.
pub const DEFAULT_ROW_GROUP_ROWS: u64 = 4096;

/// Default bound on a shard's tables.
pub const DEFAULT_MAX_SHARD_BYTES: u64 = 64 << 20;

/// How to compact.
#[derive(Debug, Clone)]
pub struct CompactOptions {
    /// A shard holds episodes whose loose tables total at most this many bytes (at least one
    /// episode per shard).
    pub max_shard_bytes: u64,
    /// A row group holds whole episodes, closed once it has at least this many rows.
    pub row_group_rows: u64,
}

impl Default for CompactOptions {
    fn default() -> Self {
        CompactOptions {
            max_shard_bytes: DEFAULT_MAX_SHARD_BYTES,
            row_group_rows: DEFAULT_ROW_GROUP_ROWS,
        }
    }
}

/// What a compaction did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct CompactSummary {
    /// Episodes whose tables moved into a shard by this run (adopted ones included).
    pub episodes_compacted: usize,
    /// Of those, members of a shard an interrupted run had already put in place.
    pub episodes_adopted: usize,
    /// Episodes already compacted before this run.
    pub episodes_already_compacted: usize,
    pub shards_written: usize,
    /// Shards removed because every member was deleted.
    pub shards_removed: usize,
    /// Files an interrupted run left behind, removed.
    pub leftovers_removed: usize,
    /// Files holding the listed episodes (commit records, tables, videos, shard files).
    pub files_before: usize,
    pub files_after: usize,
    pub bytes_before: u64,
    pub bytes_after: u64,
}

/// Compacts the dataset at `dir`: takes the write lock (a dataset being written is refused),
/// finishes an interrupted compaction, then moves every loose episode's tables into new shards.
/// `progress(done, total)` counts the loose episodes handled.
pub fn compact(
    dir: &Path,
    options: &CompactOptions,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<CompactSummary> {
    if options.max_shard_bytes == 0 || options.row_group_rows == 0 {
        return Err(StoreError::Config(
            "the shard size bound and row-group length must be positive".into(),
        ));
    }
    let writer = DatasetWriter::open(dir)?;
    let ds = Dataset::open(dir)?;
    refuse_damaged(dir, &ds)?;
    let mut summary = CompactSummary::default();
    (summary.files_before, summary.bytes_before) = footprint(&ds)?;
    let mut changed = false;

    // 1. Finish what an interrupted run left: adopt, clean, drop dead shards.
    let shards_dir = manifest::shards_dir(dir);
    let mut existing = list_shards(&shards_dir)?;
    let mut next_shard = existing.last().map_or(0, |(n, _)| n + 1);
    for (_, name) in std::mem::take(&mut existing) {
        let shard_dir = shards_dir.join(&name);
        let shard = manifest::read_shard_manifest(&shard_dir)?;
        let mut live = 0usize;
        let mut adopt = Vec::new();
        for m in &shard.episodes {
            let Ok(record) = ds.episode(m.episode_id) else {
                continue;
            };
            match &record.compacted {
                Some(c) if c.shard == name => live += 1,
                Some(_) => {}
                None if manifest::tables_digest(record) == m.source_sha256
                    && m.rows == u64::from(record.length) + 1 =>
                {
                    adopt.push((record.clone(), m.clone()));
                }
                None => {}
            }
        }
        if live == 0 && adopt.is_empty() {
            tracing::info!(shard = %name, "removing a shard no episode uses");
            fs::remove_dir_all(&shard_dir)
                .map_err(|e| StoreError::io("removing an unused shard", &shard_dir, e))?;
            summary.shards_removed += 1;
            changed = true;
            continue;
        }
        summary.leftovers_removed += remove_unlisted(&shard_dir, &shard)?;
        if !adopt.is_empty() {
            tracing::info!(shard = %name, episodes = adopt.len(), "finishing an interrupted compaction");
            writer.require_format_version(COMPACTED_FORMAT_VERSION)?;
            point_at_shard(&ds, &writer, &name, &adopt)?;
            summary.episodes_adopted += adopt.len();
            summary.episodes_compacted += adopt.len();
            changed = true;
        }
    }
    let ds = Dataset::open(dir)?;
    for record in ds.episodes() {
        if record.compacted.is_some() {
            summary.leftovers_removed += remove_loose_tables(&ds, record, true)?;
        }
    }
    summary.episodes_already_compacted = ds
        .episodes()
        .iter()
        .filter(|e| e.compacted.is_some())
        .count()
        - summary.episodes_adopted;

    // 2. Loose episodes into new shards, in id order, bounded in size.
    let loose: Vec<&CommitRecord> = ds
        .episodes()
        .iter()
        .filter(|e| e.compacted.is_none())
        .collect();
    let mut groups: Vec<Vec<&CommitRecord>> = Vec::new();
    let mut acc = 0u64;
    for record in &loose {
        let size: u64 = record
            .files
            .iter()
            .filter(|f| manifest::is_table_file(&f.name))
            .map(|f| f.size_bytes)
            .sum();
        match groups.last_mut() {
            Some(g) if acc + size <= options.max_shard_bytes => {
                g.push(record);
                acc += size;
            }
            _ => {
                groups.push(vec![record]);
                acc = size;
            }
        }
    }
    let total = loose.len() as u64;
    let mut done = 0u64;
    progress(0, total);
    for group in groups {
        let name = manifest::shard_dir_name(next_shard);
        next_shard += 1;
        let members = build_shard(&ds, &writer, &name, &group, options, &mut |n| {
            done += n;
            progress(done, total)
        })?;
        summary.shards_written += 1;
        summary.episodes_compacted += members.len();
        changed = true;
    }
    if changed {
        writer.note_provenance()?;
    }
    drop(writer);
    let after = Dataset::open(dir)?;
    (summary.files_after, summary.bytes_after) = footprint(&after)?;
    if changed {
        super::card::write_card(dir)?;
    }
    tracing::debug!(?summary, "compacted");
    Ok(summary)
}

fn refuse_damaged(dir: &Path, ds: &Dataset) -> Result<()> {
    if let Some((path, why)) = ds.damaged().first() {
        return Err(StoreError::Config(format!(
            "{} has damaged episodes ({}: {why}); hint: run hbl store verify",
            dir.display(),
            path.display()
        )));
    }
    Ok(())
}

/// Number of files and bytes holding the listed episodes (and their shards).
fn footprint(ds: &Dataset) -> Result<(usize, u64)> {
    let mut files = 0usize;
    let mut bytes = 0u64;
    for e in ds.episodes() {
        files += 1 + e.files.len();
        bytes += e.files.iter().map(|f| f.size_bytes).sum::<u64>();
        let commit = ds.episode_dir(e.episode_id).join(COMMIT_FILE);
        bytes += fs::metadata(&commit).map(|m| m.len()).unwrap_or(0);
    }
    for rel in ds.shard_files()? {
        files += 1;
        bytes += fs::metadata(ds.dir().join(&rel))
            .map(|m| m.len())
            .unwrap_or(0);
    }
    Ok((files, bytes))
}

/// Shards on disk, by number.
fn list_shards(shards_dir: &Path) -> Result<Vec<(u64, String)>> {
    let mut out = Vec::new();
    let entries = match fs::read_dir(shards_dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(StoreError::io("listing shards", shards_dir, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| StoreError::io("listing shards", shards_dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(n) = manifest::parse_shard_dir_name(&name) {
            out.push((n, name));
        }
    }
    out.sort();
    Ok(out)
}

/// Removes files of a shard directory that its `shard.json` does not list (temporary files
/// and superseded reward tables of an interrupted writer). Returns how many.
fn remove_unlisted(shard_dir: &Path, shard: &ShardManifest) -> Result<usize> {
    let mut n = 0;
    let entries =
        fs::read_dir(shard_dir).map_err(|e| StoreError::io("listing a shard", shard_dir, e))?;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name == SHARD_FILE || shard.file(&name).is_some() {
            continue;
        }
        let path = entry.path();
        fs::remove_file(&path)
            .map_err(|e| StoreError::io("removing a leftover shard file", &path, e))?;
        n += 1;
    }
    Ok(n)
}

/// Removes a compacted episode's loose tables. With `unlisted_only`, only tables its record
/// does not list (leftovers); a compacted record lists none anyway.
fn remove_loose_tables(ds: &Dataset, record: &CommitRecord, unlisted_only: bool) -> Result<usize> {
    let ep_dir = ds.episode_dir(record.episode_id);
    let mut n = 0;
    let Ok(entries) = fs::read_dir(&ep_dir) else {
        return Ok(0);
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !manifest::is_table_file(&name) || (unlisted_only && record.file(&name).is_some()) {
            continue;
        }
        let path = entry.path();
        fs::remove_file(&path)
            .map_err(|e| StoreError::io("removing a compacted episode's loose table", &path, e))?;
        n += 1;
    }
    Ok(n)
}

/// Test hook: with `HBL_FAILPOINT=NAME` (or `NAME:N`) set, the process aborts, as if killed,
/// the first (or `N`th) time it reaches the point of that name, so tests can check every
/// intermediate state a crash can leave.
pub(crate) fn failpoint(name: &str) {
    static POINT: std::sync::OnceLock<Option<(String, u64)>> = std::sync::OnceLock::new();
    static HITS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let point = POINT.get_or_init(|| {
        let v = std::env::var("HBL_FAILPOINT").ok()?;
        Some(match v.split_once(':') {
            Some((n, k)) => (n.to_string(), k.parse().unwrap_or(1)),
            None => (v, 1),
        })
    });
    if let Some((point, nth)) = point
        && point == name
        && HITS.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1 == *nth
    {
        tracing::warn!(failpoint = name, "aborting at a test failpoint");
        std::process::abort();
    }
}

/// Builds shard `name` from `group` (loose episodes in id order), puts it in place, points the
/// members at it and deletes their loose tables. Returns the members.
fn build_shard(
    ds: &Dataset,
    writer: &DatasetWriter,
    name: &str,
    group: &[&CommitRecord],
    options: &CompactOptions,
    progress: &mut dyn FnMut(u64),
) -> Result<Vec<ShardMember>> {
    let dir = ds.dir();
    let staging = dir
        .join(STAGING_DIR)
        .join(format!("{name}-{}", std::process::id()));
    let result = stage_shard(ds, name, group, options, &staging, &mut *progress);
    let shard = match result {
        Ok(s) => s,
        Err(e) => {
            let _ = fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    failpoint("compact-staged");
    let shards_dir = manifest::shards_dir(dir);
    if !shards_dir.exists() {
        fs::create_dir_all(&shards_dir)
            .map_err(|e| StoreError::io("creating shards/", &shards_dir, e))?;
        manifest::sync_dir(dir)?;
    }
    let target = shards_dir.join(name);
    fs::rename(&staging, &target)
        .map_err(|e| StoreError::io("putting a shard in place", &target, e))?;
    manifest::sync_dir(&shards_dir)?;
    tracing::debug!(
        shard = name,
        episodes = shard.episodes.len(),
        "shard in place"
    );
    failpoint("compact-renamed");
    writer.require_format_version(COMPACTED_FORMAT_VERSION)?;
    let pairs: Vec<(CommitRecord, ShardMember)> = group
        .iter()
        .map(|r| (*r).clone())
        .zip(shard.episodes.iter().cloned())
        .collect();
    point_at_shard(ds, writer, name, &pairs)?;
    progress(group.len() as u64 % 64);
    Ok(shard.episodes)
}

/// Writes shard `name` of `group` into `staging` (created here): every table, fsynced, then
/// `shard.json`. Returns the shard's manifest.
fn stage_shard(
    ds: &Dataset,
    name: &str,
    group: &[&CommitRecord],
    options: &CompactOptions,
    staging: &Path,
    progress: &mut dyn FnMut(u64),
) -> Result<ShardManifest> {
    let m = ds.manifest();
    fs::create_dir_all(staging)
        .map_err(|e| StoreError::io("creating a shard's staging directory", staging, e))?;
    let table_err = |file: &str| {
        let path = staging.join(file);
        move |e: tables::TableError| StoreError::parquet(&path, e)
    };
    let versions = member_versions(&m, group);
    let steps_name = manifest::steps_file().to_string();
    let mut steps = RowGroupFile::steps(&m.env, name).map_err(table_err(&steps_name))?;
    let mut rewards: Vec<(String, String, RowGroupFile)> = Vec::new();
    for v in &versions {
        let file = manifest::reward_file(&v.name);
        let w = RowGroupFile::rewards(&v.name, &v.params_sha256, name).map_err(table_err(&file))?;
        rewards.push((v.name.clone(), file, w));
    }
    let mut indexes: Vec<(String, String, RowGroupFile)> = Vec::new();
    for c in &m.cameras {
        let file = manifest::frame_index_file(&c.spec.name);
        let w = RowGroupFile::frame_index(&c.spec.name, name).map_err(table_err(&file))?;
        indexes.push((c.spec.name.clone(), file, w));
    }
    let mut members = Vec::with_capacity(group.len());
    let mut row_groups: Vec<u32> = Vec::new();
    let mut in_group = (0u32, 0u64);
    let mut row_offset = 0u64;
    // Per reward version: each member's return and reward statistics.
    type PerMember = (Vec<Option<f64>>, Vec<Option<FeatureStats>>);
    let mut reward_meta: Vec<PerMember> = vec![(Vec::new(), Vec::new()); rewards.len()];
    for (k, record) in group.iter().enumerate() {
        let id = record.episode_id;
        let cols = ds.read_step_columns(id)?;
        let rows = cols.rows();
        steps
            .push(&tables::steps_batch(&m.env, &cols).map_err(table_err(&steps_name))?)
            .map_err(table_err(&steps_name))?;
        for ((v, file, w), (returns, stats)) in rewards.iter_mut().zip(&mut reward_meta) {
            let values: Vec<Option<f64>> = if record.returns.contains_key(v.as_str()) {
                tables::reward_rows(&ds.read_rewards(id, v)?)
            } else {
                vec![None; rows]
            };
            w.push(&tables::reward_batch(id, &values).map_err(table_err(file))?)
                .map_err(table_err(file))?;
            returns.push(record.returns.get(v.as_str()).copied());
            stats.push(record.stats.get(&format!("reward.{v}")).copied());
        }
        for (cam, file, w) in &mut indexes {
            let index = ds.frame_index(id, cam)?;
            w.push(&tables::frame_index_batch(&index, Some(id)).map_err(table_err(file))?)
                .map_err(table_err(file))?;
        }
        members.push(ShardMember {
            episode_id: id,
            row_offset,
            rows: rows as u64,
            source_sha256: manifest::tables_digest(record),
        });
        row_offset += rows as u64;
        // Row groups of whole episodes, the same in every table.
        in_group = (in_group.0 + 1, in_group.1 + rows as u64);
        if in_group.1 >= options.row_group_rows || k + 1 == group.len() {
            steps.end_row_group().map_err(table_err(&steps_name))?;
            for (_, file, w) in rewards.iter_mut().chain(indexes.iter_mut()) {
                w.end_row_group().map_err(table_err(file))?;
            }
            row_groups.push(in_group.0);
            in_group = (0, 0);
        }
        if k % 64 == 63 {
            progress(64);
        }
    }
    let mut files = Vec::new();
    let mut reward_map = BTreeMap::new();
    let mut finished: Vec<(String, Vec<u8>)> = vec![(
        steps_name.clone(),
        steps.finish().map_err(table_err(&steps_name))?,
    )];
    for ((v, file, w), (returns, stats)) in rewards.into_iter().zip(reward_meta) {
        reward_map.insert(
            v,
            ShardReward {
                file: file.clone(),
                returns,
                stats,
            },
        );
        let bytes = w.finish().map_err(table_err(&file))?;
        finished.push((file, bytes));
    }
    for (_, file, w) in indexes {
        let bytes = w.finish().map_err(table_err(&file))?;
        finished.push((file, bytes));
    }
    for (file, bytes) in finished {
        let path = staging.join(&file);
        let bytes = Bytes::from(bytes);
        files.push(shard::describe_table(&path, &file, &bytes)?);
        manifest::write_synced(&path, &bytes)?;
    }
    files.sort_by(|a, b| a.name.cmp(&b.name));
    let shard = ShardManifest {
        format_version: COMPACTED_FORMAT_VERSION,
        name: name.to_string(),
        episodes: members,
        row_groups,
        files,
        rewards: reward_map,
    };
    let json_path = staging.join(SHARD_FILE);
    manifest::write_synced(
        &json_path,
        &manifest::shard_manifest_json(&json_path, &shard)?,
    )?;
    manifest::sync_dir(staging)?;
    Ok(shard)
}

/// The reward versions of any member of `group`, in the manifest's order, then any
/// unregistered.
fn member_versions(m: &Manifest, group: &[&CommitRecord]) -> Vec<RewardVersion> {
    let held: BTreeSet<&str> = group
        .iter()
        .flat_map(|r| r.returns.keys().map(String::as_str))
        .collect();
    let mut versions: Vec<RewardVersion> = m
        .reward_versions
        .iter()
        .filter(|v| held.contains(v.name.as_str()))
        .cloned()
        .collect();
    let unregistered = held
        .iter()
        .filter(|n| !m.reward_versions.iter().any(|v| v.name == **n))
        .map(|n| RewardVersion {
            name: n.to_string(),
            function: String::new(),
            params: serde_json::Value::Null,
            params_sha256: String::new(),
        });
    versions.extend(unregistered);
    versions
}

/// Replaces each member's commit record by one pointing at shard `name`, then deletes the
/// member's loose tables.
fn point_at_shard(
    ds: &Dataset,
    writer: &DatasetWriter,
    name: &str,
    members: &[(CommitRecord, ShardMember)],
) -> Result<()> {
    let records: Vec<(PathBuf, CommitRecord)> = members
        .iter()
        .map(|(r, m)| {
            let mut c = r.clone();
            c.format_version = COMPACTED_FORMAT_VERSION.max(c.format_version);
            c.files.retain(|f| !manifest::is_table_file(&f.name));
            // Reward versions now live in the shard (see `ShardManifest`).
            c.returns.clear();
            c.stats.retain(|k, _| !k.starts_with("reward."));
            c.compacted = Some(CompactedRef {
                shard: name.to_string(),
                row_offset: m.row_offset,
                rows: m.rows,
            });
            (ds.episode_dir(r.episode_id), c)
        })
        .collect();
    let refs: Vec<(PathBuf, &CommitRecord)> = records.iter().map(|(p, r)| (p.clone(), r)).collect();
    let half = refs.len() / 2;
    writer.replace_commits(&refs[..half])?;
    failpoint("compact-half-committed");
    writer.replace_commits(&refs[half..])?;
    failpoint("compact-committed");
    for (k, (_, record)) in records.iter().enumerate() {
        if k == half {
            failpoint("compact-half-deleted");
        }
        remove_loose_tables(ds, record, false)?;
    }
    Ok(())
}
