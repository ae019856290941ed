//! `verify`: re-hashes every file of a dataset, checks every table against its schema and
//! the commit record, and checks frame counts against step counts — naming every damaged
//! file instead of stopping at the first. It changes nothing.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::error::Result;
use super::manifest::{self, COMMIT_FILE, CommitRecord};
use super::reader::Dataset;
use super::video;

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
    for record in ds.episodes() {
        report.episodes_checked += 1;
        let before = report.problems.len();
        verify_episode(&ds, record, &mut report);
        if report.problems.len() == before {
            report.episodes_ok += 1;
        }
    }
    Ok(report)
}

fn verify_episode(ds: &Dataset, record: &CommitRecord, report: &mut VerifyReport) {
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
            if name.starts_with("reward-") && name.ends_with(".parquet") {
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
    for name in &required {
        if record.file(name).is_none() {
            problem(
                ep_dir.join(name),
                "required file is not listed in the commit record".into(),
            );
        }
    }
    // 3. Tables decode, match the schema and agree with the commit record.
    if hashed_ok.contains(manifest::steps_file()) {
        if let Err(e) = ds.read_step_columns(id) {
            problem(ep_dir.join(manifest::steps_file()), e.to_string());
        }
    }
    for version in record.returns.keys() {
        let name = manifest::reward_file(version);
        if hashed_ok.contains(&name) {
            match ds.read_rewards(id, version) {
                Ok(r) => {
                    let sum: f64 = r.iter().sum();
                    if sum.to_bits() != record.returns[version].to_bits() {
                        problem(
                            ep_dir.join(&name),
                            format!(
                                "rewards sum to {sum}, the commit record says {}",
                                record.returns[version]
                            ),
                        );
                    }
                }
                Err(e) => problem(ep_dir.join(&name), e.to_string()),
            }
        }
    }
    // 4. Frame counts: index rows, container packets and steps all agree.
    for c in &manifest.cameras {
        let index_name = manifest::frame_index_file(&c.spec.name);
        if hashed_ok.contains(&index_name) {
            if let Err(e) = ds.frame_index(id, &c.spec.name) {
                problem(ep_dir.join(&index_name), e.to_string());
            }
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
