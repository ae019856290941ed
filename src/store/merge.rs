//! `merge`: joins datasets and shards of the same spec into one new dataset. Episode ids are
//! kept as they are (shards own disjoint ids by construction), so nothing is renumbered; ids
//! that collide, specs that differ, and inputs that fail verification are refused before the
//! output is created.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::error::{Result, StoreError};
use super::manifest::{RewardVersion, Shard};
use super::reader::Dataset;
use super::verify::verify;
use super::writer::{DatasetConfig, DatasetWriter};

/// What a merge did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct MergeSummary {
    pub inputs: usize,
    pub episodes: usize,
    pub steps: u64,
}

/// Merges `inputs` into a new dataset at `out`.
pub fn merge(inputs: &[PathBuf], out: &Path) -> Result<MergeSummary> {
    if inputs.is_empty() {
        return Err(StoreError::Config(
            "merge needs at least one input dataset".into(),
        ));
    }
    let mut datasets = Vec::with_capacity(inputs.len());
    for dir in inputs {
        let report = verify(dir)?;
        if let Some(p) = report.problems.first() {
            return Err(StoreError::Config(format!(
                "input {} fails verification ({} problems, first: {}: {}); hint: run hbl store verify on it",
                dir.display(),
                report.problems.len(),
                p.path.display(),
                p.message
            )));
        }
        datasets.push(Dataset::open(dir)?);
    }
    let first = datasets[0].manifest().clone();
    let mut owner: BTreeMap<u64, &Path> = BTreeMap::new();
    let mut rewards: BTreeMap<String, RewardVersion> = BTreeMap::new();
    for (ds, dir) in datasets.iter().zip(inputs) {
        let m = ds.manifest();
        let differs = |what: &str| {
            StoreError::Config(format!(
                "{} has a different {what} than {}; only datasets of the same spec merge",
                dir.display(),
                inputs[0].display()
            ))
        };
        if m.env != first.env {
            return Err(differs("environment spec"));
        }
        if m.cameras != first.cameras {
            return Err(differs("camera set or codec"));
        }
        if m.fps != first.fps {
            return Err(differs("frame rate"));
        }
        if m.live_reward != first.live_reward {
            return Err(differs("live reward version"));
        }
        for v in &m.reward_versions {
            if let Some(existing) = rewards.get(&v.name) {
                if existing.params_sha256 != v.params_sha256 {
                    return Err(StoreError::Config(format!(
                        "reward version {:?} of {} was made with other parameters than in another input",
                        v.name,
                        dir.display()
                    )));
                }
            } else {
                rewards.insert(v.name.clone(), v.clone());
            }
        }
        for e in ds.episodes() {
            if let Some(other) = owner.insert(e.episode_id, dir) {
                return Err(StoreError::DuplicateEpisode {
                    episode: e.episode_id,
                    first: other.to_path_buf(),
                    second: dir.clone(),
                });
            }
        }
    }
    let live = rewards.get(&first.live_reward).cloned().ok_or_else(|| {
        StoreError::Config(format!(
            "live reward {} is not registered",
            first.live_reward
        ))
    })?;
    let writer = DatasetWriter::create(
        out,
        DatasetConfig {
            env: first.env.clone(),
            cameras: first.cameras.clone(),
            fps: first.fps,
            shard: Shard::default(),
            live_reward: live,
        },
    )?;
    let mut summary = MergeSummary {
        inputs: inputs.len(),
        ..MergeSummary::default()
    };
    let result = (|| {
        let episodes: Vec<(&Dataset, u64)> = datasets
            .iter()
            .flat_map(|ds| ds.episodes().iter().map(move |e| (ds, e.episode_id)))
            .collect();
        import_all(&writer, &episodes)?;
        for ds in &datasets {
            for e in ds.episodes() {
                summary.episodes += 1;
                summary.steps += u64::from(e.length);
            }
            writer.add_provenance(&ds.manifest().provenance)?;
        }
        for v in rewards.into_values() {
            writer.register_reward_version(v)?;
        }
        Ok(())
    })();
    if let Err(e) = result {
        // The output is new and incomplete: leave nothing half-merged behind.
        drop(writer);
        let _ = std::fs::remove_dir_all(out);
        return Err(e);
    }
    drop(writer);
    super::card::write_card(out)?;
    Ok(summary)
}

/// Episodes imported at once. A merge's time is mostly the fsyncs of each episode's commit
/// (its files, its staging directory, the rename): they wait on the disk, not on a core, so
/// more of them than cores overlap (docs/fan-out.md has the figures).
const IMPORT_THREADS: usize = 8;

/// Imports every `(dataset, id)` into `writer`, `IMPORT_THREADS` at a time. Each episode
/// commits on its own (staging, fsync, rename), so the result is the same whatever the order;
/// the first error stops the rest.
fn import_all(writer: &DatasetWriter, episodes: &[(&Dataset, u64)]) -> Result<()> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(IMPORT_THREADS)
        .build()
        .map_err(|e| StoreError::Config(format!("cannot start the merge's threads: {e}")))?;
    pool.install(|| {
        episodes
            .par_iter()
            .try_for_each(|&(ds, id)| writer.import_from(ds, id))
    })
}
