//! `hbl demo`: the README's main job on a built-in default — the paper's curriculum Hybrid
//! Batch Learning on Needle Master, end to end. A state-mode learner trains on two live
//! `needle:two-gates` environments and every one of its training episodes is recorded with
//! its camera frames (`hbl train --record`: no expert involved); every file is verified, and
//! rewards recomputed from stored simulator state are checked against the live ones; then an
//! image network learns from that state-recorded data with α = 0.96 beside two live
//! environments (its encoder pre-trained on the stored frames and states, then fixed), is
//! evaluated greedily on live environments, and a table and its plot are printed; last, the
//! same HBL run on the stored state vectors, for comparison. Its last lines say plainly
//! whether each run reached 90% greedy success and how it ended (the exit code is 0 either
//! way: it is a demo, not a check).

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

use super::{Outcome, replay_train};
use crate::env::{ImageInput, ObsMode};
use crate::hybrid::ReplayTrainSummary;
use crate::record::reshape::{self, ReshapePlan};
use crate::record::{self, RecordPlan};
use crate::rl::{DdqnConfig, MetricsRow};
use crate::store::video::VideoCodec;
use crate::store::{self, Dataset};

/// The task the demo records and learns.
const DEMO_ENV: &str = "needle:two-gates";

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Where to write the dataset (a new directory; default: the first free out/demo-N).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Environment steps of the state learner whose training episodes are recorded (it first
    /// reaches 90% at 40,000–185,000 steps, docs/experiments.md §2.0).
    #[arg(long, default_value_t = 100_000)]
    record_steps: u64,
    /// Training transitions of the image network (playback and live together; its encoder is
    /// pre-trained after the first 60,000).
    #[arg(long, default_value_t = 100_000)]
    train_steps: u64,
    /// Training transitions of the state network on the same data (α = 0.96).
    #[arg(long, default_value_t = 60_000)]
    state_steps: u64,
    /// Live environments of each run.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Run seed. 1 by default: the image learner can only learn from data holding successful
    /// episodes, and the recording state learner of seed 0 has none within 100,000 steps
    /// (its greedy policy first succeeds at 140,000; docs/experiments.md §2.2).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where the three learners train: cpu (the default), or cuda / cuda:N in a binary built
    /// with the `cuda` feature (README, "Training on a GPU").
    #[arg(long, default_value = "cpu")]
    device: crate::rl::backend::DeviceChoice,
}

fn free_dir() -> PathBuf {
    (1..)
        .map(|n| PathBuf::from(format!("out/demo-{n}")))
        .find(|p| !p.exists())
        .unwrap_or_else(|| PathBuf::from("out/demo"))
}

pub(crate) fn run(args: Args) -> anyhow::Result<Outcome> {
    if args.workers == 0 {
        bail!("--workers must be at least 1");
    }
    super::select_device(args.device)?;
    let out = args.out.clone().unwrap_or_else(free_dir);
    let learner = sibling(&out, "learner");
    let (recorded, record_summary) = record_learner(&args, &out, &learner)?;
    println!(
        "1. recorded  {} training episodes of a state learner ({} steps, {:.0}% of them successful, {:.0} s; {}) -> {}",
        recorded.len(),
        record_summary.transitions,
        100.0 * recorded.iter().filter(|e| e.success).count() as f64 / recorded.len().max(1) as f64,
        record_summary.wall_s,
        match record_summary.first_success_90 {
            Some((at, _)) => format!("its greedy policy first at 90% at {} steps", thousands(at)),
            None => "its greedy policy never at 90%".into(),
        },
        out.display()
    );
    if record_summary.interrupted {
        return Ok(Outcome::Interrupted);
    }
    let report = store::verify(&out)?;
    println!(
        "2. verified  {} of {} episodes intact, {} files, {} bytes re-hashed",
        report.episodes_ok, report.episodes_checked, report.files_checked, report.bytes_checked
    );
    if !report.is_ok() {
        for p in &report.problems {
            println!("   damaged: {}: {}", p.path.display(), p.message);
        }
        return Ok(Outcome::ProblemsFound);
    }
    let v1 = reshape::reshape(
        &ReshapePlan {
            dir: out.clone(),
            version: "v1".into(),
            params: None,
            name: None,
            force: false,
        },
        &|_, _| {},
    )
    .context("demo: reshaping v1 failed")?;
    if v1.written != 0 || v1.unchanged != v1.episodes {
        bail!(
            "demo: v1 recomputed from stored state differs from the live rewards in {} episodes",
            v1.written
        );
    }
    println!(
        "3. reshaped  v1 from stored sim state: all {} episodes bit-identical to the live rewards ({:.0} steps/s)",
        v1.episodes,
        v1.steps as f64 / v1.elapsed_s.max(1e-9)
    );
    train_and_report(&out, &args)
}

/// Step 1: a new dataset of 64 px frames (FFV1, lossless, so that playback shows the image
/// learner what live environments render) and a state learner on live environments whose
/// every training episode is committed to it. Returns the recorded episodes.
fn record_learner(
    args: &Args,
    out: &Path,
    learner: &Path,
) -> anyhow::Result<(Vec<store::CommitRecord>, ReplayTrainSummary)> {
    let plan = RecordPlan::for_learner(
        DEMO_ENV,
        (crate::record::CameraChoice::MONO, 64),
        VideoCodec::Ffv1,
        out,
    );
    record::create_dataset(&plan).context("demo: cannot create the dataset")?;
    tracing::info!(
        "recording the training episodes of a state learner on {} into {}",
        plan.env,
        out.display()
    );
    let mut settings = demo_settings(out, learner, ObsMode::State, args.record_steps, args.seed);
    settings.alpha = 0.0;
    settings.env = Some(plan.env.clone());
    settings.playback = 0;
    settings.live = args.workers;
    settings.record = true;
    settings.verb = "demo";
    let summary =
        replay_train::run_settings(&settings).context("demo: the recording learner failed")?;
    let recorded = Dataset::open(out)?.episodes().to_vec();
    Ok((recorded, summary))
}

/// Steps 4 and 5: the image and state runs over the dataset at `out`, their table, and the
/// verdict lines last.
fn train_and_report(out: &Path, args: &Args) -> anyhow::Result<Outcome> {
    let seed = args.seed;
    // 4. Curriculum HBL: an image network learns from the state-recorded data (α = 0.96).
    let run = sibling(out, "run");
    let mut image_settings = demo_settings(out, &run, ObsMode::Image, args.train_steps, seed);
    image_settings.live = args.workers;
    let image = replay_train::run_settings(&image_settings).context("demo: replay-train failed")?;
    // The same HBL run from the stored state vectors: what the image learner would do with
    // perfect features.
    let state_run = sibling(&run, "state");
    let mut state_settings = demo_settings(out, &state_run, ObsMode::State, args.state_steps, seed);
    state_settings.live = args.workers;
    let state =
        replay_train::run_settings(&state_settings).context("demo: replay-train (state) failed")?;
    let plot = run.join("curves.png");
    let rows = |s: &ReplayTrainSummary| -> Vec<MetricsRow> {
        s.evaluations.iter().map(|e| e.row.clone()).collect()
    };
    crate::rl::plot::plot_runs(
        &[
            ("image, alpha 0.96 (curriculum)".into(), rows(&image)),
            ("state, alpha 0.96".into(), rows(&state)),
        ],
        &plot,
        900,
        600,
    )?;
    print_training(args.workers, &image, &state, out)?;
    // The verdicts last, so that a miss is not buried above.
    println!();
    println!("{}", verdict("image run (curriculum, 64 px)", &image, &run));
    println!("{}", verdict("state run (same data)", &state, &state_run));
    println!("plot {}", plot.display());
    Ok(if image.interrupted || state.interrupted {
        Outcome::Interrupted
    } else {
        Outcome::Ok
    })
}

/// Steps 4 and 5 of the demo's output: the image run's evaluations and both runs' totals.
fn print_training(
    workers: usize,
    image: &ReplayTrainSummary,
    state: &ReplayTrainSummary,
    out: &Path,
) -> anyhow::Result<()> {
    let ds = Dataset::open(out)?;
    let recorded = ds.episodes().len();
    let played = if image.playback_pool < recorded as u64 {
        format!(
            "the {} successful of the {recorded} state-recorded episodes",
            image.playback_pool
        )
    } else {
        format!("all {recorded} state-recorded episodes")
    };
    println!("4. trained   image network (64x64) on playback of {played} + {workers} live envs:");
    println!(
        "   {:>12} {:>10} {:>10} {:>14} {:>12}",
        "transitions", "alpha", "updates", "eval success", "wall s"
    );
    for e in &image.evaluations {
        println!(
            "   {:>12} {:>10.3} {:>10} {:>13.0}% {:>12.1}",
            e.row.env_steps,
            e.alpha_window,
            e.row.updates,
            100.0 * e.row.eval_success_rate,
            e.row.wall_s
        );
    }
    println!(
        "   {} transitions ({} playback, {} live), alpha {:.3}, {:.0} s",
        image.transitions,
        image.playback_steps,
        image.live_steps,
        image.alpha_realised,
        image.wall_s,
    );
    println!(
        "5. trained   state network on the same data: {} transitions, alpha {:.3}, {:.0} s",
        state.transitions, state.alpha_realised, state.wall_s
    );
    println!("   dataset {} ({recorded} episodes)", out.display());
    Ok(())
}

/// `out`'s sibling `NAME-suffix` (`out/demo-1` → `out/demo-1-run`).
fn sibling(out: &Path, suffix: &str) -> PathBuf {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "demo".into());
    out.with_file_name(format!("{name}-{suffix}"))
}

/// The demo's replay-train runs: α = 0.96 over the recorded data beside two live
/// environments, the learner's defaults.
fn demo_settings(
    data: &Path,
    run: &Path,
    mode: ObsMode,
    steps: u64,
    seed: u64,
) -> replay_train::Settings {
    // The learner as `hbl train` and `hbl replay-train` run it by default; only the
    // evaluation schedule differs: every twelfth of the run (at most every 5,000
    // transitions), a curve of twelve or more points. And its checkpoints keep the networks
    // but not the replay ring, which only an exact `--resume` needs: the image run's is
    // 1.2 GB of frames, written again at every evaluation.
    let mut config = if mode.has_image() {
        DdqnConfig::image_defaults_for(DEMO_ENV)
    } else {
        DdqnConfig::default()
    };
    config.eval_every = (steps / 12).clamp(100, 5_000);
    config.checkpoint_replay = false;
    replay_train::Settings {
        alpha: 0.96,
        data: Some(data.to_path_buf()),
        env: None,
        mode,
        size: 64,
        cameras: ImageInput::Mono,
        reward: Some("v1".into()),
        live: 2,
        playback: 4,
        steps,
        out: run.to_path_buf(),
        config,
        seed,
        sim_latency_ms: 0,
        eval_workers: 2,
        filter: replay_train::PlaybackFilter::default(),
        record: false,
        mix: replay_train::Mix::Transitions,
        batch_offline_share: None,
        teacher: None,
        encoder: None,
        verb: "replay-train",
        // The device `run` selected for the process (the CPU unless --device says otherwise).
        device: crate::rl::backend::selected(),
    }
}

/// `1234567` → `1,234,567`.
fn thousands(n: u64) -> String {
    let digits = n.to_string();
    let mut out = String::with_capacity(digits.len() + digits.len() / 3);
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(c);
    }
    out
}

/// One plain line saying whether a run reached 90% greedy success.
fn verdict(label: &str, s: &ReplayTrainSummary, run: &Path) -> String {
    let best = s
        .evaluations
        .iter()
        .map(|e| e.row.eval_success_rate)
        .fold(0.0, f64::max);
    let last = s.last.as_ref().map_or("-".into(), |r| {
        format!("{:.0}%", 100.0 * r.eval_success_rate)
    });
    let tail: Vec<f64> = s
        .evaluations
        .iter()
        .rev()
        .take(3)
        .map(|e| e.row.eval_success_rate)
        .collect();
    let last3 = 100.0 * tail.iter().sum::<f64>() / tail.len().max(1) as f64;
    let reached = match s.first_success_90 {
        Some((at, _)) => format!("reached 90% at {} transitions", thousands(at)),
        None => "did NOT reach 90% (see docs/experiments.md §2)".into(),
    };
    format!(
        "{label}: best greedy success {:.0}%, last {last}, mean of the last three {last3:.0}% — {reached}  run {}",
        100.0 * best,
        run.display()
    )
}
