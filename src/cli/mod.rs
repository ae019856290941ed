//! The command line: clap definitions, one file per verb, logging set-up and exit codes.
//!
//! This is the only module that prints. Each verb turns its arguments into a validated plan
//! and makes one library call; errors travel up as `anyhow::Error` and are printed once, as
//! `error: …` on stderr. Exit codes: 0 ok, 1 a check found problems, 2 bad usage or I/O
//! failure, 130 interrupted.

mod demo;
mod env;
mod store;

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
    /// Write a small dataset with a built-in environment, then verify and summarise it.
    Demo(demo::Args),
    /// Inspect and run the built-in environments.
    #[command(subcommand)]
    Env(env::Command),
    /// Inspect, verify and summarise datasets.
    #[command(subcommand)]
    Store(store::Command),
}

/// What a verb reports besides success: a check that found problems exits 1.
pub(crate) enum Outcome {
    Ok,
    ProblemsFound,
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
    init_logging(cli.quiet, cli.verbose);
    let result = match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Env(cmd) => env::run(cmd),
        Command::Store(cmd) => store::run(cmd),
    };
    match result {
        Ok(Outcome::Ok) => ExitCode::SUCCESS,
        Ok(Outcome::ProblemsFound) => ExitCode::from(1),
        Err(e) => {
            eprintln!("error: {}", format_chain(&e));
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
        .with_target(false)
        .without_time()
        .try_init();
}

/// Whether stderr is a terminal, so progress bars make sense.
pub(crate) fn stderr_is_tty() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal()
}
