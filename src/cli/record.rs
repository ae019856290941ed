//! `hbl record`: runs simulators with a policy and commits every episode to a dataset. The
//! library's refusals get hints here in this verb's flags (`--append`, `--out`, `--shard` …).

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::Context;

use super::remote::{Location, RemoteArgs};
use super::{Outcome, hint, progress};
use crate::record::{self, CameraChoice, RecordError, RecordPlan};
use crate::remote::Remote;
use crate::store::StoreError;
use crate::store::video::VideoCodec;

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Environment: needle:two-gates, needle:random, needle:file=PATH (see `hbl env list`).
    #[arg(long)]
    env: String,
    /// Behaviour policy: noisy-expert (the expert under OU noise at the task's sigma, so that
    /// episodes succeed and explore around success), random, straight, expert,
    /// ou[:BASE][:theta=T,sigma=S], constant=K; or a trained run: checkpoint:RUN (greedy),
    /// ou:checkpoint:RUN (OU noise), epsilon=E:checkpoint:RUN (a random action with
    /// probability E; DQN is evaluated at 0.05).
    #[arg(long, default_value = "noisy-expert")]
    policy: String,
    /// Number of episodes to record (with --shard: of the whole run, this shard takes its part).
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    /// Output dataset directory, or s3://bucket/prefix (recorded into its mirror in the cache
    /// directory, then uploaded episode by episode).
    #[arg(long)]
    out: PathBuf,
    /// Environments run in parallel.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Run seed: episode `id` is reset with a seed derived from (seed, id).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera streams to store: any of mono, stereo, depth (comma-separated), or none.
    #[arg(long, default_value = "mono")]
    cameras: String,
    /// Camera side in pixels (square).
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// Video codec of RGB cameras: h264 (default), av1 or ffv1 (lossless).
    #[arg(long, default_value = "h264")]
    codec: VideoCodec,
    /// Record shard K of N (0-based): ids ≡ K mod N, to be joined by `hbl store merge`.
    #[arg(long)]
    shard: Option<String>,
    /// Surgery: the translation step in mm; the dataset's action range records it (the
    /// executed translations are millimetres), so an append needs the same step.
    #[arg(long, default_value_t = 1.0)]
    step_mm: f64,
    /// Injected wall-clock latency per live step in ms (emulates a slow simulator).
    #[arg(long, default_value_t = 0)]
    sim_latency_ms: u64,
    /// Injected wall-clock latency per reset in ms.
    #[arg(long, default_value_t = 0)]
    reset_latency_ms: u64,
    /// Add to an existing dataset (its spec and cameras must match).
    #[arg(long)]
    append: bool,
    #[command(flatten)]
    remote: RemoteArgs,
}

pub(crate) fn run(args: Args) -> anyhow::Result<Outcome> {
    let (out, upload) = match Location::parse(&args.out)? {
        Location::Local(dir) => (dir, None),
        Location::Remote(url) => {
            let remote = args.remote.connect(&url)?;
            (
                stage_remote(&args.remote, &remote, args.append)?,
                Some(remote),
            )
        }
    };
    let plan = RecordPlan {
        env: args.env,
        size_px: args.size,
        step_size_mm: args.step_mm,
        sim_latency_ms: args.sim_latency_ms,
        reset_latency_ms: args.reset_latency_ms,
        policy: args.policy,
        episodes: args.episodes,
        workers: args.workers,
        seed: args.seed,
        cameras: CameraChoice::parse(&args.cameras).context("--cameras")?,
        codec: args.codec,
        shard: match &args.shard {
            Some(s) => record::parse_shard(s).context("--shard")?,
            None => Default::default(),
        },
        append: args.append,
        out,
    };
    let stop: &'static AtomicBool = super::stop_flag()?;
    let expected = (plan.episodes / u64::from(plan.shard.count)).max(1);
    let bar = progress::bar(expected, "episodes");
    let summary = record::record(&plan, stop, &|episodes, steps| {
        bar.set_position(episodes);
        let elapsed = bar.elapsed().as_secs_f64().max(1e-9);
        bar.set_message(format!(
            "{steps} steps, {:.0} steps/s",
            steps as f64 / elapsed
        ));
    })
    .map_err(with_hint)
    .with_context(|| format!("cannot record into {}", plan.out.display()))?;
    bar.finish_and_clear();
    let rate = summary.steps as f64 / summary.elapsed_s.max(1e-9);
    println!(
        "recorded {} episodes, {} steps ({:.0} steps/s), success {:.1}%, mean return {:.4}, {} bytes ({:.1} bytes/step) into {}",
        summary.episodes,
        summary.steps,
        rate,
        if summary.episodes == 0 {
            0.0
        } else {
            100.0 * summary.successes as f64 / summary.episodes as f64
        },
        summary.mean_return,
        summary.bytes_written,
        if summary.steps == 0 {
            0.0
        } else {
            summary.bytes_written as f64 / summary.steps as f64
        },
        plan.out.display()
    );
    if let Some(remote) = upload {
        // Even after an interrupt: what was committed is kept, here as locally.
        let s = super::remote::push(&plan.out, &remote)?;
        println!(
            "uploaded {} episodes ({} files, {} bytes) to {}",
            s.episodes_uploaded,
            s.files_uploaded,
            s.bytes_uploaded,
            remote.url()
        );
    }
    if summary.interrupted {
        tracing::warn!(
            "interrupted: the {} committed episodes are kept, episodes in flight were discarded",
            summary.episodes
        );
        return Ok(Outcome::Interrupted);
    }
    Ok(Outcome::Ok)
}

/// The local directory a recording into `remote` is made in: its mirror, brought up to date
/// for `--append`, else emptied (the remote must hold no dataset yet).
fn stage_remote(args: &RemoteArgs, remote: &Remote, append: bool) -> anyhow::Result<PathBuf> {
    let url = remote.url();
    let mirror = args.mirror(url)?;
    if append {
        super::remote::pull(remote, &mirror)
            .context("hint: --append adds to an existing dataset")?;
        return Ok(mirror);
    }
    args.stage_new(remote, "pass --append to add to it, or choose a new prefix")
}

/// A refusal of `record::record` with what to pass instead.
fn with_hint(e: RecordError) -> anyhow::Error {
    let size;
    let h = match &e {
        RecordError::NoEpisodes => Some("pass --episodes 1 or more"),
        RecordError::TooManyEpisodes { .. } => Some("pass a smaller --episodes"),
        RecordError::NoWorkers => Some("pass --workers 1 or more"),
        RecordError::CameraMissing { .. } => {
            Some("choose --cameras among the cameras it renders, or none")
        }
        RecordError::AppendMismatch { .. } => Some("record into a new --out"),
        RecordError::PolicySize { policy_px, .. } => {
            size = format!("pass --size {policy_px}, or --cameras none");
            Some(size.as_str())
        }
        RecordError::NotADataset { .. } => Some("choose a new or empty --out"),
        RecordError::Store(StoreError::AlreadyExists { .. }) => {
            Some("pass --append to add to it, or choose a new --out")
        }
        RecordError::Store(StoreError::Locked { .. }) => {
            Some("record into a separate shard (--shard K/N) and merge later")
        }
        _ => None,
    };
    hint::with_hint(e, h)
}
