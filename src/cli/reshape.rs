//! `hbl reshape`: recomputes rewards from stored simulator state as a new reward version. The
//! library's refusals of a version name get hints here in this verb's flags (`--force`,
//! `--name`). An `s3://` dataset is reshaped in its mirror, under the mirror's lock, and the
//! new reward tables, commit records and manifest pushed (`remote::update_in_place`).

use std::path::PathBuf;

use anyhow::Context;

use super::{Outcome, hint, progress};
use crate::env::EnvError;
use crate::record::RecordError;
use crate::record::reshape::{self, ReshapePlan};
use crate::store::StoreError;

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Reward version of the dataset's task: v1 (the live/paper reward), v2 (potential-based shaping).
    #[arg(long)]
    reward: String,
    /// The dataset directory, or s3://bucket/prefix (reshaped in its mirror, then pushed).
    dir: PathBuf,
    /// TOML file of named parameters overriding the reward's constants.
    #[arg(long)]
    params: Option<PathBuf>,
    /// Name to store the version under (default: the version, or VERSION-HASH with --params).
    #[arg(long)]
    name: Option<String>,
    /// Replace an existing version of the same name made with other parameters.
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    remote: super::remote::RemoteArgs,
}

pub(crate) fn run(args: Args) -> anyhow::Result<Outcome> {
    let params = match &args.params {
        None => None,
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read --params {}", path.display()))?;
            let table: toml::Table = toml::from_str(&text)
                .with_context(|| format!("--params {} is not valid TOML", path.display()))?;
            Some(
                serde_json::to_value(table)
                    .with_context(|| format!("--params {}", path.display()))?,
            )
        }
    };
    let location = super::remote::Location::parse(&args.dir)?;
    let plan = ReshapePlan {
        dir: args.dir,
        version: args.reward,
        params,
        name: args.name,
        force: args.force,
    };
    let bar = progress::bar(0, "episodes");
    let on_episode = |episodes, _steps| bar.set_position(episodes);
    let (summary, pushed) = match location {
        super::remote::Location::Local(dir) => (
            reshape::reshape(
                &ReshapePlan {
                    dir,
                    ..plan.clone()
                },
                &on_episode,
            )
            .map_err(with_hint)
            .with_context(|| format!("cannot reshape {}", plan.dir.display()))?,
            None,
        ),
        super::remote::Location::Remote(url) => {
            if plan.force {
                anyhow::bail!(
                    "--force would overwrite reward tables that {url}'s commit records name, and hbl never overwrites an object a commit record names (readers may hold that record); hint: choose another --name"
                );
            }
            let remote = args.remote.connect(&url)?;
            let mirror = args.remote.mirror(&url)?;
            let (summary, pushed) = crate::remote::update_in_place(
                &remote,
                &mirror,
                |writer| reshape::reshape_with(writer, &plan, &on_episode).map_err(with_hint),
                &|| {},
            )
            .with_context(|| format!("cannot reshape {url}"))?;
            (summary, Some(pushed))
        }
    };
    bar.finish_and_clear();
    println!(
        "reward {} ({} {}, params sha256 {}): {} episodes, {} steps in {:.3} s ({:.0} steps/s), {} written, {} unchanged, mean return {:.4}",
        summary.name,
        summary.function,
        summary.params,
        &summary.params_sha256[..12],
        summary.episodes,
        summary.steps,
        summary.elapsed_s,
        summary.steps as f64 / summary.elapsed_s.max(1e-9),
        summary.written,
        summary.unchanged,
        summary.mean_return
    );
    if let Some(p) = pushed {
        println!(
            "uploaded {} episodes' new files ({} files, {} bytes) to {}; {} unchanged there",
            p.episodes_updated, p.files_uploaded, p.bytes_uploaded, p.url, p.episodes_present
        );
    }
    Ok(Outcome::Ok)
}

/// A refusal of `reshape::reshape` with what to pass instead.
fn with_hint(e: RecordError) -> anyhow::Error {
    let h = match &e {
        RecordError::RewardName { .. } | RecordError::LiveRewardFixed { .. } => {
            Some("choose another --name")
        }
        RecordError::RewardParamsDiffer { .. } => {
            Some("pass --force to replace it, or --name to keep both")
        }
        RecordError::Store(StoreError::RewardsDiffer { .. }) => {
            Some("pass --force to replace them, or --name to store them under another name")
        }
        RecordError::Env(EnvError::UnknownEnv { name, .. }) if name.starts_with("gym:") => Some(
            "a gym: dataset (recorded from Python: hbl.RecordEpisodes, hbl.DatasetWriter) has no registered reward function to recompute its rewards from; write your own in Python and store it with hbl.Dataset(DIR).reshape(NAME, fn)",
        ),
        _ => None,
    };
    hint::with_hint(e, h)
}
