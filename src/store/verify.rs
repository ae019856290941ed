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
use serde::Serialize;

use super::error::Result;
use super::manifest::{self, COMMIT_FILE, CommitRecord, SHARD_FILE, ShardManifest};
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
    pub problems: Vec<Problem>,
}

impl VerifyReport {
    pub fn is_ok(&self) -> bool {
        self.problems.is_empty()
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
    if let Ok(entries) = fs::read_dir(&staging) {
        report.leftovers += entries.count();
    }
    let shards = verify_shards(&ds, &mut report);
    for record in ds.episodes() {
        report.episodes_checked += 1;
        let before = report.problems.len();
        verify_episode(&ds, record, &shards, &mut report);
        if report.problems.len() == before {
            report.episodes_ok += 1;
        }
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
        let mut problem =
            |path: PathBuf, message: String| report.problems.push(Problem { path, message });
        if manifest::parse_shard_dir_name(&name).is_none() || !path.is_dir() {
            problem(path, "not a shard directory (expected shard-NNNNNN)".into());
            continue;
        }
        let shard = match manifest::read_shard_manifest(&path) {
            Ok(s) => s,
            Err(e) => {
                problem(path.join(SHARD_FILE), e.to_string());
                continue;
            }
        };
        if shard.name != name {
            problem(
                path.join(SHARD_FILE),
                format!("shard.json names shard {}", shard.name),
            );
        }
        let mut offset = 0u64;
        for (i, m) in shard.episodes.iter().enumerate() {
            if m.row_offset != offset || m.rows == 0 {
                problem(
                    path.join(SHARD_FILE),
                    format!(
                        "member {i} (episode {}) has rows {}+{}, expected to start at {offset}",
                        m.episode_id, m.row_offset, m.rows
                    ),
                );
            }
            offset = m.row_offset + m.rows;
            if i > 0 && shard.episodes[i - 1].episode_id >= m.episode_id {
                problem(
                    path.join(SHARD_FILE),
                    format!("members are not in id order at episode {}", m.episode_id),
                );
            }
        }
        let members: u32 = shard.row_groups.iter().sum();
        if members as usize != shard.episodes.len() || shard.row_groups.contains(&0) {
            problem(
                path.join(SHARD_FILE),
                format!(
                    "row groups hold {members} members, the shard lists {}",
                    shard.episodes.len()
                ),
            );
        }
        for (version, r) in &shard.rewards {
            if shard.file(&r.file).is_none() {
                problem(
                    path.join(SHARD_FILE),
                    format!(
                        "reward version {version} names {}, which is not listed",
                        r.file
                    ),
                );
            }
            if r.returns.len() != shard.episodes.len() || r.stats.len() != shard.episodes.len() {
                problem(
                    path.join(SHARD_FILE),
                    format!(
                        "reward version {version} lists {} returns and {} statistics for {} members",
                        r.returns.len(),
                        r.stats.len(),
                        shard.episodes.len()
                    ),
                );
            }
        }
        for entry in &shard.files {
            let file = path.join(&entry.name);
            let checked = fs::read(&file)
                .map_err(|e| super::StoreError::io("reading a shard table", &file, e))
                .and_then(|b| {
                    let b = Bytes::from(b);
                    shard::check_table(&file, entry, &b, &shard)
                });
            match checked {
                Ok(()) => {
                    report.files_checked += 1;
                    report.bytes_checked += entry.size_bytes;
                }
                Err(e) => problem(file, e.to_string()),
            }
        }
        if let Ok(files) = fs::read_dir(&path) {
            for f in files.flatten() {
                let n = f.file_name().to_string_lossy().into_owned();
                if n == SHARD_FILE || n.starts_with('.') || shard.file(&n).is_some() {
                    continue;
                }
                if n.starts_with("reward-") && n.ends_with(".parquet") {
                    report.leftovers += 1;
                } else {
                    report.problems.push(Problem {
                        path: f.path(),
                        message: "file is not listed in shard.json".into(),
                    });
                }
            }
        }
        if !used.contains(name.as_str()) {
            report.leftovers += 1;
        }
        out.insert(name, shard);
    }
    out
}

fn verify_episode(
    ds: &Dataset,
    record: &CommitRecord,
    shards: &BTreeMap<String, ShardManifest>,
    report: &mut VerifyReport,
) {
    let id = record.episode_id;
    let ep_dir = ds.episode_dir(id);
    let mut problem =
        |path: PathBuf, message: String| report.problems.push(Problem { path, message });
    let manifest = ds.manifest();
    // 1. Every listed file is there with its size and hash; nothing else is there.
    let mut hashed_ok = BTreeSet::new();
    let mut files_checked = 0;
    let mut leftovers = 0;
    let mut bytes_checked = 0;
    for entry in &record.files {
        let path = ep_dir.join(&entry.name);
        match manifest::check_file(&path, entry) {
            Ok(()) => {
                hashed_ok.insert(entry.name.clone());
                files_checked += 1;
                bytes_checked += entry.size_bytes;
            }
            Err(e) => problem(path, e.to_string()),
        }
    }
    if let Ok(entries) = fs::read_dir(&ep_dir) {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name == COMMIT_FILE || name.starts_with('.') || record.file(&name).is_some() {
                continue;
            }
            let compacted_leftover = record.compacted.is_some() && manifest::is_table_file(&name);
            if compacted_leftover || (name.starts_with("reward-") && name.ends_with(".parquet")) {
                leftovers += 1;
            } else {
                problem(
                    entry.path(),
                    "file is not listed in the commit record".into(),
                );
            }
        }
    }
    // 2. The files an episode must have.
    let mut required = vec![
        manifest::steps_file().to_string(),
        manifest::reward_file(&manifest.live_reward),
    ];
    for c in &manifest.cameras {
        required.push(manifest::video_file(
            &c.spec.name,
            c.profile.file_extension(),
        ));
        required.push(manifest::frame_index_file(&c.spec.name));
    }
    // A compacted episode's tables are in its shard, checked whole by `verify_shards`.
    let shard = record.compacted.as_ref().map(|c| (c, shards.get(&c.shard)));
    if let Some((c, s)) = &shard {
        let shard_dir = manifest::shards_dir(ds.dir()).join(&c.shard);
        match s {
            None => problem(
                shard_dir.join(SHARD_FILE),
                format!(
                    "episode {id} is compacted into shard {}, which cannot be read",
                    c.shard
                ),
            ),
            Some(s) => {
                match s.member(id).map(|i| &s.episodes[i]) {
                    Some(m) if m.row_offset == c.row_offset && m.rows == c.rows => {}
                    Some(m) => problem(
                        ep_dir.join(COMMIT_FILE),
                        format!(
                            "rows {}+{} of shard {}, shard.json says {}+{}",
                            c.row_offset, c.rows, c.shard, m.row_offset, m.rows
                        ),
                    ),
                    None => problem(
                        ep_dir.join(COMMIT_FILE),
                        format!("shard {} does not list episode {id}", c.shard),
                    ),
                }
                if c.rows != u64::from(record.length) + 1 {
                    problem(
                        ep_dir.join(COMMIT_FILE),
                        format!("{} shard rows for {} steps", c.rows, record.length),
                    );
                }
                for version in record.returns.keys() {
                    if !s.rewards.contains_key(version) {
                        problem(
                            shard_dir.join(SHARD_FILE),
                            format!(
                                "episode {id} has reward version {version}, its shard does not"
                            ),
                        );
                    }
                }
            }
        }
    }
    for name in &required {
        if record.file(name).is_some() {
            continue;
        }
        match &shard {
            Some((_, None)) if manifest::is_table_file(name) => {}
            Some((c, Some(s))) if manifest::is_table_file(name) => {
                let held = if *name == manifest::reward_file(&manifest.live_reward) {
                    s.rewards.contains_key(&manifest.live_reward)
                        && record.returns.contains_key(&manifest.live_reward)
                } else {
                    s.file(name).is_some()
                };
                if held {
                    hashed_ok.insert(name.clone());
                } else {
                    problem(
                        manifest::shards_dir(ds.dir()).join(&c.shard).join(name),
                        format!("required table of episode {id} is not in its shard"),
                    );
                }
            }
            _ => problem(
                ep_dir.join(name),
                "required file is not listed in the commit record".into(),
            ),
        }
    }
    if let Some((_, Some(s))) = &shard {
        for version in record.returns.keys() {
            if s.rewards.contains_key(version) {
                hashed_ok.insert(manifest::reward_file(version));
            }
        }
    }
    // Where a table is, for naming it in a problem.
    let table_path = |name: &str| -> PathBuf {
        match &shard {
            Some((c, s)) => {
                let dir = manifest::shards_dir(ds.dir()).join(&c.shard);
                let file = name
                    .strip_prefix("reward-")
                    .and_then(|v| v.strip_suffix(".parquet"))
                    .and_then(|v| s.and_then(|s| s.rewards.get(v)))
                    .map(|r| r.file.clone())
                    .unwrap_or_else(|| name.to_string());
                dir.join(file)
            }
            None => ep_dir.join(name),
        }
    };
    // 3. Tables decode, match the schema and agree with the commit record.
    if hashed_ok.contains(manifest::steps_file())
        && let Err(e) = ds.read_step_columns(id)
    {
        problem(table_path(manifest::steps_file()), e.to_string());
    }
    for version in record.returns.keys() {
        let name = manifest::reward_file(version);
        if hashed_ok.contains(&name) {
            match ds.read_rewards(id, version) {
                Ok(r) => {
                    let sum: f64 = r.iter().sum();
                    if sum.to_bits() != record.returns[version].to_bits() {
                        problem(
                            table_path(&name),
                            format!(
                                "rewards sum to {sum}, the commit record says {}",
                                record.returns[version]
                            ),
                        );
                    }
                }
                Err(e) => problem(table_path(&name), e.to_string()),
            }
        }
    }
    // 4. Frame counts: index rows, container packets and steps all agree.
    for c in &manifest.cameras {
        let index_name = manifest::frame_index_file(&c.spec.name);
        if hashed_ok.contains(&index_name)
            && let Err(e) = ds.frame_index(id, &c.spec.name)
        {
            problem(table_path(&index_name), e.to_string());
        }
        let video_name = manifest::video_file(&c.spec.name, c.profile.file_extension());
        if hashed_ok.contains(&video_name) {
            let path = ep_dir.join(&video_name);
            match video::count_frames(&path) {
                Ok(n) if n == u64::from(record.length) + 1 => {}
                Ok(n) => problem(
                    path,
                    format!("video holds {n} frames for {} steps", record.length + 1),
                ),
                Err(e) => problem(path, e.to_string()),
            }
        }
        if record.frames.get(&c.spec.name).copied() != Some(record.length + 1) {
            problem(
                ep_dir.join(COMMIT_FILE),
                format!(
                    "frame count of camera {} does not match the step count",
                    c.spec.name
                ),
            );
        }
    }
    report.files_checked += files_checked;
    report.leftovers += leftovers;
    report.bytes_checked += bytes_checked;
}
