//! `hbl export`: a dataset as LeRobot v3.0 (a directory), MCAP (one file) or Minari (a
//! directory), for the tools others already use; prints how each camera went (copied,
//! re-encoded, depth), what the format has no place for (depth precision included), and for
//! Minari the spaces, the env id and whether `recover_environment()` can make it.

use std::path::PathBuf;

use anyhow::Context;

use super::remote::RemoteArgs;
use super::{Outcome, hint};
use crate::export::{
    self, DataFormat, ExportError, LeRobotOptions, McapOptions, MinariOptions, ObservationMode,
};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum Format {
    /// LeRobot v3.0 dataset directory (Parquet + MP4 + meta/).
    Lerobot,
    /// One MCAP file (Foxglove CompressedVideo for RGB, RawImage 16UC1 for depth, JSON
    /// state/action/reward channels).
    Mcap,
    /// A local Minari dataset directory (data/metadata.json, one Arrow or Parquet file per
    /// episode), as minari.load_dataset reads it.
    Minari,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum Observations {
    /// The state vector (Box float32).
    State,
    /// One RGB camera's frames (Box uint8 (h, w, 3)); --camera picks it.
    Image,
    /// A Dict of the state and every RGB camera.
    Dict,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum MinariStorage {
    /// Arrow IPC files (Minari's arrow storage).
    Arrow,
    /// Parquet files (Minari's parquet storage).
    Parquet,
}

#[derive(Debug, clap::Args)]
pub(crate) struct Args {
    /// Output format.
    #[arg(long)]
    format: Format,
    /// The hbl dataset directory (or s3://bucket/prefix, read through its mirror).
    dir: PathBuf,
    /// The output: a new or empty directory (lerobot, minari) or a new file (mcap).
    out: PathBuf,
    /// Reward version(s) to export: lerobot and minari take one (default: the live version); mcap takes a
    /// comma-separated list (default: every version all episodes hold).
    #[arg(long)]
    reward: Option<String>,
    /// Only these episodes, e.g. `0,3,5-9`: a listed id must be in the dataset, a range takes
    /// the episodes in it (at least one).
    #[arg(long)]
    episodes: Option<String>,
    /// lerobot: the task string of every episode (default: the environment name).
    #[arg(long)]
    task: Option<String>,
    /// lerobot: re-encode every RGB camera to H.264 instead of copying packets (depth cameras
    /// are always encoded as lossless 12-bit HEVC).
    #[arg(long)]
    reencode: bool,
    /// lerobot: size cap of one data file in MiB (a new file starts past it).
    #[arg(long, default_value_t = 100)]
    data_file_mb: u64,
    /// lerobot: size cap of one video file in MiB.
    #[arg(long, default_value_t = 200)]
    video_file_mb: u64,
    /// minari: the observations (default: the source's spaces for a dataset imported from
    /// Minari, else state).
    #[arg(long, value_enum)]
    observations: Option<Observations>,
    /// minari: the camera of --observations image (default: the first RGB camera).
    #[arg(long)]
    camera: Option<String>,
    /// minari: the storage (HDF5 is not written).
    #[arg(long, value_enum, default_value_t = MinariStorage::Arrow)]
    data_format: MinariStorage,
    /// minari: the dataset id, (namespace/)name-vN (default: hbl/<OUT's name>-v0).
    #[arg(long)]
    dataset_id: Option<String>,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    remote: RemoteArgs,
}

pub(crate) fn run(mut args: Args) -> anyhow::Result<Outcome> {
    args.dir = args.remote.readable(&args.dir)?;
    let episodes = args
        .episodes
        .as_deref()
        .map(export::parse_episode_list)
        .transpose()
        .context("--episodes")?;
    match args.format {
        Format::Lerobot => {
            let opts = LeRobotOptions {
                reward_version: args.reward.clone(),
                episodes,
                task: args.task.clone(),
                data_file_bytes: args.data_file_mb.max(1) << 20,
                video_file_bytes: args.video_file_mb.max(1) << 20,
                force_reencode: args.reencode,
            };
            let s = export::export_lerobot(&args.dir, &args.out, &opts)
                .map_err(export_hint)
                .with_context(|| {
                    format!(
                        "cannot export {} to LeRobot at {}",
                        args.dir.display(),
                        args.out.display()
                    )
                })?;
            if super::print_json(args.json, &s)? {
                return Ok(Outcome::Ok);
            }
            println!(
                "exported {} episodes ({} steps, {} LeRobot frames at {} fps, reward {}) to {} in {:.2} s ({:.0} steps/s), {} data files, {} bytes",
                s.episodes,
                s.steps,
                s.frames,
                s.fps,
                s.reward_version,
                s.out.display(),
                s.elapsed_s,
                s.steps as f64 / s.elapsed_s.max(1e-9),
                s.data_files,
                s.bytes
            );
            for c in &s.cameras {
                println!(
                    "camera   {}: {} -> {} ({} files): {}",
                    c.camera, c.mode, c.key, c.files, c.reason
                );
            }
            for n in &s.unmapped {
                println!("no place in LeRobot: {} -> {}", n.field, n.placement);
            }
        }
        Format::Mcap => {
            let opts = McapOptions {
                episodes,
                reward_versions: args.reward.as_deref().map(|r| {
                    r.split(',')
                        .map(|x| x.trim().to_string())
                        .filter(|x| !x.is_empty())
                        .collect()
                }),
            };
            let s = export::export_mcap(&args.dir, &args.out, &opts)
                .map_err(export_hint)
                .with_context(|| {
                    format!(
                        "cannot export {} to MCAP at {}",
                        args.dir.display(),
                        args.out.display()
                    )
                })?;
            if super::print_json(args.json, &s)? {
                return Ok(Outcome::Ok);
            }
            println!(
                "exported {} episodes ({} steps) to {} in {:.2} s ({:.0} steps/s): {} bytes, {:.2}x the episodes' {} bytes",
                s.episodes,
                s.steps,
                s.out.display(),
                s.elapsed_s,
                s.steps as f64 / s.elapsed_s.max(1e-9),
                s.bytes,
                s.bytes as f64 / s.dataset_bytes.max(1) as f64,
                s.dataset_bytes
            );
            for c in &s.cameras {
                println!(
                    "camera   {} -> {} ({}, {})",
                    c.camera, c.topic, c.mode, c.format
                );
            }
            for (topic, n) in &s.messages {
                println!("channel  {topic}: {n} messages");
            }
            println!(
                "metadata {} records (hbl.dataset, one hbl.episode per episode)",
                s.metadata_records
            );
        }
        Format::Minari => return minari(&args, episodes),
    }
    Ok(Outcome::Ok)
}

fn minari(args: &Args, episodes: Option<export::EpisodeList>) -> anyhow::Result<Outcome> {
    let opts = MinariOptions {
        reward_version: args.reward.clone(),
        episodes,
        observations: args.observations.map(|o| match o {
            Observations::State => ObservationMode::State,
            Observations::Image => ObservationMode::Image,
            Observations::Dict => ObservationMode::Dict,
        }),
        camera: args.camera.clone(),
        data_format: match args.data_format {
            MinariStorage::Arrow => DataFormat::Arrow,
            MinariStorage::Parquet => DataFormat::Parquet,
        },
        dataset_id: args.dataset_id.clone(),
    };
    let s = export::export_minari(&args.dir, &args.out, &opts)
        .map_err(export_hint)
        .with_context(|| {
            format!(
                "cannot export {} to Minari at {}",
                args.dir.display(),
                args.out.display()
            )
        })?;
    if super::print_json(args.json, &s)? {
        return Ok(Outcome::Ok);
    }
    println!(
        "exported {} episodes ({} steps, reward {}) to {} as Minari dataset {} ({} storage) in {:.2} s ({:.0} steps/s): {} bytes, {:.2}x the episodes' {} bytes",
        s.episodes,
        s.steps,
        s.reward_version,
        s.out.display(),
        s.dataset_id,
        s.data_format.name(),
        s.elapsed_s,
        s.steps as f64 / s.elapsed_s.max(1e-9),
        s.bytes,
        s.bytes as f64 / s.dataset_bytes.max(1) as f64,
        s.dataset_bytes
    );
    println!("observation_space {}", s.observation_space);
    println!("action_space      {}", s.action_space);
    println!(
        "infos             {}",
        if s.infos.is_empty() {
            "none".to_string()
        } else {
            s.infos.join(", ")
        }
    );
    println!("env_spec          {}", s.env_id);
    if !s.source_env_spec {
        let options = crate::sim::EnvOptions {
            reward_version: s.reward_version.clone(),
            ..crate::sim::EnvOptions::default()
        };
        match crate::sim::make_env_with(&s.env, &options) {
            Ok(_) => println!(
                "recover_environment() builds {} with the export's spaces through hbl's Python package ({})",
                s.env,
                export::minari::ENTRY_POINT
            ),
            Err(e) => println!(
                "note: recover_environment() cannot build {} with reward {}: {e}; the episodes load without it",
                s.env, s.reward_version
            ),
        }
    }
    for n in &s.notes {
        println!("mapped   {} -> {}", n.field, n.placement);
    }
    println!(
        "open it: minari.MinariDataset(\"{}\"), or minari.load_dataset(\"{}\") with it at $MINARI_DATASETS_PATH/{}",
        s.out.join("data").display(),
        s.dataset_id,
        s.dataset_id
    );
    Ok(Outcome::Ok)
}

/// An export's refusal with what to do instead.
fn export_hint(e: ExportError) -> anyhow::Error {
    let h = match &e {
        ExportError::RewardMissing { .. } => Some("run hbl reshape, or pick --reward from those"),
        ExportError::EmptyEpisodeRange { .. }
        | ExportError::Store(crate::store::StoreError::NoSuchEpisode { .. }) => {
            Some("hbl store info --json lists the episode ids to pass to --episodes")
        }
        _ => None,
    };
    hint::with_hint(e, h)
}
