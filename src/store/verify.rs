//! `verify`: re-hashes every file of a dataset, checks every table against its schema and
//! the commit record, and checks frame counts against step counts — naming every damaged
//! file instead of stopping at the first. It changes nothing.
//!
//! Shards (format version 2) are checked whole — every file's size and SHA-256, footer and
//! row-group checksums, row counts against the members — and each compacted episode's rows are
//! then read through the same path as any reader. A shard no listed episode uses (left by an
//! interrupted compaction, or whose members were all deleted) is a leftover, as are loose tables
//! still beside a compacted episode and unlisted reward tables.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use bytes::Bytes;
use rayon::prelude::*;
use serde::Serialize;

use super::error::Result;
use super::manifest::{self, COMMIT_FILE, CommitRecord, CompactedRef, SHARD_FILE, ShardManifest};
use super::reader::Dataset;
use super::{shard, video};

/// One thing wrong with a dataset.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Problem {
    pub path: PathBuf,
    pub message: String,
}

/// What `verify` looked at and what it found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct VerifyReport {
    pub episodes_checked: usize,
    pub episodes_ok: usize,
    pub files_checked: usize,
    pub bytes_checked: u64,
    /// Uncommitted episodes left in staging, and reward tables not yet listed by their commit
    /// record, by an interrupted writer: not part of the dataset, harmless, and removed or
    /// replaced when the writer runs again.
    pub leftovers: usize,
    /// Per reward version the manifest lists: how many episodes do not hold it. Not a problem
    /// (a merge of datasets that did not all have a version leaves it so, and a reader asking
    /// for it is refused with the episode named), but a reader of every episode cannot use it.
    pub rewards_missing: BTreeMap<String, usize>,
    pub problems: Vec<Problem>,
}

impl VerifyReport {
    pub fn is_ok(&self) -> bool {
        self.problems.is_empty()
    }

    /// Adds `other`'s counts and problems (after this report's) to this report.
    fn absorb(&mut self, other: VerifyReport) {
        self.episodes_checked += other.episodes_checked;
        self.episodes_ok += other.episodes_ok;
        self.files_checked += other.files_checked;
        self.bytes_checked += other.bytes_checked;
        self.leftovers += other.leftovers;
        for (name, n) in other.rewards_missing {
            *self.rewards_missing.entry(name).or_default() += n;
        }
        self.problems.extend(other.problems);
    }

    fn problem(&mut self, path: PathBuf, message: impl Into<String>) {
        self.problems.push(Problem {
            path,
            message: message.into(),
        });
    }
}

/// Verifies the dataset at `dir`. Errors only when there is no readable manifest at all;
/// everything else is a `Problem` in the report.
pub fn verify(dir: &Path) -> Result<VerifyReport> {
    let ds = Dataset::open(dir)?;
    let mut report = VerifyReport::default();
    for (path, message) in ds.damaged() {
        report.problems.push(Problem {
            path: path.clone(),
            message: message.clone(),
        });
        report.episodes_checked += 1;
    }
    let staging = dir.join(manifest::STAGING_DIR);
    match fs::symlink_metadata(&staging) {
        Ok(m) if m.is_dir() => {
            if let Ok(entries) = fs::read_dir(&staging) {
                report.leftovers += entries.count();
            }
        }
        Ok(_) => report.problems.push(Problem {
            path: staging,
            message: "is not a directory (writers stage episodes there)".into(),
        }),
        Err(_) => {}
    }
    let shards = verify_shards(&ds, &mut report);
    // Episodes are checked in parallel, each into a report of its own, joined in episode
    // order: the report is the same whatever the thread count.
    let parts: Vec<VerifyReport> = ds
        .episodes()
        .par_iter()
        .map(|record| {
            let mut part = VerifyReport {
                episodes_checked: 1,
                ..VerifyReport::default()
            };
            verify_episode(&ds, record, &shards, &mut part);
            part.episodes_ok = usize::from(part.problems.is_empty());
            part
        })
        .collect();
    for part in parts {
        report.absorb(part);
    }
    Ok(report)
}

/// Checks every shard on disk; returns the readable ones by name.
fn verify_shards(ds: &Dataset, report: &mut VerifyReport) -> BTreeMap<String, ShardManifest> {
    let mut out = BTreeMap::new();
    let shards_dir = manifest::shards_dir(ds.dir());
    let Ok(entries) = fs::read_dir(&shards_dir) else {
        return out;
    };
    let used: BTreeSet<&str> = ds
        .episodes()
        .iter()
        .filter_map(|e| e.compacted.as_ref().map(|c| c.shard.as_str()))
        .collect();
    let mut names: Vec<(String, PathBuf)> = entries
        .flatten()
        .map(|e| (e.file_name().to_string_lossy().into_owned(), e.path()))
        .collect();
    names.sort();
    for (name, path) in names {
        if manifest::parse_shard_dir_name(&name).is_none() || !path.is_dir() {
            report.problem(path, "not a shard directory (expected shard-NNNNNN)");
            continue;
        }
        // Reading checks the manifest's names and counts (members, rows, row groups, rewards).
        let shard = match manifest::read_shard_manifest(&path) {
            Ok(s) => s,
            Err(e) => {
                report.problem(path.join(SHARD_FILE), e.to_string());
                continue;
            }
        };
        if shard.name != name {
            report.problem(
                path.join(SHARD_FILE),
                format!("shard.json names shard {}", shard.name),
            );
        }
        verify_shard_files(&path, &shard, report);
        if !used.contains(name.as_str()) {
            report.leftovers += 1;
        }
        out.insert(name, shard);
    }
    out
}

/// Every file of one shard: listed ones checked whole, unlisted ones reported.
fn verify_shard_files(path: &Path, shard: &ShardManifest, report: &mut VerifyReport) {
    for entry in &shard.files {
        let file = path.join(&entry.name);
        let checked = manifest::read_listed(&file, entry.size_bytes).and_then(|b| {
            let b = Bytes::from(b);
            shard::check_table(&file, entry, &b, shard)
        });
        match checked {
            Ok(()) => {
                report.files_checked += 1;
                report.bytes_checked += entry.size_bytes;
            }
            Err(e) => report.problem(file, e.to_string()),
        }
    }
    if let Ok(files) = fs::read_dir(path) {
        for f in files.flatten() {
            let n = f.file_name().to_string_lossy().into_owned();
            if n == SHARD_FILE || n.starts_with('.') || shard.file(&n).is_some() {
                continue;
            }
            if n.starts_with("reward-") && n.ends_with(".parquet") {
                report.leftovers += 1;
            } else {
                report.problem(f.path(), "file is not listed in shard.json");
            }
        }
    }
}

/// One episode as `verify` sees it: where it is and what was found of it so far.
struct EpisodeCheck<'a> {
    ds: &'a Dataset,
    record: &'a CommitRecord,
    ep_dir: PathBuf,
    /// Its shard, when compacted: the reference and the shard's manifest if readable.
    shard: Option<(&'a CompactedRef, Option<&'a ShardManifest>)>,
    /// Files (and shard tables) whose bytes are known good, so decoding them means something.
    hashed_ok: BTreeSet<String>,
}

fn verify_episode(
    ds: &Dataset,
    record: &CommitRecord,
    shards: &BTreeMap<String, ShardManifest>,
    report: &mut VerifyReport,
) {
    let mut ep = EpisodeCheck {
        ds,
        record,
        ep_dir: ds.episode_dir(record.episode_id),
        shard: record.compacted.as_ref().map(|c| (c, shards.get(&c.shard))),
        hashed_ok: BTreeSet::new(),
    };
    ep.check_listed_files(report);
    ep.check_shard_ref(report);
    ep.check_required_files(report);
    ep.check_reward_versions(report);
    ep.check_tables(report);
    ep.check_frames(report);
}

impl EpisodeCheck<'_> {
    fn id(&self) -> u64 {
        self.record.episode_id
    }

    fn commit_path(&self) -> PathBuf {
        self.ep_dir.join(COMMIT_FILE)
    }

    fn shard_dir(&self, c: &CompactedRef) -> PathBuf {
        manifest::shards_dir(self.ds.dir()).join(&c.shard)
    }

    /// 1. Every listed file is there with its size and hash; nothing else is there.
    fn check_listed_files(&mut self, report: &mut VerifyReport) {
        for entry in &self.record.files {
            let path = self.ep_dir.join(&entry.name);
            match manifest::check_file(&path, entry) {
                Ok(()) => {
                    self.hashed_ok.insert(entry.name.clone());
                    report.files_checked += 1;
                    report.bytes_checked += entry.size_bytes;
                }
                Err(e) => report.problem(path, e.to_string()),
            }
        }
        let Ok(entries) = fs::read_dir(&self.ep_dir) else {
            return;
        };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name == COMMIT_FILE || name.starts_with('.') || self.record.file(&name).is_some() {
                continue;
            }
            let compacted_leftover =
                self.record.compacted.is_some() && manifest::is_table_file(&name);
            if compacted_leftover || (name.starts_with("reward-") && name.ends_with(".parquet")) {
                report.leftovers += 1;
            } else {
                report.problem(entry.path(), "file is not listed in the commit record");
            }
        }
    }

    /// 2a. A compacted episode's rows and reward versions agree with its shard's manifest.
    fn check_shard_ref(&self, report: &mut VerifyReport) {
        let Some((c, s)) = self.shard else {
            return;
        };
        let id = self.id();
        let Some(s) = s else {
            report.problem(
                self.shard_dir(c).join(SHARD_FILE),
                format!(
                    "episode {id} is compacted into shard {}, which cannot be read",
                    c.shard
                ),
            );
            return;
        };
        match s.member(id).map(|i| &s.episodes[i]) {
            Some(m) if m.row_offset == c.row_offset && m.rows == c.rows => {}
            Some(m) => report.problem(
                self.commit_path(),
                format!(
                    "rows {}+{} of shard {}, shard.json says {}+{}",
                    c.row_offset, c.rows, c.shard, m.row_offset, m.rows
                ),
            ),
            None => report.problem(
                self.commit_path(),
                format!("shard {} does not list episode {id}", c.shard),
            ),
        }
        if c.rows != u64::from(self.record.length) + 1 {
            report.problem(
                self.commit_path(),
                format!("{} shard rows for {} steps", c.rows, self.record.length),
            );
        }
        for version in self.record.returns.keys() {
            if !s.rewards.contains_key(version) {
                report.problem(
                    self.shard_dir(c).join(SHARD_FILE),
                    format!("episode {id} has reward version {version}, its shard does not"),
                );
            }
        }
    }

    /// 2b. The files an episode must have: listed, or (tables of a compacted episode) in its
    /// shard.
    fn check_required_files(&mut self, report: &mut VerifyReport) {
        let manifest = self.ds.manifest();
        let live = manifest::reward_file(&manifest.live_reward);
        let mut required = vec![manifest::steps_file().to_string(), live.clone()];
        for c in &manifest.cameras {
            required.push(manifest::video_file(
                &c.spec.name,
                c.profile.file_extension(),
            ));
            required.push(manifest::frame_index_file(&c.spec.name));
        }
        for name in required {
            if self.record.file(&name).is_some() {
                continue;
            }
            match self.shard {
                Some((_, None)) if manifest::is_table_file(&name) => {}
                Some((c, Some(s))) if manifest::is_table_file(&name) => {
                    let held = if name == live {
                        s.rewards.contains_key(&manifest.live_reward)
                            && self.record.returns.contains_key(&manifest.live_reward)
                    } else {
                        s.file(&name).is_some()
                    };
                    if held {
                        self.hashed_ok.insert(name);
                    } else {
                        report.problem(
                            self.shard_dir(c).join(&name),
                            format!(
                                "required table of episode {} is not in its shard",
                                self.id()
                            ),
                        );
                    }
                }
                _ => report.problem(
                    self.ep_dir.join(&name),
                    "required file is not listed in the commit record",
                ),
            }
        }
        if let Some((_, Some(s))) = self.shard {
            for version in self.record.returns.keys() {
                if s.rewards.contains_key(version) {
                    self.hashed_ok.insert(manifest::reward_file(version));
                }
            }
        }
    }

    /// 2c. Which reward versions the manifest lists that the episode does not hold.
    fn check_reward_versions(&self, report: &mut VerifyReport) {
        for v in &self.ds.manifest().reward_versions {
            if !self.record.returns.contains_key(&v.name) {
                *report.rewards_missing.entry(v.name.clone()).or_default() += 1;
            }
        }
    }

    /// Where a table is, for naming it in a problem.
    fn table_path(&self, name: &str) -> PathBuf {
        match self.shard {
            Some((c, s)) => {
                let file = name
                    .strip_prefix("reward-")
                    .and_then(|v| v.strip_suffix(".parquet"))
                    .and_then(|v| s.and_then(|s| s.rewards.get(v)))
                    .map(|r| r.file.clone())
                    .unwrap_or_else(|| name.to_string());
                self.shard_dir(c).join(file)
            }
            None => self.ep_dir.join(name),
        }
    }

    /// 3. Tables decode, match the schema and agree with the commit record.
    fn check_tables(&self, report: &mut VerifyReport) {
        let (ds, id) = (self.ds, self.id());
        if self.hashed_ok.contains(manifest::steps_file())
            && let Err(e) = ds.read_step_columns(id)
        {
            report.problem(self.table_path(manifest::steps_file()), e.to_string());
        }
        for (version, expected) in &self.record.returns {
            let name = manifest::reward_file(version);
            if !self.hashed_ok.contains(&name) {
                continue;
            }
            match ds.read_rewards(id, version) {
                Ok(r) => {
                    let sum: f64 = r.iter().sum();
                    if sum.to_bits() != expected.to_bits() {
                        report.problem(
                            self.table_path(&name),
                            format!("rewards sum to {sum}, the commit record says {expected}"),
                        );
                    }
                }
                Err(e) => report.problem(self.table_path(&name), e.to_string()),
            }
        }
    }

    /// 4. Frame counts: index rows, container packets and steps all agree.
    fn check_frames(&self, report: &mut VerifyReport) {
        let (ds, id) = (self.ds, self.id());
        let rows = u64::from(self.record.length) + 1;
        for c in &ds.manifest().cameras {
            let index_name = manifest::frame_index_file(&c.spec.name);
            if self.hashed_ok.contains(&index_name)
                && let Err(e) = ds.frame_index(id, &c.spec.name)
            {
                report.problem(self.table_path(&index_name), e.to_string());
            }
            let video_name = manifest::video_file(&c.spec.name, c.profile.file_extension());
            if self.hashed_ok.contains(&video_name) {
                let path = self.ep_dir.join(&video_name);
                match video::count_frames(&path) {
                    Ok(n) if n == rows => {}
                    Ok(n) => {
                        report.problem(path, format!("video holds {n} frames for {rows} steps"))
                    }
                    Err(e) => report.problem(path, e.to_string()),
                }
            }
            if self.record.frames.get(&c.spec.name).map(|&n| u64::from(n)) != Some(rows) {
                report.problem(
                    self.commit_path(),
                    format!(
                        "frame count of camera {} does not match the step count",
                        c.spec.name
                    ),
                );
            }
        }
    }
}
