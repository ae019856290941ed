//! The command line: clap definitions, one file per verb, logging set-up and exit codes.
//!
//! This is the only module that prints. Each verb turns its arguments into a validated plan
//! and makes one library call; errors travel up as `anyhow::Error` and are printed once, as
//! `error: …` on stderr. Exit codes: 0 ok, 1 a check found problems, 2 bad usage or I/O
//! failure, 130 interrupted.

mod demo;
mod env;
mod export;
mod hint;
mod import;
mod plot;
mod progress;
mod record;
mod remote;
mod replay_train;
mod reshape;
mod store;
mod train;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Lean reinforcement learning for surgical robotics, centred on an episode store.
#[derive(Debug, Parser)]
#[command(name = "hbl", version, about, propagate_version = true)]
struct Cli {
    /// Print less: only warnings and errors.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
    /// Print more (repeat for more detail: -v info+debug, -vv trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job: curriculum Hybrid Batch Learning on Needle Master, end to end.
    Demo(demo::Args),
    /// Run a simulator with a policy and store every episode.
    Record(record::Args),
    /// Hybrid Batch Learning: train on playback of a dataset mixed with live environments.
    ReplayTrain(replay_train::Args),
    /// Recompute rewards from stored simulator state as a new reward version.
    Reshape(reshape::Args),
    /// Inspect and run the built-in environments.
    #[command(subcommand)]
    Env(env::Command),
    /// Export a dataset as LeRobot v3.0 or MCAP.
    Export(export::Args),
    /// Import a LeRobot v3.0 dataset as a new hbl dataset.
    Import(import::Args),
    /// Inspect, verify, summarise, merge, pack and unpack datasets.
    #[command(subcommand)]
    Store(store::Command),
    /// Train the paper's DDQN on live environments (state, image or mixed observations).
    Train(train::Args),
    /// Draw learning curves of one or several training runs into a PNG.
    Plot(plot::Args),
}

/// What a verb reports besides success: a check that found problems exits 1.
pub(crate) enum Outcome {
    Ok,
    ProblemsFound,
    /// Stopped by SIGINT/SIGTERM after keeping what was finished.
    Interrupted,
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            // clap prints help/version to stdout (exit 0) and usage errors to stderr (exit 2).
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    QUIET.store(cli.quiet, std::sync::atomic::Ordering::Relaxed);
    init_logging(cli.quiet, cli.verbose);
    let result = match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Env(cmd) => env::run(cmd),
        Command::Record(args) => record::run(args),
        Command::Reshape(args) => reshape::run(args),
        Command::ReplayTrain(args) => replay_train::run(args),
        Command::Store(cmd) => store::run(cmd),
        Command::Train(args) => train::run(args),
        Command::Plot(args) => plot::run(args),
        Command::Export(args) => export::run(args),
        Command::Import(args) => import::run(args),
    };
    match result {
        Ok(Outcome::Ok) => ExitCode::SUCCESS,
        Ok(Outcome::ProblemsFound) => ExitCode::from(1),
        Ok(Outcome::Interrupted) => ExitCode::from(130),
        Err(e) => {
            let mut text = format_chain(&e);
            // Any verb can meet an untrusted server: say what to do where no hint did.
            if !text.contains(remote::CERTIFICATE_HINT)
                && e.chain().any(remote::certificate_refused)
            {
                text = format!("{}: {text}", remote::CERTIFICATE_HINT);
            }
            eprintln!("error: {text}");
            ExitCode::from(2)
        }
    }
}

/// `outer: inner: innermost`, each cause once.
fn format_chain(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for cause in e.chain() {
        let s = cause.to_string();
        if !parts.last().is_some_and(|p| p.contains(&s)) {
            parts.push(s);
        }
    }
    parts.join(": ")
}

fn init_logging(quiet: bool, verbose: u8) {
    let default = match (quiet, verbose) {
        (true, _) => "warn",
        (false, 0) => "info",
        (false, 1) => "debug",
        (false, _) => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_env("HBL_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(stderr_is_tty())
        .with_target(false)
        .without_time()
        .try_init();
}

/// Whether stderr is a terminal, so progress bars make sense.
pub(crate) fn stderr_is_tty() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal()
}

static QUIET: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether `-q` was given.
pub(crate) fn quiet() -> bool {
    QUIET.load(std::sync::atomic::Ordering::Relaxed)
}

/// `--config` of `hbl train` and `hbl replay-train`: inline JSON when the argument, trimmed,
/// starts with `{`, else the path of a JSON file; any subset of `config.json`'s fields over
/// the defaults, which for image and mixed modes are the environment's
/// (`DdqnConfig::image_defaults_for`). Without the flag, the defaults.
pub(crate) fn ddqn_config(
    arg: Option<&str>,
    pretrain_steps: Option<u64>,
    env: Option<&str>,
    mode: crate::env::ObsMode,
) -> anyhow::Result<crate::rl::DdqnConfig> {
    use anyhow::Context;
    let base = match env {
        Some(env) if mode.has_image() => crate::rl::DdqnConfig::image_defaults_for(env),
        _ => crate::rl::DdqnConfig::default(),
    };
    let mut config = match arg {
        None => base,
        Some(arg) if arg.trim_start().starts_with('{') => base
            .with_json(arg)
            .context("--config: the inline JSON (it starts with `{`) is not a valid config")?,
        // `with_file`'s error names the file already.
        Some(arg) => base
            .with_file(std::path::Path::new(arg))
            .context("--config: cannot read the config file")?,
    };
    if let Some(steps) = pretrain_steps {
        config.pretrain_steps = steps;
        config
            .validate()
            .context("--pretrain-steps: the config refuses it")?;
    }
    Ok(config)
}

/// An environment's error with the command line's hint, where one helps: the reshape that
/// computes a missing reward version, the flag that picks another camera stack.
pub(crate) fn env_error(e: crate::env::EnvError) -> anyhow::Error {
    use crate::env::EnvError;
    let hint = match &e {
        EnvError::MissingRewardVersion {
            version, dataset, ..
        } => Some(format!(
            "compute it with hbl reshape --reward {version} {}",
            dataset.display()
        )),
        EnvError::MissingCamera { input, .. } => Some(format!(
            "--cameras {input} needs that camera: record the data with hbl record --cameras {input}, or pass another --cameras"
        )),
        _ => None,
    };
    hint::with_hint(e, hint.as_deref())
}

/// `--json`: prints `summary` as pretty JSON and returns true, the verb then printing nothing
/// else; false without the flag.
pub(crate) fn print_json<T: serde::Serialize>(json: bool, summary: &T) -> anyhow::Result<bool> {
    if json {
        println!("{}", serde_json::to_string_pretty(summary)?);
    }
    Ok(json)
}

/// `--device`: puts this process's learner on the device (`rl::backend::select`); a refusal
/// says what would make it work.
pub(crate) fn select_device(device: crate::rl::backend::DeviceChoice) -> anyhow::Result<()> {
    use crate::rl::backend;
    backend::select(device).map_err(|e| {
        let hint = if backend::has_cuda() {
            "--device cpu (the default) trains on this machine's CPU"
        } else {
            "build hbl with `cargo build --release --locked --features cuda --target-dir \
             target/cuda` against a CUDA build of PyTorch 2.9.0 (README, \"Training on a \
             GPU\"), or leave --device at cpu"
        };
        hint::with_hint(e, Some(hint)).context(format!("--device {device}"))
    })
}

/// What the start-of-run line adds about the device: nothing on the CPU, `, learner on
/// cuda:N` on a GPU.
pub(crate) fn device_note() -> String {
    match crate::rl::backend::selected() {
        crate::rl::backend::DeviceChoice::Cpu => String::new(),
        gpu => format!(", learner on {gpu}"),
    }
}

/// `--teacher checkpoint:RUN`: the run directory.
pub(crate) fn teacher_arg(text: &str) -> Result<std::path::PathBuf, String> {
    checkpoint_arg(text, "a state-mode run directory")
}

/// `--encoder checkpoint:RUN`: the run directory.
pub(crate) fn encoder_arg(text: &str) -> Result<std::path::PathBuf, String> {
    checkpoint_arg(text, "an image or mixed run directory")
}

/// `checkpoint:RUN`: the run directory; `what` says which kind of run the error asks for.
fn checkpoint_arg(text: &str, what: &str) -> Result<std::path::PathBuf, String> {
    match text.strip_prefix("checkpoint:") {
        Some(dir) if !dir.is_empty() => Ok(std::path::PathBuf::from(dir)),
        _ => Err(format!("expected checkpoint:RUN ({what}), got `{text}`")),
    }
}

/// A flag that becomes true on SIGINT or SIGTERM (installed once per process), so long
/// commands stop cleanly: finished work kept, work in flight discarded, exit code 130.
pub(crate) fn stop_flag() -> anyhow::Result<&'static std::sync::atomic::AtomicBool> {
    static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    static INSTALLED: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    let installed = INSTALLED.get_or_init(|| {
        ctrlc::set_handler(|| {
            STOP.store(true, std::sync::atomic::Ordering::Relaxed);
        })
        .map_err(|e| e.to_string())
    });
    match installed {
        Ok(()) => Ok(&STOP),
        Err(e) => Err(anyhow::anyhow!(
            "cannot install the SIGINT/SIGTERM handler: {e}"
        )),
    }
}
