//! LeRobot export: a plan (per-camera remux, re-encode, depth or skip decisions, the frame
//! table's schema, the notes on what LeRobot has no place for), decided from facts gathered
//! once, then an executor that writes the data files, videos and `meta/` files it describes.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow_array::{ArrayRef, BooleanArray, Float32Array, Float64Array, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use serde::Serialize;
use serde_json::{Value, json};

use super::meta::*;
use crate::export::bitstream;
use crate::export::depth::{self, DepthMapping, DepthVideoWriter};
use crate::export::remux::RemuxWriter;
use crate::export::{ExportError, FieldNote, Result};
use crate::spec::{CameraKind, CameraSpec};
use crate::store::video::{CodecProfile, Container, VideoCodec, VideoWriter};
use crate::store::{CameraConfig, CommitRecord, Dataset, FeatureStats, Manifest, StepColumns};

/// What to export.
#[derive(Debug, Clone)]
pub struct LeRobotOptions {
    /// Reward version for `next.reward`; the live version when `None`.
    pub reward_version: Option<String>,
    /// Only these episode ids (all when `None`).
    pub episodes: Option<crate::export::EpisodeList>,
    /// The task string of every episode; the environment name when `None`.
    pub task: Option<String>,
    /// Start a new data file once one exceeds this many bytes (LeRobot: 100 MB).
    pub data_file_bytes: u64,
    /// Start a new video file once one exceeds this many bytes (LeRobot: 200 MB).
    pub video_file_bytes: u64,
    /// Re-encode every camera to H.264 even where packets could be copied.
    pub force_reencode: bool,
}

impl Default for LeRobotOptions {
    fn default() -> Self {
        LeRobotOptions {
            reward_version: None,
            episodes: None,
            task: None,
            data_file_bytes: 100 << 20,
            video_file_bytes: 200 << 20,
            force_reencode: false,
        }
    }
}

/// How one camera was exported.
#[derive(Debug, Clone, Serialize)]
pub struct CameraExport {
    pub camera: String,
    /// The LeRobot feature key (`observation.images.rgb`); empty when skipped.
    pub key: String,
    /// `remux` (packets copied), `reencode` (decoded and encoded to H.264) or `skipped`.
    pub mode: String,
    pub files: usize,
    pub reason: String,
}

/// What an export did.
#[derive(Debug, Clone, Serialize)]
pub struct LeRobotSummary {
    pub out: PathBuf,
    pub episodes: usize,
    pub frames: u64,
    pub steps: u64,
    pub fps: u32,
    pub reward_version: String,
    pub data_files: usize,
    pub cameras: Vec<CameraExport>,
    /// hbl fields LeRobot has no place for, and where they went.
    pub unmapped: Vec<FieldNote>,
    pub bytes: u64,
    pub elapsed_s: f64,
}

/// A camera's output: its files and the sink currently being filled.
struct CameraOut {
    name: String,
    key: String,
    spec: CameraSpec,
    remux: bool,
    file_index: u64,
    files: usize,
    sink: Option<Sink>,
    /// Frames in the current file before the next episode.
    offset_frames: u64,
    stats: VecStats,
    /// Depth cameras: how stored codes become the video's 12-bit values.
    depth: Option<DepthMapping>,
    /// The episodes in the current file (depth files are checked against them when closed).
    file_ids: Vec<u64>,
}

enum Sink {
    Remux(RemuxWriter),
    Encode(VideoWriter, PathBuf),
    Depth(DepthVideoWriter, PathBuf),
}

impl CameraOut {
    fn new(plan: &CameraPlan) -> Self {
        let (remux, depth) = match plan.mode {
            CameraMode::Remux => (true, None),
            CameraMode::Depth(dm) => (false, Some(dm)),
            CameraMode::Reencode | CameraMode::Skip => (false, None),
        };
        CameraOut {
            name: plan.name.clone(),
            key: plan.key.clone(),
            spec: plan.spec.clone(),
            remux,
            file_index: 0,
            files: 0,
            sink: None,
            offset_frames: 0,
            stats: VecStats::default(),
            depth,
            file_ids: Vec::new(),
        }
    }

    /// Opens the next file's sink if none is open.
    fn open_sink(&mut self, fps: u32, out: &Path) -> Result<()> {
        if self.sink.is_some() {
            return Ok(());
        }
        let path = self.path(out);
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent)
                .map_err(|e| ExportError::io("creating a directory", parent, e))?;
        }
        self.sink = Some(if self.depth.is_some() {
            Sink::Depth(
                DepthVideoWriter::create(&path, self.spec.width_px, self.spec.height_px, (fps, 1))?,
                path,
            )
        } else if self.remux {
            Sink::Remux(RemuxWriter::new(&path, (fps, 1)))
        } else {
            Sink::Encode(
                VideoWriter::create(&path, &self.spec, &CodecProfile::h264(), (fps, 1))?,
                path,
            )
        });
        self.offset_frames = 0;
        self.files += 1;
        Ok(())
    }

    /// Appends episode `id` (of `rows` frames) to the current file, sampling image statistics
    /// when `sample_stats`, and starts a new file past the size cap. Returns the episode's
    /// video reference: (key, chunk, file, from_timestamp, to_timestamp).
    fn write_episode(
        &mut self,
        job: &Job,
        id: u64,
        rows: usize,
        sample_stats: bool,
    ) -> Result<(String, u64, u64, f64, f64)> {
        let Job {
            ds, fps, out, opts, ..
        } = *job;
        let cfg = ds.camera(&self.name)?.clone();
        self.open_sink(fps, out)?;
        let t = rows - 1;
        let from = self.offset_frames;
        let mut buf = vec![0u8; self.spec.frame_bytes()];
        // Image statistics from three frames of at most ~100 episodes spread over the
        // export (LeRobot samples too; opening a decoder per episode is most of the cost).
        let picks = [0usize, t / 2, t];
        if self.depth.is_none() && sample_stats {
            let mut reader = ds.frames(id, &self.name)?;
            for &k in &picks {
                reader.read_rgb(k as u32, &mut buf)?;
                let mut per_channel = [
                    FeatureStats::default(),
                    FeatureStats::default(),
                    FeatureStats::default(),
                ];
                for px in buf.chunks_exact(3) {
                    for (c, &v) in px.iter().enumerate() {
                        per_channel[c].push(f64::from(v) / 255.0);
                    }
                }
                self.stats.merge(&VecStats(per_channel.to_vec()));
            }
        }
        let copied = match self.sink.as_mut() {
            Some(Sink::Depth(writer, path)) => {
                let mapping = self.depth.ok_or_else(|| {
                    ExportError::bad(&*path, "depth camera without a depth mapping")
                })?;
                let mut values =
                    vec![0u16; self.spec.width_px as usize * self.spec.height_px as usize];
                // Depth statistics in millimetres (of what the video gives back).
                let mut mm = FeatureStats::default();
                let n = depth::for_each_code_frame(ds, id, &self.name, |k, codes| {
                    for (v, &c) in values.iter_mut().zip(codes) {
                        *v = mapping.value(c);
                    }
                    if picks.contains(&k) {
                        for &v in &values {
                            mm.push(f64::from(mapping.mm(v)));
                        }
                    }
                    writer.push(&values)
                })?;
                self.stats.merge(&VecStats(vec![mm]));
                self.file_ids.push(id);
                n as u64
            }
            Some(Sink::Remux(r)) => {
                let name =
                    crate::store::manifest::video_file(&self.name, cfg.profile.file_extension());
                r.append(&ds.episode_dir(id).join(name))?
            }
            Some(Sink::Encode(writer, _)) => {
                let mut reader = ds.frames(id, &self.name)?;
                let mut n = 0u64;
                while reader.next_rgb(&mut buf)? {
                    writer.push_rgb(&buf)?;
                    n += 1;
                }
                n
            }
            None => 0,
        };
        if copied != rows as u64 {
            return Err(ExportError::bad(
                ds.episode_dir(id),
                format!(
                    "camera {}: {copied} frames copied for {rows} steps",
                    self.name
                ),
            ));
        }
        self.offset_frames += copied;
        let (vc, vf) = chunk_file(self.file_index);
        let video_ref = (
            self.key.clone(),
            vc,
            vf,
            from as f64 / f64::from(fps),
            self.offset_frames as f64 / f64::from(fps),
        );
        if self.bytes() >= opts.video_file_bytes {
            self.close(ds)?;
            self.file_index += 1;
        }
        Ok(video_ref)
    }

    /// How this camera was exported, for the summary.
    fn report(&self) -> CameraExport {
        if let Some(dm) = &self.depth {
            return CameraExport {
                camera: self.name.clone(),
                key: self.key.clone(),
                mode: "depth".into(),
                files: self.files,
                reason: format!(
                    "12-bit HEVC gray12le, lossless ({}, every frame intra, decoded back and checked); depth {}",
                    depth::ENCODER,
                    dm.precision()
                ),
            };
        }
        CameraExport {
            camera: self.name.clone(),
            key: self.key.clone(),
            mode: if self.remux { "remux" } else { "reencode" }.into(),
            files: self.files,
            reason: if self.remux {
                "packets copied, timestamps rewritten".into()
            } else {
                "stored stream cannot be copied into MP4 as is (codec or differing configurations): re-encoded to H.264".into()
            },
        }
    }

    fn path(&self, out: &Path) -> PathBuf {
        let (c, f) = chunk_file(self.file_index);
        out.join(fill_path(VIDEO_PATH, &self.key, c, f))
    }

    fn bytes(&self) -> u64 {
        match &self.sink {
            Some(Sink::Remux(r)) => r.bytes(),
            Some(Sink::Encode(_, p)) => fs::metadata(p).map(|m| m.len()).unwrap_or(0),
            Some(Sink::Depth(w, _)) => w.bytes(),
            None => 0,
        }
    }

    /// Finishes the current file; a depth file is then decoded and checked value for value.
    fn close(&mut self, ds: &Dataset) -> Result<()> {
        match self.sink.take() {
            Some(Sink::Remux(r)) => r.finish()?,
            Some(Sink::Encode(w, _)) => {
                w.finish()?;
            }
            Some(Sink::Depth(w, path)) => {
                w.finish()?;
                let mapping = self.depth.ok_or_else(|| {
                    ExportError::bad(&path, "depth camera without a depth mapping")
                })?;
                let frames =
                    depth::check_lossless(ds, &self.file_ids, &self.name, &mapping, &path)?;
                tracing::debug!(path = %path.display(), frames, "depth video decoded back exactly");
            }
            None => {}
        }
        self.file_ids.clear();
        Ok(())
    }
}

/// Exports `src` as a LeRobot v3.0 dataset at `out` (a new or empty directory). On failure
/// nothing is left at `out`.
pub fn export_lerobot(src: &Path, out: &Path, opts: &LeRobotOptions) -> Result<LeRobotSummary> {
    let started = Instant::now();
    let (ds, episodes) = crate::export::open_episodes(src, opts.episodes.as_ref())?;
    let m = ds.manifest().clone();
    let reward = opts
        .reward_version
        .clone()
        .unwrap_or_else(|| m.live_reward.clone());
    crate::export::require_reward(&episodes, &reward)?;
    let (num, den) = m.fps;
    if den == 0 || num % den != 0 {
        return Err(ExportError::Plan(format!(
            "LeRobot needs an integer frame rate; this dataset has {num}/{den} fps"
        )));
    }
    let fps = num / den;
    let created = crate::export::create_output_dir(out)?;
    let job = Job {
        ds: &ds,
        reward: &reward,
        fps,
        out,
        opts,
    };
    let result = export_into(&job, &episodes);
    match result {
        Ok(mut summary) => {
            summary.elapsed_s = started.elapsed().as_secs_f64();
            Ok(summary)
        }
        Err(e) => {
            crate::export::clean_output_dir(out, created);
            Err(e)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The plan: decided from facts, no FFmpeg and no dataset access
// ---------------------------------------------------------------------------------------------

/// What the export needs to know about one camera to decide its mode, gathered once from the
/// dataset and this FFmpeg (`camera_facts`).
#[derive(Debug, Clone, Copy, PartialEq)]
enum CameraFacts {
    /// An RGB camera: whether every episode's stream has one codec configuration (looked at
    /// only when the stored codec and container could be copied at all).
    Rgb { same_config: bool },
    /// A depth camera, this FFmpeg having the depth encoder: the stored codes the data spans.
    Depth { code_range: (u16, u16) },
    /// A depth camera, this FFmpeg having no depth encoder.
    DepthWithoutEncoder,
}

/// What becomes of one camera.
#[derive(Debug, Clone, Copy, PartialEq)]
enum CameraMode {
    /// Packets copied into MP4, timestamps rewritten.
    Remux,
    /// Decoded and encoded to H.264.
    Reencode,
    /// Lossless 12-bit HEVC over the range the data spans, with this mapping.
    Depth(DepthMapping),
    /// Not exported.
    Skip,
}

/// One camera's part of the plan.
#[derive(Debug, Clone)]
struct CameraPlan {
    name: String,
    key: String,
    spec: CameraSpec,
    mode: CameraMode,
}

/// Everything decided before a file is written.
#[derive(Debug, Clone)]
struct ExportPlan {
    task: String,
    /// Widths of the state, action and sim-state columns.
    s: usize,
    a: usize,
    w: usize,
    schema: SchemaRef,
    cameras: Vec<CameraPlan>,
    /// Reports of the cameras not exported (the exported ones are reported after the export).
    skipped: Vec<CameraExport>,
    unmapped: Vec<FieldNote>,
    state_names: Vec<String>,
    action_names: Vec<String>,
    sim_names: Vec<String>,
}

/// Plans an export of a dataset with manifest `m` under reward version `reward`, given the
/// facts about each of `m.cameras` (in order).
fn plan_export(
    m: &Manifest,
    reward: &str,
    opts: &LeRobotOptions,
    facts: &[CameraFacts],
) -> ExportPlan {
    let env = &m.env;
    let (s, a, w) = (
        env.state_dim as usize,
        env.action.dim(),
        env.sim_state_len(),
    );
    let task = opts.task.clone().unwrap_or_else(|| env.name.clone());
    let mut unmapped = base_notes(reward, w);
    // Cameras: remux where every episode's stream can be copied, else re-encode; depth as
    // lossless 12-bit HEVC over the range the data spans (skipped without libx265).
    let mut cameras = Vec::new();
    let mut skipped = Vec::new();
    for (c, f) in m.cameras.iter().zip(facts) {
        let plan = plan_camera(c, *f, opts, &mut unmapped);
        if plan.mode == CameraMode::Skip {
            skipped.push(CameraExport {
                camera: c.spec.name.clone(),
                key: String::new(),
                mode: "skipped".into(),
                files: 0,
                reason: format!(
                    "this FFmpeg has no {}, which LeRobot depth (HEVC gray12le) needs; install an FFmpeg built with libx265",
                    depth::ENCODER
                ),
            });
            continue;
        }
        cameras.push(plan);
    }
    let sim_names: Vec<String> = env
        .sim_state_fields
        .iter()
        .flat_map(|f| {
            (0..f.len).map(move |j| {
                if f.len == 1 {
                    f.name.clone()
                } else {
                    format!("{}[{j}]", f.name)
                }
            })
        })
        .collect();
    let state_names: Vec<String> = if env.state_names.len() == s {
        env.state_names.clone()
    } else {
        (0..s).map(|i| format!("state_{i}")).collect()
    };
    let action_names: Vec<String> = env.action.dims.iter().map(|d| d.name.clone()).collect();
    ExportPlan {
        task,
        s,
        a,
        w,
        schema: frame_schema(s, a, w),
        cameras,
        skipped,
        unmapped,
        state_names,
        action_names,
        sim_names,
    }
}

/// The notes on what LeRobot has no place for, whatever the cameras.
fn base_notes(reward: &str, w: usize) -> Vec<FieldNote> {
    let mut unmapped = vec![
        FieldNote {
            field: "final observation (row T of each episode)".into(),
            placement: format!(
                "kept as an extra frame with {HBL_FINAL}=true, action zeros, next.reward 0, next.done true"
            ),
        },
        FieldNote {
            field: "truncated (time limit, not terminal)".into(),
            placement: format!(
                "column {TRUNCATED}; next.done is true on the last transition either way"
            ),
        },
        FieldNote {
            field: "discrete action index".into(),
            placement: format!("column {HBL_ACTION_INDEX} (-1 on the final observation)"),
        },
        FieldNote {
            field: format!("reward {reward} at f64 precision"),
            placement: format!("column {HBL_REWARD} (next.reward is float32)"),
        },
        FieldNote {
            field: "episode id, seed, policy, success, every reward version's return".into(),
            placement: format!("column {HBL_EPISODE_ID} and {SIDECAR}"),
        },
        FieldNote {
            field: "environment spec, codec profiles, reward versions, provenance".into(),
            placement: SIDECAR.into(),
        },
    ];
    if w > 0 {
        unmapped.push(FieldNote {
            field: "sim_state (simulator-state record)".into(),
            placement: format!("column {HBL_SIM} (float64 x {w}, names in info.json)"),
        });
    }
    unmapped
}

/// Decides one camera's mode from its facts, noting in `unmapped` what a depth camera
/// becomes (or that it is left out).
fn plan_camera(
    c: &CameraConfig,
    facts: CameraFacts,
    opts: &LeRobotOptions,
    unmapped: &mut Vec<FieldNote>,
) -> CameraPlan {
    let key = format!("observation.images.{}", c.spec.name);
    let mode = match facts {
        CameraFacts::DepthWithoutEncoder => {
            tracing::warn!(camera = %c.spec.name, "no libx265 in this FFmpeg: depth camera not exported");
            unmapped.push(FieldNote {
                field: format!("depth camera {}", c.spec.name),
                placement: format!("not exported (no {} encoder)", depth::ENCODER),
            });
            CameraMode::Skip
        }
        CameraFacts::Depth {
            code_range: (lo, hi),
        } => {
            let step = c
                .profile
                .depth_step_mm
                .unwrap_or(crate::store::video::DEFAULT_DEPTH_STEP_MM);
            let dm = DepthMapping::for_range(step, lo, hi);
            unmapped.push(FieldNote {
                field: format!(
                    "depth camera {} (16-bit codes of {step} mm, {:.2}..{:.2} mm in the data)",
                    c.spec.name,
                    f64::from(lo) * step,
                    f64::from(hi) * step
                ),
                placement: format!(
                    "{key}: 12-bit values, lossless HEVC gray12le, linear from video.depth_min {} m to video.depth_max {} m (info.json, {SIDECAR}); depth kept {}",
                    (dm.depth_min_m() * 1e9).round() / 1e9,
                    (dm.depth_max_m() * 1e9).round() / 1e9,
                    dm.precision()
                ),
            });
            CameraMode::Depth(dm)
        }
        CameraFacts::Rgb { same_config } => {
            if could_copy(c, opts) && same_config {
                CameraMode::Remux
            } else {
                CameraMode::Reencode
            }
        }
    };
    CameraPlan {
        name: c.spec.name.clone(),
        key,
        spec: c.spec.clone(),
        mode,
    }
}

/// Whether a camera's stored codec and container allow copying its packets at all.
fn could_copy(c: &CameraConfig, opts: &LeRobotOptions) -> bool {
    !opts.force_reencode
        && c.profile.container == Container::Mp4
        && matches!(c.profile.codec, VideoCodec::H264 | VideoCodec::Av1)
}

/// The schema of the frame table (`data/…parquet`).
fn frame_schema(s: usize, a: usize, w: usize) -> SchemaRef {
    let mut fields = vec![
        Field::new(OBS_STATE, vec_type(DataType::Float32, s), true),
        Field::new(ACTION, vec_type(DataType::Float32, a), true),
        Field::new(REWARD, DataType::Float32, true),
        Field::new(DONE, DataType::Boolean, true),
        Field::new(TRUNCATED, DataType::Boolean, true),
        Field::new("timestamp", DataType::Float32, true),
        Field::new("frame_index", DataType::Int64, true),
        Field::new("episode_index", DataType::Int64, true),
        Field::new("index", DataType::Int64, true),
        Field::new("task_index", DataType::Int64, true),
        Field::new(HBL_EPISODE_ID, DataType::Int64, true),
        Field::new(HBL_ACTION_INDEX, DataType::Int64, true),
        Field::new(HBL_REWARD, DataType::Float64, true),
        Field::new(HBL_FINAL, DataType::Boolean, true),
    ];
    if w > 0 {
        fields.push(Field::new(HBL_SIM, vec_type(DataType::Float64, w), true));
    }
    Arc::new(Schema::new(fields))
}

// ---------------------------------------------------------------------------------------------
// The executor
// ---------------------------------------------------------------------------------------------

/// The facts `plan_camera` needs about camera `c`, read from the dataset (depth codes, codec
/// configurations) and this FFmpeg (whether it has the depth encoder).
fn camera_facts(
    ds: &Dataset,
    episodes: &[CommitRecord],
    ids: &[u64],
    c: &CameraConfig,
    opts: &LeRobotOptions,
) -> Result<CameraFacts> {
    if c.spec.kind == CameraKind::Depth {
        if !depth::encoder_available() {
            return Ok(CameraFacts::DepthWithoutEncoder);
        }
        let code_range = depth::code_range(ds, ids, &c.spec.name)?;
        return Ok(CameraFacts::Depth { code_range });
    }
    let same_config = could_copy(c, opts) && same_codec_config(ds, episodes, c)?;
    Ok(CameraFacts::Rgb { same_config })
}

/// The data files being written: one row group per episode, a new file past the size cap.
struct DataFiles {
    writer: Option<(ArrowWriter<fs::File>, PathBuf)>,
    file_index: u64,
    files: usize,
}

impl DataFiles {
    /// Writes one episode's frames; returns the (chunk, file) they went into.
    fn write(
        &mut self,
        out: &Path,
        batch: &RecordBatch,
        schema: &SchemaRef,
        cap: u64,
    ) -> Result<(u64, u64)> {
        if self.writer.is_none() {
            let (c, f) = chunk_file(self.file_index);
            let path = out.join(fill_path(DATA_PATH, "", c, f));
            if let Some(parent) = path.parent() {
                fs::create_dir_all(parent)
                    .map_err(|e| ExportError::io("creating a directory", parent, e))?;
            }
            let file = fs::File::create(&path)
                .map_err(|e| ExportError::io("creating a data file", &path, e))?;
            let writer = ArrowWriter::try_new(file, schema.clone(), Some(parquet_props()?))
                .map_err(|e| ExportError::parquet(&path, e))?;
            self.writer = Some((writer, path));
            self.files += 1;
        }
        let at = chunk_file(self.file_index);
        if let Some((writer, path)) = self.writer.as_mut() {
            writer
                .write(batch)
                .map_err(|e| ExportError::parquet(&*path, e))?;
            writer
                .flush()
                .map_err(|e| ExportError::parquet(&*path, e))?;
            if writer.bytes_written() as u64 >= cap {
                self.close()?;
                self.file_index += 1;
            }
        }
        Ok(at)
    }

    fn close(&mut self) -> Result<()> {
        if let Some((writer, path)) = self.writer.take() {
            writer.close().map_err(|e| ExportError::parquet(&path, e))?;
        }
        Ok(())
    }
}

/// What writing the data files and videos produced, for the `meta/` files.
struct Written {
    ep_rows: Vec<EpisodeRow>,
    stats: BTreeMap<&'static str, VecStats>,
    sidecar_eps: Vec<SidecarEpisode>,
    data_files: usize,
    frames: u64,
}

/// What every step of one export reads: the source dataset, the reward version exported, the
/// frame rate, the output directory and the options.
#[derive(Clone, Copy)]
struct Job<'a> {
    ds: &'a Dataset,
    reward: &'a str,
    fps: u32,
    out: &'a Path,
    opts: &'a LeRobotOptions,
}

fn export_into(job: &Job, episodes: &[CommitRecord]) -> Result<LeRobotSummary> {
    let Job {
        ds,
        reward,
        fps,
        out,
        opts,
    } = *job;
    let m = ds.manifest();
    let ids: Vec<u64> = episodes.iter().map(|e| e.episode_id).collect();
    let facts = m
        .cameras
        .iter()
        .map(|c| camera_facts(ds, episodes, &ids, c, opts))
        .collect::<Result<Vec<_>>>()?;
    let plan = plan_export(m, reward, opts, &facts);
    let mut cameras: Vec<CameraOut> = plan.cameras.iter().map(CameraOut::new).collect();
    let written = write_episodes(job, episodes, &plan, &mut cameras)?;

    // meta/episodes, meta/tasks, meta/stats.json, meta/info.json, the sidecar.
    let camera_keys: Vec<String> = cameras.iter().map(|c| c.key.clone()).collect();
    write_episodes_table(
        &out.join(EPISODES_PATH),
        &written.ep_rows,
        &camera_keys,
        &plan.task,
    )?;
    write_tasks(&out.join("meta/tasks.parquet"), &[plan.task.clone()])?;
    let mut stats_json = serde_json::Map::new();
    for (k, v) in &written.stats {
        stats_json.insert((*k).to_string(), v.to_json());
    }
    for cam in &cameras {
        stats_json.insert(cam.key.clone(), cam.stats.to_image_json());
    }
    write_json(&out.join("meta/stats.json"), &Value::Object(stats_json))?;
    write_info(job, &plan, &cameras, episodes.len(), written.frames)?;
    let sidecar = Sidecar {
        hbl_version: env!("CARGO_PKG_VERSION").into(),
        reward_version: reward.to_string(),
        manifest: m.clone(),
        episodes: written.sidecar_eps,
        depth: cameras
            .iter()
            .filter_map(|c| c.depth.map(|d| (c.name.clone(), d)))
            .collect(),
    };
    write_json(&out.join(SIDECAR), &sidecar)?;

    let mut camera_reports = plan.skipped.clone();
    camera_reports.extend(cameras.iter().map(CameraOut::report));
    let bytes = dir_size(out);
    Ok(LeRobotSummary {
        out: out.to_path_buf(),
        episodes: episodes.len(),
        frames: written.frames,
        steps: episodes.iter().map(|e| u64::from(e.length)).sum(),
        fps,
        reward_version: reward.to_string(),
        data_files: written.data_files,
        cameras: camera_reports,
        unmapped: plan.unmapped,
        bytes,
        elapsed_s: 0.0,
    })
}

/// Writes every episode's frames into the data files and its camera streams into the videos.
fn write_episodes(
    job: &Job,
    episodes: &[CommitRecord],
    plan: &ExportPlan,
    cameras: &mut [CameraOut],
) -> Result<Written> {
    let mut data = DataFiles {
        writer: None,
        file_index: 0,
        files: 0,
    };
    let mut global_index = 0u64;
    let mut ep_rows: Vec<EpisodeRow> = Vec::with_capacity(episodes.len());
    let mut stats: BTreeMap<&'static str, VecStats> = BTreeMap::new();
    let mut sidecar_eps = Vec::with_capacity(episodes.len());
    let stats_every = episodes.len().div_ceil(100).max(1);

    for (pos, record) in episodes.iter().enumerate() {
        let id = record.episode_id;
        let cols = job.ds.read_step_columns(id)?;
        let rewards = job.ds.read_rewards(id, job.reward)?;
        let rows = cols.rows();
        let (batch, ep_stats) = frame_batch(plan, &cols, &rewards, pos, id, global_index, job.fps)?;
        let (data_chunk, data_file) =
            data.write(job.out, &batch, &plan.schema, job.opts.data_file_bytes)?;
        // Videos.
        let mut video_refs = Vec::with_capacity(cameras.len());
        for cam in cameras.iter_mut() {
            let sample_stats = pos % stats_every == 0;
            video_refs.push(cam.write_episode(job, id, rows, sample_stats)?);
        }
        for (k, v) in &ep_stats {
            stats.entry(k).or_default().merge(v);
        }
        ep_rows.push(EpisodeRow {
            index: pos as u64,
            length: rows as u64,
            data: (data_chunk, data_file),
            from: global_index,
            to: global_index + rows as u64,
            videos: video_refs,
            episode_id: id,
            stats: ep_stats,
        });
        sidecar_eps.push(SidecarEpisode {
            episode_index: pos as u64,
            episode_id: id,
            seed: record.seed,
            policy: record.policy.clone(),
            length: record.length,
            terminated: record.terminated,
            truncated: record.truncated,
            success: record.success,
            returns: record.returns.clone(),
        });
        global_index += rows as u64;
    }
    data.close()?;
    for cam in cameras.iter_mut() {
        cam.close(job.ds)?;
    }
    Ok(Written {
        ep_rows,
        stats,
        sidecar_eps,
        data_files: data.files,
        frames: global_index,
    })
}

/// One episode's rows of the frame table (its `T + 1` frames), and their statistics.
fn frame_batch(
    plan: &ExportPlan,
    cols: &StepColumns,
    rewards: &[f64],
    pos: usize,
    id: u64,
    global_index: u64,
    fps: u32,
) -> Result<(RecordBatch, BTreeMap<&'static str, VecStats>)> {
    let (s, a, w) = (plan.s, plan.a, plan.w);
    let spf = f64::from(1u32) / f64::from(fps);
    let rows = cols.rows();
    let t = rows - 1;
    let mut ep_stats: BTreeMap<&'static str, VecStats> = BTreeMap::new();
    let obs: Vec<f32> = cols.observation.clone();
    let mut act = Vec::with_capacity(rows * a);
    let mut rew = Vec::with_capacity(rows);
    let mut done = Vec::with_capacity(rows);
    let mut trunc = Vec::with_capacity(rows);
    let mut ts = Vec::with_capacity(rows);
    let mut aidx = Vec::with_capacity(rows);
    let mut rew64 = Vec::with_capacity(rows);
    for k in 0..rows {
        let av: Vec<f32> = cols.action[k * a..(k + 1) * a]
            .iter()
            .map(|&v| v as f32)
            .collect();
        let r = if k < t { rewards[k] } else { 0.0 };
        ep_stats.entry(OBS_STATE).or_default().push(
            &cols.observation[k * s..(k + 1) * s]
                .iter()
                .map(|&v| f64::from(v))
                .collect::<Vec<_>>(),
        );
        ep_stats
            .entry(ACTION)
            .or_default()
            .push(&av.iter().map(|&v| f64::from(v)).collect::<Vec<_>>());
        ep_stats
            .entry(REWARD)
            .or_default()
            .push(&[f64::from(r as f32)]);
        let tsv = (k as f64 * spf) as f32;
        ep_stats
            .entry("timestamp")
            .or_default()
            .push(&[f64::from(tsv)]);
        ep_stats.entry("frame_index").or_default().push(&[k as f64]);
        ep_stats
            .entry("episode_index")
            .or_default()
            .push(&[pos as f64]);
        ep_stats
            .entry("index")
            .or_default()
            .push(&[(global_index + k as u64) as f64]);
        ep_stats.entry("task_index").or_default().push(&[0.0]);
        act.extend(av);
        rew.push(r as f32);
        rew64.push(r);
        done.push(k + 1 >= t);
        trunc.push(k + 1 == t && cols.truncated);
        ts.push(tsv);
        aidx.push(cols.action_index[k].map_or(-1, i64::from));
    }
    let idx: Vec<i64> = (0..rows as i64).collect();
    let mut columns: Vec<ArrayRef> = vec![
        fixed_list(Arc::new(Float32Array::from(obs)), s)?,
        fixed_list(Arc::new(Float32Array::from(act)), a)?,
        Arc::new(Float32Array::from(rew)),
        Arc::new(BooleanArray::from(done)),
        Arc::new(BooleanArray::from(trunc)),
        Arc::new(Float32Array::from(ts)),
        Arc::new(Int64Array::from(idx.clone())),
        Arc::new(Int64Array::from(vec![pos as i64; rows])),
        Arc::new(Int64Array::from(
            idx.iter()
                .map(|k| global_index as i64 + k)
                .collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(vec![0i64; rows])),
        Arc::new(Int64Array::from(vec![id as i64; rows])),
        Arc::new(Int64Array::from(aidx)),
        Arc::new(Float64Array::from(rew64)),
        Arc::new(BooleanArray::from(
            (0..rows).map(|k| k == t).collect::<Vec<_>>(),
        )),
    ];
    if w > 0 {
        columns.push(fixed_list(
            Arc::new(Float64Array::from(cols.sim_state.clone())),
            w,
        )?);
    }
    let batch = RecordBatch::try_new(plan.schema.clone(), columns)
        .map_err(|e| ExportError::Plan(format!("building the frame table: {e}")))?;
    Ok((batch, ep_stats))
}

/// `meta/info.json`: the features (cameras first, then the frame table's columns) and the
/// dataset's totals and layout.
fn write_info(
    job: &Job,
    plan: &ExportPlan,
    cameras: &[CameraOut],
    episodes: usize,
    frames: u64,
) -> Result<()> {
    let Job {
        ds, fps, out, opts, ..
    } = *job;
    let (s, a, w) = (plan.s, plan.a, plan.w);
    let mut features = serde_json::Map::new();
    for cam in cameras {
        if let Some(dm) = &cam.depth {
            features.insert(cam.key.clone(), depth_feature(&cam.spec, dm, fps));
            continue;
        }
        let codec = if cam.remux {
            ds.camera(&cam.name)?.profile.codec.name().to_string()
        } else {
            "h264".into()
        };
        features.insert(
            cam.key.clone(),
            json!({
                "dtype": "video",
                "shape": [cam.spec.height_px, cam.spec.width_px, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": cam.spec.height_px,
                    "video.width": cam.spec.width_px,
                    "video.codec": codec,
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false,
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": false,
                },
            }),
        );
    }
    features.insert(
        OBS_STATE.into(),
        feature("float32", s, Some(plan.state_names.clone())),
    );
    features.insert(
        ACTION.into(),
        feature("float32", a, Some(plan.action_names.clone())),
    );
    features.insert(REWARD.into(), feature("float32", 1, None));
    features.insert(DONE.into(), feature("bool", 1, None));
    features.insert(TRUNCATED.into(), feature("bool", 1, None));
    features.insert("timestamp".into(), feature("float32", 1, None));
    for k in [
        "frame_index",
        "episode_index",
        "index",
        "task_index",
        HBL_EPISODE_ID,
        HBL_ACTION_INDEX,
    ] {
        features.insert(k.into(), feature("int64", 1, None));
    }
    features.insert(HBL_REWARD.into(), feature("float64", 1, None));
    features.insert(HBL_FINAL.into(), feature("bool", 1, None));
    if w > 0 {
        features.insert(
            HBL_SIM.into(),
            feature("float64", w, Some(plan.sim_names.clone())),
        );
    }
    let info = json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ds.manifest().env.name,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": opts.data_file_bytes / (1 << 20),
        "video_files_size_in_mb": opts.video_file_bytes / (1 << 20),
        "fps": fps,
        "splits": {"train": format!("0:{}", episodes)},
        "data_path": DATA_PATH,
        "video_path": if cameras.is_empty() { Value::Null } else { Value::String(VIDEO_PATH.into()) },
        "features": features,
    });
    write_json(&out.join("meta/info.json"), &info)
}

/// Whether every episode's stream of `camera` has the same codec configuration (so packets of
/// all of them may share one MP4 track).
fn same_codec_config(
    ds: &Dataset,
    episodes: &[CommitRecord],
    camera: &CameraConfig,
) -> Result<bool> {
    let name =
        crate::store::manifest::video_file(&camera.spec.name, camera.profile.file_extension());
    let mut first: Option<bitstream::CodecConfig> = None;
    for e in episodes {
        let path = ds.episode_dir(e.episode_id).join(&name);
        let bytes = fs::read(&path)
            .map_err(|err| ExportError::io("reading an episode video", &path, err))?;
        let config = match bitstream::codec_config(&path, &bytes) {
            Ok(c) => c,
            Err(_) => return Ok(false),
        };
        match &first {
            None => first = Some(config),
            Some(f) if *f != config => return Ok(false),
            Some(_) => {}
        }
    }
    Ok(true)
}

pub(crate) fn dir_size(dir: &Path) -> u64 {
    let mut total = 0;
    if let Ok(entries) = fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                total += dir_size(&p);
            } else if let Ok(m) = e.metadata() {
                total += m.len();
            }
        }
    }
    total
}

#[cfg(test)]
mod tests {
    #![allow(
        clippy::unwrap_used,
        reason = "a test fails loudly where its fixture breaks"
    )]

    use super::*;

    fn rgb(profile: CodecProfile) -> CameraConfig {
        CameraConfig {
            spec: CameraSpec::rgb("front", 8, 6),
            profile,
        }
    }

    #[test]
    fn cameras_are_remuxed_only_when_every_stream_can_be_copied() {
        let opts = LeRobotOptions::default();
        let mut notes = Vec::new();
        let same = CameraFacts::Rgb { same_config: true };
        let differ = CameraFacts::Rgb { same_config: false };
        let plan = |c: &CameraConfig, f, o: &LeRobotOptions, n: &mut Vec<FieldNote>| {
            plan_camera(c, f, o, n).mode
        };
        assert_eq!(
            plan(&rgb(CodecProfile::h264()), same, &opts, &mut notes),
            CameraMode::Remux
        );
        assert_eq!(
            plan(&rgb(CodecProfile::av1()), same, &opts, &mut notes),
            CameraMode::Remux
        );
        assert_eq!(
            plan(&rgb(CodecProfile::h264()), differ, &opts, &mut notes),
            CameraMode::Reencode
        );
        assert_eq!(
            plan(&rgb(CodecProfile::ffv1()), same, &opts, &mut notes),
            CameraMode::Reencode
        );
        let forced = LeRobotOptions {
            force_reencode: true,
            ..LeRobotOptions::default()
        };
        assert_eq!(
            plan(&rgb(CodecProfile::h264()), same, &forced, &mut notes),
            CameraMode::Reencode
        );
        assert!(notes.is_empty(), "RGB cameras need no note: {notes:?}");
        let c = rgb(CodecProfile::h264());
        assert_eq!(
            plan_camera(&c, same, &opts, &mut notes).key,
            "observation.images.front"
        );
    }

    #[test]
    fn depth_cameras_are_mapped_or_skipped_with_a_note() {
        let opts = LeRobotOptions::default();
        let c = CameraConfig {
            spec: CameraSpec {
                name: "depth".into(),
                kind: CameraKind::Depth,
                width_px: 8,
                height_px: 6,
                depth_range_mm: None,
            },
            profile: CodecProfile::depth(),
        };
        let mut notes = Vec::new();
        let skipped = plan_camera(&c, CameraFacts::DepthWithoutEncoder, &opts, &mut notes);
        assert_eq!(skipped.mode, CameraMode::Skip);
        assert_eq!(notes.len(), 1);
        assert!(notes[0].placement.contains("not exported"), "{notes:?}");
        notes.clear();
        let f = CameraFacts::Depth {
            code_range: (100, 4000),
        };
        let mapped = plan_camera(&c, f, &opts, &mut notes);
        let step = c.profile.depth_step_mm.unwrap();
        assert_eq!(
            mapped.mode,
            CameraMode::Depth(DepthMapping::for_range(step, 100, 4000))
        );
        assert_eq!(notes.len(), 1);
        assert!(
            notes[0].placement.contains("lossless HEVC gray12le"),
            "{notes:?}"
        );
    }

    #[test]
    fn the_frame_schema_has_a_sim_state_column_only_when_there_is_one() {
        let names = |s: &SchemaRef| -> Vec<String> {
            s.fields().iter().map(|f| f.name().clone()).collect()
        };
        let without = frame_schema(4, 2, 0);
        assert_eq!(without.fields().len(), 14);
        assert!(!names(&without).contains(&HBL_SIM.to_string()));
        let with = frame_schema(4, 1, 3);
        assert_eq!(names(&with).last().map(String::as_str), Some(HBL_SIM));
        // A one-dimensional feature is a plain column, not a list.
        assert_eq!(
            with.field_with_name(ACTION).unwrap().data_type(),
            &DataType::Float32
        );
        assert_eq!(base_notes("live", 0).len() + 1, base_notes("live", 3).len());
    }
}
