//! `reshape`: recomputes rewards from the stored simulator-state records with a reward
//! function from the task's registry, and stores them as a new reward version beside the steps.
//! `store_rewards` stores rewards a caller computed (a user's reward function, from Python, for
//! data of any environment) with the same checks and writes.
//!
//! Step tables are never rewritten. The version's name, function, parameters and their hash
//! are recorded in the manifest; reshaping again with the same function and parameters changes
//! nothing, and a different parameter set under an existing name is refused unless `force`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;

use super::RecordError;
use crate::sim;
use crate::store::{self, Dataset, DatasetWriter, RewardVersion};

/// Episodes reshaped (read, recomputed, written) per batch: bounds memory and amortises the
/// store's per-batch syncs.
const BATCH_EPISODES: usize = 512;

/// What `reshape` needs.
#[derive(Debug, Clone)]
pub struct ReshapePlan {
    pub dir: PathBuf,
    /// Registry version of the task's reward (`v1`, `v2`).
    pub version: String,
    /// Parameters overriding the function's defaults (parsed from a TOML file by the caller).
    pub params: Option<serde_json::Value>,
    /// Name to store the version under; defaults to `version`, or `version-HASH8` with params.
    pub name: Option<String>,
    pub force: bool,
}

/// What a reshape did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReshapeSummary {
    pub name: String,
    pub function: String,
    pub params: serde_json::Value,
    pub params_sha256: String,
    pub episodes: usize,
    pub steps: u64,
    /// Episodes whose reward table was written (0 when everything was already there).
    pub written: usize,
    pub unchanged: usize,
    pub mean_return: f64,
    pub elapsed_s: f64,
}

/// Recomputes the rewards of every episode of `plan.dir`.
pub fn reshape(
    plan: &ReshapePlan,
    progress: super::ProgressFn<'_>,
) -> Result<ReshapeSummary, RecordError> {
    let writer = DatasetWriter::open(&plan.dir)?;
    reshape_with(&writer, plan, progress)
}

/// `reshape` of the dataset whose writer the caller holds (`writer.dir()`; `plan.dir` is not
/// read): a mirror changed under its lock, then pushed (`remote::update_in_place`).
pub fn reshape_with(
    writer: &DatasetWriter,
    plan: &ReshapePlan,
    progress: super::ProgressFn<'_>,
) -> Result<ReshapeSummary, RecordError> {
    let ds = &open_snapshot(writer.dir())?;
    let env_name = ds.manifest().env.name.clone();
    let resolved = sim::resolve_reward(&env_name, &plan.version, plan.params.as_ref())?;
    let name = match (&plan.name, &plan.params) {
        (Some(n), _) => n.clone(),
        (None, None) => plan.version.clone(),
        (None, Some(_)) => {
            let v = RewardVersion::new(&plan.version, &resolved.function, resolved.params.clone());
            format!("{}-{}", plan.version, &v.params_sha256[..8])
        }
    };
    let version = RewardVersion::new(&name, &resolved.function, resolved.params.clone());
    let ids: Vec<u64> = ds.episodes().iter().map(|e| e.episode_id).collect();
    let compute = |id: u64| -> Result<Vec<f64>, RecordError> {
        let cols = ds.read_step_columns(id)?;
        let width = ds.manifest().env.sim_state_len();
        let a = ds.manifest().env.action.dim();
        let t = cols.rows() - 1;
        let mut rewards = Vec::with_capacity(t);
        for k in 0..t {
            let prev = &cols.sim_state[k * width..(k + 1) * width];
            let next = &cols.sim_state[(k + 1) * width..(k + 2) * width];
            let action = &cols.action[k * a..(k + 1) * a];
            let r = (resolved.reward)(prev, next, action).map_err(|e| {
                RecordError::Plan(format!(
                    "episode {id}, step {k}: cannot compute reward {name}: {e}"
                ))
            })?;
            rewards.push(r);
        }
        Ok(rewards)
    };
    write_version(writer, ds, version, &ids, &compute, plan.force, progress)
}

/// Stores rewards computed elsewhere (by a user's reward function, from Python) as reward
/// version `version` of the episodes of `dir` they name, `(episode id, one reward per
/// transition)` each, with `reshape`'s checks and its crash-safe batched writes: the same
/// rewards again change nothing, other rewards or parameters under an existing name are
/// refused unless `force`, and the live version is never changed.
pub fn store_rewards(
    dir: &Path,
    version: RewardVersion,
    items: &[(u64, Vec<f64>)],
    force: bool,
    progress: super::ProgressFn<'_>,
) -> Result<ReshapeSummary, RecordError> {
    let writer = DatasetWriter::open(dir)?;
    store_rewards_with(&writer, version, items, force, progress)
}

/// `store_rewards` into the dataset whose writer the caller holds (an s3:// dataset's mirror,
/// under `remote::update_in_place`).
pub fn store_rewards_with(
    writer: &DatasetWriter,
    version: RewardVersion,
    items: &[(u64, Vec<f64>)],
    force: bool,
    progress: super::ProgressFn<'_>,
) -> Result<ReshapeSummary, RecordError> {
    let dir = writer.dir();
    let ds = open_snapshot(dir)?;
    let mut by_id: BTreeMap<u64, &[f64]> = BTreeMap::new();
    for (id, rewards) in items {
        ds.episode(*id)?;
        if by_id.insert(*id, rewards).is_some() {
            return Err(RecordError::Plan(format!(
                "episode {id} is given twice: {}",
                dir.display()
            )));
        }
    }
    let ids: Vec<u64> = by_id.keys().copied().collect();
    let compute = |id: u64| -> Result<Vec<f64>, RecordError> { Ok(by_id[&id].to_vec()) };
    write_version(writer, &ds, version, &ids, &compute, force, progress)
}

/// A snapshot of the dataset at `dir` with no damaged episode, read once its writer's lock is
/// held (the caller's: a writer that commits episodes after our snapshot would leave them
/// without the version registered).
fn open_snapshot(dir: &Path) -> Result<Dataset, RecordError> {
    let ds = Dataset::open(dir)?;
    if let Some((path, why)) = ds.damaged().first() {
        return Err(RecordError::Plan(format!(
            "{} has damaged episodes ({}: {why}); hint: run hbl store verify",
            dir.display(),
            path.display()
        )));
    }
    Ok(ds)
}

/// Checks `version` against what the dataset holds under its name, then computes and writes
/// the rewards of `ids` in batches that never split a shard, registers the version and notes
/// the command in the provenance.
fn write_version(
    writer: &DatasetWriter,
    ds: &Dataset,
    version: RewardVersion,
    ids: &[u64],
    compute: &(dyn Fn(u64) -> Result<Vec<f64>, RecordError> + Sync),
    force: bool,
    progress: super::ProgressFn<'_>,
) -> Result<ReshapeSummary, RecordError> {
    let started = Instant::now();
    let dir = writer.dir();
    let name = version.name.clone();
    store::manifest::validate_reward_name(&name)
        .map_err(|source| RecordError::RewardName { source })?;
    if let Some(existing) = ds
        .manifest()
        .reward_versions
        .iter()
        .find(|v| v.name == name)
        && existing.params_sha256 != version.params_sha256
        && !force
    {
        return Err(RecordError::RewardParamsDiffer {
            name,
            existing: format!("{} {}", existing.function, existing.params),
            here: format!("{} {}", version.function, version.params),
        });
    }
    if name == ds.manifest().live_reward && existing_differs(ds, &version) {
        return Err(RecordError::LiveRewardFixed { name });
    }
    let mut summary = ReshapeSummary {
        name: name.clone(),
        function: version.function.clone(),
        params: version.params.clone(),
        params_sha256: version.params_sha256.clone(),
        episodes: ids.len(),
        ..ReshapeSummary::default()
    };
    let mut total_return = 0.0;
    let mut done = 0u64;
    for chunk in batches_by_shard(ds, ids, BATCH_EPISODES) {
        let chunk_started = Instant::now();
        let computed: Vec<Result<(u64, Vec<f64>), RecordError>> =
            chunk.par_iter().map(|&id| Ok((id, compute(id)?))).collect();
        let items: Vec<(u64, Vec<f64>)> = computed.into_iter().collect::<Result<_, _>>()?;
        for (_, r) in &items {
            summary.steps += r.len() as u64;
            total_return += r.iter().sum::<f64>();
        }
        let computed_s = chunk_started.elapsed().as_secs_f64();
        let outcome = writer.write_rewards_batch(&version, &items, force)?;
        tracing::debug!(
            episodes = items.len(),
            read_and_compute_s = computed_s,
            write_s = chunk_started.elapsed().as_secs_f64() - computed_s,
            "reshaped a batch"
        );
        summary.written += outcome.written;
        summary.unchanged += outcome.unchanged;
        done += items.len() as u64;
        progress(done, summary.steps);
    }
    let manifest_changed = writer.register_reward_version(version)?;
    if summary.written > 0 || manifest_changed {
        writer.note_provenance()?;
    }
    store::write_card(dir)?;
    summary.mean_return = if ids.is_empty() {
        0.0
    } else {
        total_return / ids.len() as f64
    };
    summary.elapsed_s = started.elapsed().as_secs_f64();
    Ok(summary)
}

/// Splits `ids` into batches of about `size` that never split the members of one compacted
/// shard, so each shard's reward table is written once.
fn batches_by_shard(ds: &Dataset, ids: &[u64], size: usize) -> Vec<Vec<u64>> {
    let shard_of = |id: u64| {
        ds.episode(id)
            .ok()
            .and_then(|e| e.compacted.as_ref().map(|c| c.shard.clone()))
    };
    let mut out: Vec<Vec<u64>> = Vec::new();
    let mut last: Option<String> = None;
    for &id in ids {
        let shard = shard_of(id);
        match out.last_mut() {
            Some(batch) if batch.len() < size || (shard.is_some() && shard == last) => {
                batch.push(id)
            }
            _ => out.push(vec![id]),
        }
        last = shard;
    }
    out
}

/// Whether `version` differs from what the dataset holds under its name.
fn existing_differs(ds: &Dataset, version: &RewardVersion) -> bool {
    ds.manifest()
        .reward_versions
        .iter()
        .find(|v| v.name == version.name)
        .is_some_and(|v| v.params_sha256 != version.params_sha256)
}
