//! Reward versions written after the fact (`relabel`, `reshape`, a live run's extra versions):
//! `DatasetWriter::write_rewards_batch` and its one-episode form, for loose episodes (a table
//! beside the steps, the commit record replaced) and for compacted ones (a new table in the
//! shard, `shard.json` replaced). Both halves refuse, before anything is written, different
//! rewards under an existing version unless forced.
//!
//! A reward version goes into a shard as a new table under a new name, then `shard.json` is
//! replaced: that rename is its commit point (see `compact` for the shard layout).

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use bytes::Bytes;
use rayon::prelude::*;

use super::compact::{COMPACTED_FORMAT_VERSION, failpoint};
use super::error::{Result, StoreError, schema_or_parquet};
use super::manifest::{
    self, COMMIT_FILE, CommitRecord, FileEntry, RewardVersion, SHARD_FILE, ShardManifest,
    ShardReward,
};
use super::shard;
use super::stats::FeatureStats;
use super::tables::{self, RowGroupFile};
use super::writer::{DatasetWriter, sync_paths};

/// What a batch of reward writes did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BatchOutcome {
    pub written: usize,
    pub unchanged: usize,
}

/// The refusal of different rewards under an existing version name, for loose and compacted
/// episodes alike.
fn refuse_different(episode: u64, version: &str) -> StoreError {
    StoreError::RewardsDiffer {
        episode,
        version: version.to_string(),
    }
}

/// A loose episode's new reward table, checked and encoded, not yet written.
struct LooseWrite<'a> {
    ep_dir: PathBuf,
    commit_path: PathBuf,
    record: CommitRecord,
    rewards: &'a [f64],
    bytes: Vec<u8>,
    sha: String,
}

/// A batch sorted out before anything is written.
struct Prepared<'a> {
    loose: Vec<LooseWrite<'a>>,
    /// Compacted episodes by shard name: `(episode id, rewards)`.
    compacted: BTreeMap<String, Vec<(u64, &'a [f64])>>,
    unchanged: usize,
}

impl DatasetWriter {
    /// Stores a reward version for one committed episode beside its steps; see
    /// `write_rewards_batch`. Returns whether anything changed.
    pub fn write_rewards(
        &self,
        id: u64,
        version: &RewardVersion,
        rewards: &[f64],
        force: bool,
    ) -> Result<bool> {
        Ok(self
            .write_rewards_batch(version, &[(id, rewards.to_vec())], force)?
            .written
            == 1)
    }

    /// Stores a reward version for many committed episodes beside their steps. Per episode:
    /// the reward table is written under a hidden temporary name, then renamed into place, then
    /// the commit record is atomically replaced by one that lists it. Durability is batched
    /// (one `syncfs` per phase instead of an fsync per file), and the phases are ordered so a
    /// crash leaves each episode with either its old commit record or the new one and a
    /// complete table. Rewards equal to those already stored change nothing; different rewards
    /// under an existing name are refused (before anything is written) unless `force`.
    /// Compacted episodes are grouped by shard: one new reward table and one `shard.json`
    /// replacement per shard, whatever the number of members (see `compact`).
    pub fn write_rewards_batch(
        &self,
        version: &RewardVersion,
        items: &[(u64, Vec<f64>)],
        force: bool,
    ) -> Result<BatchOutcome> {
        manifest::validate_reward_name(&version.name)?;
        let name = manifest::reward_file(&version.name);
        let Prepared {
            mut loose,
            compacted,
            mut unchanged,
        } = self.prepare_rewards(version, &name, items, force)?;
        let mut shard_plans = Vec::with_capacity(compacted.len());
        for (shard, members) in compacted {
            let plan = plan_shard_rewards(self.dir(), &shard, version, &members, force)?;
            unchanged += plan.unchanged;
            shard_plans.push(plan);
        }
        // Every table written now has the current layout: the manifest says so before any of
        // them can be read.
        if !loose.is_empty() || shard_plans.iter().any(|p| p.file.is_some()) {
            self.require_format_version(manifest::FORMAT_VERSION)?;
        }
        let mut written_shard_members = 0;
        for plan in shard_plans {
            written_shard_members += write_shard_rewards(plan)?;
        }
        if loose.is_empty() {
            return Ok(BatchOutcome {
                written: written_shard_members,
                unchanged,
            });
        }
        write_loose_rewards(version, &name, &mut loose)?;
        Ok(BatchOutcome {
            written: loose.len() + written_shard_members,
            unchanged,
        })
    }

    /// Phase 0 of `write_rewards_batch`: checks and encodes everything; nothing is written if
    /// any episode refuses.
    fn prepare_rewards<'a>(
        &self,
        version: &RewardVersion,
        name: &str,
        items: &'a [(u64, Vec<f64>)],
        force: bool,
    ) -> Result<Prepared<'a>> {
        let mut prepared = Prepared {
            loose: Vec::with_capacity(items.len()),
            compacted: BTreeMap::new(),
            unchanged: 0,
        };
        // Commit records are many small files: read them in parallel. A compacted episode's
        // rewards go to its shard, so its record needs no full parse.
        let heads: Vec<Result<(Vec<u8>, manifest::CommitHead)>> = items
            .par_iter()
            .map(|(id, _)| {
                let path = manifest::episodes_dir(self.dir())
                    .join(manifest::episode_dir_name(*id))
                    .join(COMMIT_FILE);
                let bytes =
                    manifest::read_limited(&path, "a commit record", manifest::MAX_JSON_BYTES)?;
                let head = manifest::parse_commit_head(&path, &bytes)?;
                Ok((bytes, head))
            })
            .collect();
        for ((id, rewards), head) in items.iter().zip(heads) {
            let id = *id;
            let ep_dir = manifest::episodes_dir(self.dir()).join(manifest::episode_dir_name(id));
            let commit_path = ep_dir.join(COMMIT_FILE);
            let (bytes, head) = head?;
            if rewards.len() != head.length as usize {
                return Err(StoreError::BadEpisode {
                    episode: id,
                    message: format!(
                        "{} rewards for an episode of {} steps",
                        rewards.len(),
                        head.length
                    ),
                });
            }
            if let Some((k, r)) = rewards.iter().enumerate().find(|(_, r)| !r.is_finite()) {
                return Err(StoreError::BadStep {
                    episode: id,
                    step: k as u64,
                    field: format!("reward {}", version.name),
                    message: format!("is {r}"),
                });
            }
            if let Some(c) = head.compacted {
                prepared
                    .compacted
                    .entry(c.shard)
                    .or_default()
                    .push((id, rewards.as_slice()));
                continue;
            }
            let record = manifest::parse_commit(&commit_path, &bytes)?;
            let bytes = tables::encode_rewards(id, rewards, &version.name, &version.params_sha256)
                .map_err(|e| StoreError::parquet(ep_dir.join(name), e))?;
            let sha = manifest::sha256_hex(&bytes);
            if let Some(existing) = record.file(name) {
                // Unforced, equal values are enough: a table of an older layout holds them in
                // other bytes. Forced, other bytes are rewritten (the table's metadata names
                // the version's parameters, which a forced write may change).
                if existing.sha256 == sha
                    || (!force && same_rewards(&ep_dir.join(name), existing, id, rewards)?)
                {
                    prepared.unchanged += 1;
                    continue;
                }
                if !force {
                    return Err(refuse_different(id, &version.name));
                }
            }
            prepared.loose.push(LooseWrite {
                ep_dir,
                commit_path,
                record,
                rewards,
                bytes,
                sha,
            });
        }
        Ok(prepared)
    }
}

/// Whether the loose reward table at `path` holds exactly `rewards`: a table of the same values
/// can have other bytes (one written in an older layout, without `episode_id`).
fn same_rewards(path: &Path, entry: &FileEntry, id: u64, rewards: &[f64]) -> Result<bool> {
    let bytes = Bytes::from(manifest::read_checked(path, entry)?);
    let batches = tables::read_batches(bytes, &tables::reward_schema(), None)
        .map_err(|e| schema_or_parquet(path, e))?;
    let stored = tables::decode_rewards(&batches, id, rewards.len() + 1)
        .map_err(|e| StoreError::parquet(path, e))?;
    Ok(stored
        .iter()
        .map(|r| r.to_bits())
        .eq(rewards.iter().map(|r| r.to_bits())))
}

/// Phases 1 to 3 of `write_rewards_batch` for loose episodes: the tables, then the commit
/// records, then the commit points, each phase's durability batched.
fn write_loose_rewards(
    version: &RewardVersion,
    name: &str,
    prepared: &mut [LooseWrite<'_>],
) -> Result<()> {
    let tmp_name = format!(".{name}.tmp-{}", std::process::id());
    let ep_dirs: Vec<PathBuf> = prepared.iter().map(|p| p.ep_dir.clone()).collect();
    // Phase 1: every table under its temporary name, then their fsyncs, in parallel.
    let mut written = Vec::with_capacity(prepared.len());
    for p in prepared.iter() {
        let tmp = p.ep_dir.join(&tmp_name);
        fs::write(&tmp, &p.bytes).map_err(|e| StoreError::io("writing a reward table", &tmp, e))?;
        written.push(tmp);
    }
    sync_paths(&written)?;
    // Phase 2: tables into place and new commit records under temporary names, synced.
    let commit_tmp = format!(".{COMMIT_FILE}.tmp-{}", std::process::id());
    written.clear();
    for p in prepared.iter_mut() {
        let LooseWrite {
            ep_dir,
            record,
            rewards,
            bytes,
            sha,
            ..
        } = p;
        let final_path = ep_dir.join(name);
        fs::rename(ep_dir.join(&tmp_name), &final_path)
            .map_err(|e| StoreError::io("renaming a reward table into place", &final_path, e))?;
        record.files.retain(|f| f.name != name);
        record.files.push(FileEntry {
            name: name.to_string(),
            size_bytes: bytes.len() as u64,
            sha256: sha.clone(),
            chunks: None,
        });
        record.files.sort_by(|a, b| a.name.cmp(&b.name));
        record.format_version = record.format_version.max(manifest::LOOSE_FORMAT_VERSION);
        record
            .returns
            .insert(version.name.clone(), rewards.iter().sum());
        let mut stats = FeatureStats::default();
        for &r in rewards.iter() {
            stats.push(r);
        }
        record
            .stats
            .insert(format!("reward.{}", version.name), stats);
        let json = serde_json::to_vec_pretty(&*record).map_err(|e| StoreError::BadManifest {
            path: ep_dir.join(COMMIT_FILE),
            message: e.to_string(),
        })?;
        let tmp = ep_dir.join(&commit_tmp);
        fs::write(&tmp, json).map_err(|e| StoreError::io("writing a commit record", &tmp, e))?;
        written.push(tmp);
    }
    written.extend(ep_dirs.iter().cloned());
    sync_paths(&written)?;
    // Phase 3: the commit points, then the directories that hold them.
    for p in prepared.iter() {
        fs::rename(p.ep_dir.join(&commit_tmp), &p.commit_path)
            .map_err(|e| StoreError::io("replacing a commit record", &p.commit_path, e))?;
    }
    sync_paths(&ep_dirs)
}

/// A planned write of one reward version into one shard.
struct ShardRewardPlan {
    shard_dir: PathBuf,
    shard: ShardManifest,
    /// The new reward table (file name and bytes), if its rows change.
    file: Option<(String, Bytes)>,
    /// Whether shard.json changes (rows, or members gaining the version).
    changed: bool,
    written: usize,
    unchanged: usize,
}

/// Plans writing `version` for some members of shard `shard_name` (`(episode id, rewards)`
/// each): rows of other members are kept as they are. Refuses, before anything is written,
/// different rewards under an existing version unless `force`.
fn plan_shard_rewards(
    dir: &Path,
    shard_name: &str,
    version: &RewardVersion,
    members: &[(u64, &[f64])],
    force: bool,
) -> Result<ShardRewardPlan> {
    let shard_dir = manifest::shards_dir(dir).join(shard_name);
    let mut shard = manifest::read_shard_manifest(&shard_dir)?;
    let total: u64 = shard.episodes.iter().map(|m| m.rows).sum();
    let existing = shard.rewards.get(&version.name).cloned();
    let mut values: Vec<Option<f64>> = match &existing {
        Some(r) => {
            let path = shard_dir.join(&r.file);
            let entry = shard.file(&r.file).ok_or_else(|| StoreError::BadManifest {
                path: shard_dir.join(SHARD_FILE),
                message: format!(
                    "reward version {} names {}, which is not listed",
                    version.name, r.file
                ),
            })?;
            let bytes = Bytes::from(manifest::read_listed(&path, entry.size_bytes)?);
            shard::check_table(&path, entry, &bytes, &shard)?;
            let batches = tables::read_batches(bytes, &tables::reward_schema(), None)
                .map_err(|e| schema_or_parquet(&path, e))?;
            tables::decode_reward_values(&batches).map_err(|e| StoreError::parquet(&path, e))?
        }
        None => vec![None; total as usize],
    };
    if values.len() as u64 != total {
        return Err(StoreError::BadManifest {
            path: shard_dir.join(SHARD_FILE),
            message: format!(
                "reward version {} has {} rows for {total} member rows",
                version.name,
                values.len()
            ),
        });
    }
    let n = shard.episodes.len();
    let mut entry = existing.clone().unwrap_or_else(|| ShardReward {
        file: String::new(),
        returns: vec![None; n],
        stats: vec![None; n],
    });
    if entry.returns.len() != n || entry.stats.len() != n {
        return Err(StoreError::BadManifest {
            path: shard_dir.join(SHARD_FILE),
            message: format!(
                "reward version {} lists {} returns for {n} members",
                version.name,
                entry.returns.len()
            ),
        });
    }
    let mut rows_changed = false;
    let mut written = 0;
    let mut unchanged = 0;
    for &(id, rewards) in members {
        let i = shard.member(id).ok_or_else(|| StoreError::BadEpisode {
            episode: id,
            message: format!("shard {shard_name} does not list this episode"),
        })?;
        let m = &shard.episodes[i];
        if m.rows != rewards.len() as u64 + 1 {
            return Err(StoreError::BadEpisode {
                episode: id,
                message: format!(
                    "{} rewards for {} rows in shard {shard_name}",
                    rewards.len(),
                    m.rows
                ),
            });
        }
        let range = m.row_offset as usize..(m.row_offset + m.rows) as usize;
        let new = tables::reward_rows(rewards);
        let same = values[range.clone()]
            .iter()
            .zip(&new)
            .all(|(a, b)| a.map(f64::to_bits) == b.map(f64::to_bits));
        let listed = entry.returns[i].is_some();
        if same && listed {
            unchanged += 1;
            continue;
        }
        if listed && !force {
            return Err(refuse_different(id, &version.name));
        }
        if !same {
            values[range].copy_from_slice(&new);
            rows_changed = true;
        }
        let mut stats = FeatureStats::default();
        for &r in rewards {
            stats.push(r);
        }
        entry.returns[i] = Some(rewards.iter().sum());
        entry.stats[i] = Some(stats);
        written += 1;
    }
    let file = if rows_changed || (existing.is_none() && written > 0) {
        let name = next_reward_file(&version.name, existing.as_ref().map(|r| r.file.as_str()));
        let path = shard_dir.join(&name);
        let err = |e: tables::TableError| StoreError::parquet(&path, e);
        let mut w = RowGroupFile::rewards(&version.name, &version.params_sha256, shard_name)
            .map_err(err)?;
        let mut member = 0usize;
        for &count in &shard.row_groups {
            for m in &shard.episodes[member..member + count as usize] {
                let range = m.row_offset as usize..(m.row_offset + m.rows) as usize;
                w.push(&tables::reward_batch(m.episode_id, &values[range]).map_err(err)?)
                    .map_err(err)?;
            }
            w.end_row_group().map_err(err)?;
            member += count as usize;
        }
        entry.file = name.clone();
        Some((name, Bytes::from(w.finish().map_err(err)?)))
    } else {
        None
    };
    let changed = written > 0;
    if changed {
        shard.rewards.insert(version.name.clone(), entry);
    }
    Ok(ShardRewardPlan {
        shard_dir,
        shard,
        file,
        changed,
        written,
        unchanged,
    })
}

/// `reward-<name>.parquet` for a version's first table in a shard, then
/// `reward-<name>+<n>.parquet` (`+` is not allowed in reward names, so names never collide).
fn next_reward_file(version: &str, existing: Option<&str>) -> String {
    let Some(existing) = existing else {
        return manifest::reward_file(version);
    };
    let stem = format!("reward-{version}+");
    let n = existing
        .strip_prefix(&stem)
        .and_then(|rest| rest.strip_suffix(".parquet"))
        .and_then(|n| n.parse::<u64>().ok())
        .unwrap_or(0);
    format!("{stem}{}.parquet", n + 1)
}

/// Carries out a plan: the new table under a temporary name, fsynced, renamed into place, then
/// `shard.json` atomically replaced — the commit point: the members have the new rewards
/// exactly when it lists them — then the superseded table removed. Returns how many members
/// gained or changed the version.
fn write_shard_rewards(plan: ShardRewardPlan) -> Result<usize> {
    let ShardRewardPlan {
        shard_dir,
        mut shard,
        file,
        changed,
        written,
        ..
    } = plan;
    if !changed {
        return Ok(0);
    }
    let mut superseded = None;
    if let Some((name, bytes)) = file {
        let tmp = shard_dir.join(format!(".{name}.tmp-{}", std::process::id()));
        manifest::write_synced(&tmp, &bytes)?;
        let path = shard_dir.join(&name);
        fs::rename(&tmp, &path)
            .map_err(|e| StoreError::io("putting a shard reward table in place", &path, e))?;
        failpoint("shard-reward-renamed");
        let entry = shard::describe_table(&path, &name, &bytes)?;
        let listed: BTreeSet<&str> = shard.rewards.values().map(|r| r.file.as_str()).collect();
        let old: Vec<String> = shard
            .files
            .iter()
            .filter(|f| f.name.starts_with("reward-") && !listed.contains(f.name.as_str()))
            .map(|f| f.name.clone())
            .collect();
        shard
            .files
            .retain(|f| f.name != name && !old.contains(&f.name));
        shard.files.push(entry);
        shard.files.sort_by(|a, b| a.name.cmp(&b.name));
        superseded = Some(old);
    }
    shard.format_version = shard.format_version.max(COMPACTED_FORMAT_VERSION);
    let json_path = shard_dir.join(SHARD_FILE);
    manifest::write_atomic(
        &json_path,
        &manifest::shard_manifest_json(&json_path, &shard)?,
    )?;
    failpoint("shard-reward-listed");
    for old in superseded.unwrap_or_default() {
        let old_path = shard_dir.join(&old);
        if let Err(e) = fs::remove_file(&old_path) {
            tracing::warn!(path = %old_path.display(), error = %e, "could not remove a superseded shard reward table");
        }
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reward_file_generations_never_collide_with_names() {
        assert_eq!(next_reward_file("v2", None), "reward-v2.parquet");
        assert_eq!(
            next_reward_file("v2", Some("reward-v2.parquet")),
            "reward-v2+1.parquet"
        );
        assert_eq!(
            next_reward_file("v2", Some("reward-v2+1.parquet")),
            "reward-v2+2.parquet"
        );
        assert_eq!(
            next_reward_file("v2.1", Some("reward-v2.1.parquet")),
            "reward-v2.1+1.parquet"
        );
    }
}
