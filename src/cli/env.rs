//! `hbl env`: list, run and render the built-in environments.
//!
//! `list` prints the registry; `run` plays episodes with a policy or an action file and
//! prints every step (JSON lines with `--json`, else a table); `render` writes a PNG of one
//! state or a GIF of an episode. Everything here is glue over `hbl::sim`'s registries: no
//! simulation, reward or rendering logic lives in this file.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Subcommand;
use serde_json::{Map, Value, json};

use super::Outcome;
use crate::env::{Env, ObsMode, Observation, Policy, episode_seed, policy_seed, write_png_rgb8};
use crate::sim::{self, EnvOptions};
use crate::spec::{DType, EnvSpec};

#[derive(Debug, Subcommand)]
pub(crate) enum Command {
    /// List the built-in environments and behaviour policies.
    List,
    /// Run episodes and print every step and a summary per episode.
    Run(RunArgs),
    /// Draw a state as PNG, or an episode as GIF.
    Render(RenderArgs),
}

#[derive(Debug, clap::Args)]
pub(crate) struct RunArgs {
    /// Environment: needle:two-gates, needle:random, needle:file=PATH, surgery:reach or
    /// surgery:suture.
    #[arg(long)]
    env: String,
    /// Run seed; episode k is reset with a seed derived from it (printed in each summary).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// File of discrete action indices, one per line (`#` comments and blank lines skipped),
    /// consumed in order across episodes; the run stops when it runs out.
    #[arg(long, conflicts_with = "policy", required_unless_present = "policy")]
    actions: Option<PathBuf>,
    /// Behaviour policy: random, straight, constant=K, expert, ou[:BASE][:theta=T,sigma=S].
    #[arg(long)]
    policy: Option<String>,
    /// Number of episodes.
    #[arg(long, default_value_t = 1)]
    episodes: u64,
    /// Observation mode: state, image or mixed (images are rendered but not printed).
    #[arg(long, default_value = "state")]
    mode: ObsMode,
    /// Camera side in px for image and mixed mode.
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// Print JSON lines instead of a table.
    #[arg(long)]
    json: bool,
    /// Surgery: the translation step, mm (the action range: executed translations are mm).
    #[arg(long, default_value_t = 1.0)]
    step_mm: f64,
    /// Surgery: wall-clock sleep per step, ms (the paper's simulator: 600).
    #[arg(long, default_value_t = 0)]
    sim_latency_ms: u64,
    /// Surgery: wall-clock sleep per reset, ms (the paper's simulator: 1500).
    #[arg(long, default_value_t = 0)]
    reset_latency_ms: u64,
}

#[derive(Debug, clap::Args)]
pub(crate) struct RenderArgs {
    /// Environment: needle:two-gates, needle:random or needle:file=PATH.
    #[arg(long)]
    env: String,
    /// Output file: .png (the first state, or the last one with --policy) or .gif (an episode).
    #[arg(long)]
    out: PathBuf,
    /// Image side in px.
    #[arg(long, default_value_t = 224)]
    size: u32,
    /// Policy that plays the episode (default for GIF: expert).
    #[arg(long)]
    policy: Option<String>,
    /// Run seed, as for `hbl env run` (episode 0).
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub(crate) fn run(cmd: Command) -> anyhow::Result<Outcome> {
    match cmd {
        Command::List => list(),
        Command::Run(args) => run_episodes(&args),
        Command::Render(args) => render(&args),
    }
}

fn list() -> anyhow::Result<Outcome> {
    let mut out = BufWriter::new(std::io::stdout().lock());
    writeln!(out, "environments:")?;
    for e in sim::ENVIRONMENTS {
        writeln!(out, "  {:<20} {}", e.name, e.summary)?;
    }
    let spec = sim::needle::env_spec("needle:*");
    writeln!(
        out,
        "  (needle: state {} floats, {} actions, at most {} steps, camera rgb, default 224x224)",
        spec.state_dim,
        spec.action.n_actions(),
        spec.max_steps
    )?;
    for task in [sim::surgery::Task::Reach, sim::surgery::Task::Suture] {
        let spec = sim::surgery::env_spec(task, 1.0);
        writeln!(
            out,
            "  ({}: state {} floats, {} actions, at most {} steps, cameras rgb left right depth)",
            spec.name,
            spec.state_dim,
            spec.action.n_actions(),
            spec.max_steps
        )?;
    }
    writeln!(out, "policies:")?;
    for p in sim::POLICIES {
        writeln!(out, "  {:<28} {}", p.name, p.summary)?;
    }
    out.flush()?;
    Ok(Outcome::Ok)
}

fn make_env(name: &str, mode: ObsMode, size: u32) -> anyhow::Result<Box<dyn Env>> {
    let options = EnvOptions {
        mode,
        image_size_px: size,
        ..EnvOptions::default()
    };
    sim::make_env_with(name, &options).with_context(|| format!("--env {name}"))
}

fn make_policy(name: &str, env: &dyn Env) -> anyhow::Result<Box<dyn Policy>> {
    sim::make_policy(name, &env.spec().name, env.spec()).with_context(|| format!("--policy {name}"))
}

/// Reads an action file, checking every index against the action space.
fn read_actions(path: &Path, n_actions: u32) -> anyhow::Result<Vec<u32>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read action file {}", path.display()))?;
    let mut actions = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let entry = line.split('#').next().unwrap_or_default().trim();
        if entry.is_empty() {
            continue;
        }
        let Ok(index) = entry.parse::<u32>() else {
            bail!(
                "{}:{}: {entry:?} is not an action index (a non-negative integer)",
                path.display(),
                i + 1
            );
        };
        if index >= n_actions {
            bail!(
                "{}:{}: action {index} is out of range 0..{n_actions}",
                path.display(),
                i + 1
            );
        }
        actions.push(index);
    }
    Ok(actions)
}

/// The named sim-state fields of a flat record, lists as arrays, integers and flags typed.
fn sim_state_object(spec: &EnvSpec, values: &[f64]) -> Value {
    let mut map = Map::new();
    let mut offset = 0;
    for f in &spec.sim_state_fields {
        let len = f.len as usize;
        let slice = values.get(offset..offset + len).unwrap_or_default();
        let typed: Vec<Value> = slice
            .iter()
            .map(|&v| match f.dtype {
                DType::I32 => json!(v as i64),
                DType::Bool => json!(v != 0.0),
                DType::F64 | DType::F32 => json!(v),
            })
            .collect();
        let value = if len == 1 {
            typed.into_iter().next().unwrap_or(Value::Null)
        } else {
            Value::Array(typed)
        };
        map.insert(f.name.clone(), value);
        offset += len;
    }
    Value::Object(map)
}

/// An `f32` as the shortest decimal that reads back as the same `f32` (not its `f64` digits).
fn short_f32(v: f32) -> Value {
    v.to_string()
        .parse::<f64>()
        .map_or(Value::Null, |x| json!(x))
}

/// Columns of the readable table taken from the sim-state record, where present.
const TABLE_FIELDS: &[(&str, &str)] = &[
    ("tip_x_px", "x_px"),
    ("tip_y_up_px", "y_up_px"),
    ("heading_rad", "heading"),
    ("next_gate", "gate"),
    ("gate_event", "event"),
    ("damage", "damage"),
];

fn field_offsets(spec: &EnvSpec) -> Vec<(usize, &'static str, DType)> {
    let mut out = Vec::new();
    for (name, label) in TABLE_FIELDS {
        let mut offset = 0;
        for f in &spec.sim_state_fields {
            if f.name == *name {
                out.push((offset, *label, f.dtype));
            }
            offset += f.len as usize;
        }
    }
    out
}

enum Actions {
    Policy(Box<dyn Policy>),
    File { actions: Vec<u32>, next: usize },
}

impl Actions {
    fn reset(&mut self, seed: u64) {
        if let Actions::Policy(p) = self {
            p.reset(seed);
        }
    }

    fn next(&mut self, observation: &Observation) -> Option<u32> {
        match self {
            Actions::Policy(p) => Some(p.act(observation)),
            Actions::File { actions, next } => {
                let a = actions.get(*next).copied();
                *next += 1;
                a
            }
        }
    }
}

fn run_episodes(args: &RunArgs) -> anyhow::Result<Outcome> {
    let options = EnvOptions {
        mode: args.mode,
        image_size_px: args.size,
        step_size_mm: args.step_mm,
        sim_latency_ms: args.sim_latency_ms,
        reset_latency_ms: args.reset_latency_ms,
        ..EnvOptions::default()
    };
    let mut env =
        sim::make_env_with(&args.env, &options).with_context(|| format!("--env {}", args.env))?;
    let spec = env.spec().clone();
    let mut actions = match (&args.actions, &args.policy) {
        (Some(path), _) => Actions::File {
            actions: read_actions(path, spec.action.n_actions())?,
            next: 0,
        },
        (None, Some(policy)) => Actions::Policy(make_policy(policy, env.as_ref())?),
        (None, None) => bail!("give --actions FILE or --policy P"),
    };
    let columns = field_offsets(&spec);
    let mut out = BufWriter::new(std::io::stdout().lock());
    let mut record = Vec::with_capacity(spec.sim_state_len());
    if !args.json {
        write!(
            out,
            "{:>7} {:>5} {:>6} {:>9}",
            "episode", "step", "action", "executed"
        )?;
        for (_, label, _) in &columns {
            write!(out, " {label:>9}")?;
        }
        writeln!(out, " {:>9} {:>10}  end", "reward", "return")?;
    }
    'episodes: for episode in 0..args.episodes {
        let seed = episode_seed(args.seed, episode);
        let mut observation = env.reset(seed);
        actions.reset(policy_seed(seed));
        let mut ret = 0.0;
        let mut length = 0u64;
        let mut last = None;
        let complete = loop {
            let Some(action) = actions.next(&observation) else {
                break false;
            };
            let step = env
                .step(action)
                .with_context(|| format!("episode {episode}, step {}", length + 1))?;
            length += 1;
            ret += step.reward;
            env.sim_state(&mut record);
            if args.json {
                let line = json!({
                    "episode": episode,
                    "step": step.info.step_index,
                    "action": action,
                    "executed_action": step.executed_action,
                    "observation": step.observation.state.iter().map(|&v| short_f32(v)).collect::<Vec<_>>(),
                    "sim_state": sim_state_object(&spec, &record),
                    "reward": step.reward,
                    "terminated": step.terminated,
                    "truncated": step.truncated,
                });
                writeln!(out, "{line}")?;
            } else {
                let executed: Vec<String> = step
                    .executed_action
                    .iter()
                    .map(|v| format!("{v:.2}"))
                    .collect();
                write!(
                    out,
                    "{episode:>7} {:>5} {action:>6} {:>9}",
                    step.info.step_index,
                    executed.join(",")
                )?;
                for (offset, _, dtype) in &columns {
                    let v = record.get(*offset).copied().unwrap_or(f64::NAN);
                    match dtype {
                        DType::I32 | DType::Bool => write!(out, " {v:>9}")?,
                        DType::F64 | DType::F32 => write!(out, " {v:>9.2}")?,
                    }
                }
                let end = match (step.terminated, step.truncated) {
                    (true, _) => "terminated",
                    (_, true) => "truncated",
                    _ => "",
                };
                writeln!(out, " {:>9.4} {ret:>10.4}  {end}", step.reward)?;
            }
            let done = step.done();
            observation = step.observation.clone();
            last = Some(step);
            if done {
                break true;
            }
        };
        let success = last.as_ref().is_some_and(|s| s.info.success);
        if args.json {
            let mut summary = json!({
                "episode": episode,
                "seed": seed,
                "return": ret,
                "length": length,
                "success": success,
            });
            if !complete {
                summary["complete"] = json!(false);
            }
            writeln!(out, "{summary}")?;
        } else {
            let tail = if complete {
                ""
            } else {
                " (action file ran out)"
            };
            writeln!(
                out,
                "episode {episode}: return {ret:.4}, length {length}, success {}, seed {seed}{tail}",
                if success { "yes" } else { "no" }
            )?;
        }
        if !complete {
            break 'episodes;
        }
    }
    out.flush()?;
    Ok(Outcome::Ok)
}

enum ImageKind {
    Png,
    Gif,
}

fn render(args: &RenderArgs) -> anyhow::Result<Outcome> {
    let kind = match args
        .out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("png") => ImageKind::Png,
        Some("gif") => ImageKind::Gif,
        _ => bail!(
            "--out {}: the file name must end in .png or .gif",
            args.out.display()
        ),
    };
    let mut env = make_env(&args.env, ObsMode::State, args.size)?;
    let camera = env
        .cameras()
        .first()
        .cloned()
        .context("the environment has no camera")?;
    let policy_name = match (&args.policy, &kind) {
        (Some(p), _) => Some(p.clone()),
        (None, ImageKind::Gif) => Some("expert".to_string()),
        (None, ImageKind::Png) => None,
    };
    let mut policy = policy_name
        .as_deref()
        .map(|p| make_policy(p, env.as_ref()))
        .transpose()?;
    let seed = episode_seed(args.seed, 0);
    let mut observation = env.reset(seed);
    let mut frames: Vec<Vec<u8>> = Vec::new();
    let mut frame = vec![0u8; camera.frame_bytes()];
    env.render(&camera.name, &mut frame)?;
    if let Some(policy) = policy.as_mut() {
        policy.reset(policy_seed(seed));
        if matches!(kind, ImageKind::Gif) {
            frames.push(frame.clone());
        }
        loop {
            let step = env.step(policy.act(&observation))?;
            env.render(&camera.name, &mut frame)?;
            if matches!(kind, ImageKind::Gif) {
                frames.push(frame.clone());
            }
            if step.done() {
                break;
            }
            observation = step.observation;
        }
    }
    let (w, h) = (camera.width_px, camera.height_px);
    match kind {
        ImageKind::Png => {
            write_png_rgb8(&args.out, &frame, w, h)
                .with_context(|| format!("cannot write {}", args.out.display()))?;
            tracing::info!("wrote {} ({w}x{h})", args.out.display());
        }
        ImageKind::Gif => {
            write_gif(&args.out, &frames, w, h, env.spec().control_period_ns)
                .with_context(|| format!("cannot write {}", args.out.display()))?;
            tracing::info!(
                "wrote {} ({} frames of {w}x{h})",
                args.out.display(),
                frames.len()
            );
        }
    }
    Ok(Outcome::Ok)
}

fn write_gif(
    path: &Path,
    frames: &[Vec<u8>],
    w: u32,
    h: u32,
    period_ns: u64,
) -> anyhow::Result<()> {
    let (w, h) = (
        u16::try_from(w).context("a GIF is at most 65535 px wide")?,
        u16::try_from(h).context("a GIF is at most 65535 px high")?,
    );
    let file = BufWriter::new(File::create(path)?);
    let mut encoder = gif::Encoder::new(file, w, h, &[])?;
    encoder.set_repeat(gif::Repeat::Infinite)?;
    // GIF delays are in hundredths of a second; 2 (20 ms) is the shortest viewers honour.
    let delay_cs = u16::try_from(period_ns / 10_000_000)
        .unwrap_or(u16::MAX)
        .max(2);
    for rgb in frames {
        if rgb.len() != usize::from(w) * usize::from(h) * 3 {
            bail!("frame size does not match the camera");
        }
        // Speed 10 of 1–30: NeuQuant's palette quality against encoding time.
        let mut frame = gif::Frame::from_rgb_speed(w, h, rgb, 10);
        frame.delay = delay_cs;
        encoder.write_frame(&frame)?;
    }
    Ok(())
}
