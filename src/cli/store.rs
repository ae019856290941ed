//! `hbl store`: info, verify, stats, merge, compact, pack and unpack of dataset directories.

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;
use serde_json::json;

use super::remote::{Location, RemoteArgs};
use super::{Outcome, hint};
use crate::store::{self, Dataset, StoreError};

#[derive(Debug, Subcommand)]
pub(crate) enum Command {
    /// Summarise a dataset: environment, cameras, episodes, reward versions.
    Info {
        /// The dataset directory (or s3://bucket/prefix).
        dir: PathBuf,
        /// Print JSON (the manifest, totals and the episode table) instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        remote: RemoteArgs,
    },
    /// Re-hash every file, check schemas and frame counts; exit 1 naming each damaged file.
    Verify {
        /// The dataset directory (or s3://bucket/prefix: every object is downloaded and re-hashed).
        dir: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
        /// s3:// only: remove the leftovers of killed uploads (objects no commit record names).
        #[arg(long)]
        clean: bool,
        /// With --clean: keep leftovers written less than this many seconds ago (an upload in
        /// progress writes its files before its commit record; object storage has no lock).
        #[arg(long, default_value_t = 600, requires = "clean")]
        min_age_s: u64,
        #[command(flatten)]
        remote: RemoteArgs,
    },
    /// Upload a dataset's committed episodes to object storage (s3://bucket/prefix): each id
    /// claimed, its files, then its commit record; rerun to finish a killed upload.
    Push {
        /// The local dataset directory.
        dir: PathBuf,
        /// The remote dataset: an empty prefix, or the dataset this directory mirrors.
        url: PathBuf,
        #[command(flatten)]
        remote: RemoteArgs,
    },
    /// Download a remote dataset's committed episodes into a directory, checking every object.
    Pull {
        /// The remote dataset (s3://bucket/prefix).
        url: PathBuf,
        /// The new (or empty) directory, or an earlier pull of the same dataset to bring up to date.
        dir: PathBuf,
        #[command(flatten)]
        remote: RemoteArgs,
    },
    /// Join datasets or shards of the same spec into a new dataset (ids kept, never renumbered).
    Merge {
        /// Input datasets, then the output directory last (any of them s3://bucket/prefix: an
        /// input is mirrored first, an output is merged into its mirror and uploaded).
        #[arg(required = true, num_args = 2..)]
        dirs: Vec<PathBuf>,
        #[command(flatten)]
        remote: RemoteArgs,
    },
    /// Fold loose episodes' tables into size-bounded shards (format v2; crash-safe, rerun to finish).
    Compact {
        /// The dataset directory.
        dir: PathBuf,
        /// Bound on a shard's Parquet tables, in MiB (videos stay per episode).
        #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=1 << 20))]
        max_shard_mb: u64,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Pack a verified dataset into one .tar (manifest, card and committed episodes only).
    Pack {
        /// The dataset directory.
        dir: PathBuf,
        /// The new archive file.
        out: PathBuf,
    },
    /// Unpack a .tar made by `pack` into a new directory, checking every file's checksum.
    Unpack {
        /// The archive.
        archive: PathBuf,
        /// The new (or empty) dataset directory.
        dir: PathBuf,
    },
    /// Per-feature statistics (count, mean, std, min, max) over all episodes.
    Stats {
        /// The dataset directory (or s3://bucket/prefix).
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        remote: RemoteArgs,
    },
}

pub(crate) fn run(cmd: Command) -> anyhow::Result<Outcome> {
    match cmd {
        Command::Info { dir, json, remote } => info(&remote.readable_lazily(&dir)?, json),
        Command::Verify {
            dir,
            json,
            clean,
            min_age_s,
            remote,
        } => match Location::parse(&dir)? {
            Location::Remote(url) => verify_remote(
                &url,
                &remote,
                clean.then(|| std::time::Duration::from_secs(min_age_s)),
                json,
            ),
            Location::Local(dir) if clean => anyhow::bail!(
                "--clean applies to s3:// datasets; a local dataset's leftovers are removed by its next writer ({})",
                dir.display()
            ),
            Location::Local(dir) => verify(&dir, json),
        },
        Command::Stats { dir, json, remote } => stats(&remote.readable_lazily(&dir)?, json),
        Command::Push { dir, url, remote } => push(&dir, &url, &remote),
        Command::Pull { url, dir, remote } => {
            let Location::Remote(url) = Location::parse(&url)? else {
                anyhow::bail!(
                    "{} is not an s3:// URL; hint: hbl store pull s3://bucket/prefix DIR",
                    url.display()
                );
            };
            let s = super::remote::pull(&remote.connect(&url)?, &dir)?;
            println!(
                "pulled {} episodes from {url} into {}: {} downloaded ({} files, {} bytes, every checksum verified), {} unchanged, {} removed",
                s.episodes,
                dir.display(),
                s.episodes_downloaded,
                s.files_downloaded,
                s.bytes_downloaded,
                s.episodes_reused,
                s.episodes_removed
            );
            Ok(Outcome::Ok)
        }
        Command::Compact {
            dir,
            max_shard_mb,
            json,
        } => {
            super::remote::refuse_remote(&dir, "hbl store compact")?;
            compact(&dir, max_shard_mb, json)
        }
        Command::Pack { dir, out } => {
            let s = crate::export::pack(&dir, &out)
                .with_context(|| format!("cannot pack {} into {}", dir.display(), out.display()))?;
            println!(
                "packed {} episodes: {} files, {} bytes into {}",
                s.episodes,
                s.files,
                s.bytes,
                out.display()
            );
            Ok(Outcome::Ok)
        }
        Command::Unpack { archive, dir } => {
            let s = crate::export::unpack(&archive, &dir).with_context(|| {
                format!("cannot unpack {} into {}", archive.display(), dir.display())
            })?;
            println!(
                "unpacked {} episodes: {} files, {} bytes into {}, every checksum verified",
                s.episodes,
                s.files,
                s.bytes,
                dir.display()
            );
            Ok(Outcome::Ok)
        }
        Command::Merge { mut dirs, remote } => {
            let out = dirs.pop().context("merge needs inputs and an output")?;
            let inputs = dirs
                .iter()
                .map(|d| remote.readable(d))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let (dir, upload) = match Location::parse(&out)? {
                Location::Local(dir) => (dir, None),
                Location::Remote(url) => {
                    let connected = remote.connect(&url)?;
                    let dir = remote.stage_new(&connected, "merge into a new prefix")?;
                    (dir, Some(connected))
                }
            };
            let summary = store::merge(&inputs, &dir)
                .map_err(merge_hint)
                .with_context(|| format!("cannot merge into {}", out.display()))?;
            println!(
                "merged {} datasets: {} episodes, {} steps into {}",
                summary.inputs,
                summary.episodes,
                summary.steps,
                dir.display()
            );
            if let Some(connected) = upload {
                let s = super::remote::push(&dir, &connected)?;
                println!(
                    "uploaded {} episodes ({} files, {} bytes) to {}",
                    s.episodes_uploaded,
                    s.files_uploaded,
                    s.bytes_uploaded,
                    connected.url()
                );
            }
            Ok(Outcome::Ok)
        }
    }
}

fn push(
    dir: &std::path::Path,
    url: &std::path::Path,
    remote: &RemoteArgs,
) -> anyhow::Result<Outcome> {
    let Location::Remote(url) = Location::parse(url)? else {
        anyhow::bail!(
            "{} is not an s3:// URL; hint: hbl store push DIR s3://bucket/prefix",
            url.display()
        );
    };
    let s = super::remote::push(dir, &remote.connect(&url)?)?;
    println!(
        "pushed {} to {url}: {} episodes uploaded, {} given new files ({} files, {} bytes), {} there already",
        dir.display(),
        s.episodes_uploaded,
        s.episodes_updated,
        s.files_uploaded,
        s.bytes_uploaded,
        s.episodes_present
    );
    Ok(Outcome::Ok)
}

fn verify_remote(
    url: &crate::remote::RemoteUrl,
    args: &RemoteArgs,
    clean: Option<std::time::Duration>,
    as_json: bool,
) -> anyhow::Result<Outcome> {
    let remote = args.connect(url)?;
    let mirror = args.mirror(url)?;
    let report = crate::remote::verify(&remote, &mirror, clean)
        .with_context(|| format!("cannot verify {url}"))?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for p in &report.problems {
            println!("damaged: {}: {}", p.path.display(), p.message);
        }
        for l in &report.leftovers {
            println!("leftover: {l}");
        }
        println!(
            "{}: {} of {} episodes intact, {} objects ({} bytes) verified, {} problems, {} leftovers{}; {} episodes added to the mirror {}",
            if report.is_ok() { "ok" } else { "FAILED" },
            report.episodes_ok,
            report.episodes_checked,
            report.files_checked,
            report.bytes_checked,
            report.problems.len(),
            report.leftovers.len(),
            if let Some(min_age) = clean {
                format!(
                    " ({} removed, {} younger than {} s kept)",
                    report.leftovers_removed,
                    report.leftovers_recent,
                    min_age.as_secs()
                )
            } else if report.leftovers.is_empty() {
                String::new()
            } else {
                " (a killed upload's; hint: --clean removes them)".to_string()
            },
            report.episodes_mirrored,
            mirror.display()
        );
    }
    Ok(if report.is_ok() {
        Outcome::Ok
    } else {
        Outcome::ProblemsFound
    })
}

fn compact(dir: &std::path::Path, max_shard_mb: u64, as_json: bool) -> anyhow::Result<Outcome> {
    let options = store::CompactOptions {
        max_shard_bytes: max_shard_mb << 20,
        ..store::CompactOptions::default()
    };
    let bar = super::progress::bar(0, "episodes");
    let progress = |done: u64, total: u64| {
        bar.set_length(total);
        bar.set_position(done);
    };
    let result = store::compact(dir, &options, &progress);
    bar.finish_and_clear();
    let s = result.with_context(|| format!("cannot compact dataset {}", dir.display()))?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(Outcome::Ok);
    }
    println!(
        "compacted {} episodes into {} new shard(s) ({} episodes were already compacted{}): {} files, {} bytes before; {} files, {} bytes after",
        s.episodes_compacted,
        s.shards_written,
        s.episodes_already_compacted,
        if s.episodes_adopted > 0 || s.leftovers_removed > 0 || s.shards_removed > 0 {
            format!(
                "; finished an interrupted run: {} episodes adopted, {} leftover files and {} unused shards removed",
                s.episodes_adopted, s.leftovers_removed, s.shards_removed
            )
        } else {
            String::new()
        },
        s.files_before,
        s.bytes_before,
        s.files_after,
        s.bytes_after
    );
    Ok(Outcome::Ok)
}

fn open(dir: &std::path::Path) -> anyhow::Result<Dataset> {
    Dataset::open(dir).with_context(|| format!("cannot open dataset {}", dir.display()))
}

/// Per reward version: episodes holding it, mean return.
fn reward_summary(ds: &Dataset) -> Vec<serde_json::Value> {
    ds.manifest()
        .reward_versions
        .iter()
        .map(|v| {
            let returns: Vec<f64> = ds.episodes().iter().filter_map(|e| e.returns.get(&v.name).copied()).collect();
            let mean = if returns.is_empty() { None } else { Some(returns.iter().sum::<f64>() / returns.len() as f64) };
            let success = ds.episodes().iter().filter(|e| e.returns.contains_key(&v.name) && e.success).count();
            json!({
                "name": v.name,
                "function": v.function,
                "params": v.params,
                "params_sha256": v.params_sha256,
                "episodes": returns.len(),
                "mean_return": mean,
                "success_rate": if returns.is_empty() { None } else { Some(success as f64 / returns.len() as f64) },
            })
        })
        .collect()
}

fn info(dir: &std::path::Path, as_json: bool) -> anyhow::Result<Outcome> {
    let ds = open(dir)?;
    let m = ds.manifest();
    let episodes = ds.episodes();
    let bytes = ds
        .stored_bytes()
        .with_context(|| format!("cannot read the shards of {}", dir.display()))?;
    let shards = ds.shard_dirs().len();
    let compacted = episodes.iter().filter(|e| e.compacted.is_some()).count();
    let steps = ds.total_steps();
    let successes = episodes.iter().filter(|e| e.success).count();
    if as_json {
        let out = json!({
            "dir": dir,
            "manifest": m,
            "episodes": episodes.len(),
            "steps": steps,
            "bytes": bytes,
            "shards": shards,
            "compacted_episodes": compacted,
            "bytes_per_step": if steps == 0 { None } else { Some(bytes as f64 / steps as f64) },
            "success_rate": if episodes.is_empty() { None } else { Some(successes as f64 / episodes.len() as f64) },
            "reward_versions": reward_summary(&ds),
            "damaged": ds.damaged().iter().map(|(p, msg)| json!({"path": p, "message": msg})).collect::<Vec<_>>(),
            "episode_table": episodes,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(Outcome::Ok);
    }
    let env = &m.env;
    println!("dataset      {}", dir.display());
    println!(
        "id           {} (format v{})",
        m.dataset_id, m.format_version
    );
    println!("environment  {} v{}", env.name, env.version);
    println!(
        "spaces       state {} floats; action {} ({} discrete); {} sim-state fields",
        env.state_dim,
        env.action
            .dims
            .iter()
            .map(|d| format!("{}[{}]", d.name, d.bins))
            .collect::<Vec<_>>()
            .join(" x "),
        env.action.n_actions(),
        env.sim_state_fields.len()
    );
    println!(
        "control      {:.3} ms per step, at most {} steps",
        env.control_period_ns as f64 / 1e6,
        env.max_steps
    );
    for c in &m.cameras {
        println!(
            "camera       {} {:?} {}x{} {}",
            c.spec.name,
            c.spec.kind,
            c.spec.width_px,
            c.spec.height_px,
            c.profile.summary()
        );
    }
    if m.shard.count > 1 {
        println!("shard        {}/{}", m.shard.index, m.shard.count);
    }
    println!(
        "episodes     {} ({} steps, {} bytes, {:.1} bytes/step, success {:.1}%)",
        episodes.len(),
        steps,
        bytes,
        if steps == 0 {
            0.0
        } else {
            bytes as f64 / steps as f64
        },
        if episodes.is_empty() {
            0.0
        } else {
            100.0 * successes as f64 / episodes.len() as f64
        }
    );
    if shards > 0 {
        println!(
            "shards       {shards} ({compacted} of {} episodes compacted)",
            episodes.len()
        );
    }
    for r in reward_summary(&ds) {
        println!(
            "reward       {} ({}) in {} episodes, mean return {}, success {}",
            r["name"].as_str().unwrap_or(""),
            r["function"].as_str().unwrap_or(""),
            r["episodes"],
            r["mean_return"]
                .as_f64()
                .map_or("-".to_string(), |v| format!("{v:.4}")),
            r["success_rate"]
                .as_f64()
                .map_or("-".to_string(), |v| format!("{:.1}%", 100.0 * v))
        );
    }
    for (p, msg) in ds.damaged() {
        println!("damaged      {}: {msg}", p.display());
    }
    if let Some(p) = m.provenance.last() {
        println!(
            "last change  hbl {} at unix {}: {}",
            p.hbl_version,
            p.time_unix_s,
            p.command_line.join(" ")
        );
    }
    Ok(Outcome::Ok)
}

fn verify(dir: &std::path::Path, as_json: bool) -> anyhow::Result<Outcome> {
    let report =
        store::verify(dir).with_context(|| format!("cannot verify dataset {}", dir.display()))?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for p in &report.problems {
            println!("damaged: {}: {}", p.path.display(), p.message);
        }
        println!(
            "{}: {} of {} episodes intact, {} files ({} bytes) verified, {} problems",
            if report.is_ok() { "ok" } else { "FAILED" },
            report.episodes_ok,
            report.episodes_checked,
            report.files_checked,
            report.bytes_checked,
            report.problems.len()
        );
        for (version, n) in &report.rewards_missing {
            println!(
                "note: reward version {version} is missing from {n} of {} episodes; hint: hbl reshape adds it to every episode",
                report.episodes_checked
            );
        }
        if report.leftovers > 0 {
            tracing::info!(
                count = report.leftovers,
                "files of an interrupted writer are present (not part of the dataset; removed or replaced when it runs again)"
            );
        }
    }
    Ok(if report.is_ok() {
        Outcome::Ok
    } else {
        Outcome::ProblemsFound
    })
}

fn stats(dir: &std::path::Path, as_json: bool) -> anyhow::Result<Outcome> {
    let ds = open(dir)?;
    let stats = ds.stats();
    if as_json {
        let out: serde_json::Map<String, serde_json::Value> = stats
            .iter()
            .map(|(k, s)| {
                (k.clone(), json!({"count": s.count, "mean": s.mean, "std": s.std(), "min": s.min, "max": s.max}))
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(Outcome::Ok);
    }
    let width = stats.keys().map(|k| k.len()).max().unwrap_or(7).max(7);
    println!(
        "{:<width$} {:>10} {:>12} {:>12} {:>12} {:>12}",
        "feature", "count", "mean", "std", "min", "max"
    );
    for (k, s) in &stats {
        println!(
            "{k:<width$} {:>10} {:>12.5} {:>12.5} {:>12.5} {:>12.5}",
            s.count,
            s.mean,
            s.std(),
            s.min,
            s.max
        );
    }
    Ok(Outcome::Ok)
}

/// A refusal of `store::merge` with what to do instead. (An output that exists gets no hint:
/// merging takes no flag that would change that.)
fn merge_hint(e: StoreError) -> anyhow::Error {
    let h = match &e {
        StoreError::DuplicateEpisode { .. } => {
            Some("record shards with hbl record --shard K/N so their ids differ")
        }
        _ => None,
    };
    hint::with_hint(e, h)
}
