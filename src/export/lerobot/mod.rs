//! LeRobot v3.0 export and import.
//!
//! Export writes `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`,
//! `meta/episodes/chunk-000/file-000.parquet`, `data/chunk-XXX/file-XXX.parquet` (many episodes
//! per file, one row group per episode) and `videos/observation.images.<camera>/chunk-XXX/
//! file-XXX.mp4` (episodes concatenated by copying packets when the stored codec — H.264 or
//! AV1 — allows, else re-encoded to H.264; depth cameras as lossless 12-bit HEVC depth maps, see
//! `depth`). Each episode of `T` steps becomes `T + 1` LeRobot frames, so frame
//! counts and timestamps (`frame_index / fps`) agree with the store; what LeRobot has no place
//! for goes into declared extra columns and a sidecar (`meta/hbl/manifest.json`), listed in
//! the summary's `unmapped`.
//!
//! Import reads a v3.0 dataset — one hbl wrote (restored exactly from the sidecar and extra
//! columns) or one it did not (a new spec: continuous actions binned, the final observation
//! repeated, LeRobot's own columns kept as simulator-state fields; depth maps through LeRobot's
//! own dequantisation) — checking every data file and video against the episodes table before
//! the output is created.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array,
    Int64Array, LargeListArray, ListArray, RecordBatch, StringArray, UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::bitstream;
use super::depth::{self, DepthMapping, DepthVideoReader, DepthVideoWriter, LeRobotDepth};
use super::remux::RemuxWriter;
use super::{ExportError, FieldNote, Result};
use crate::spec::{ActionDim, ActionSpec, CameraKind, CameraSpec, DType, EnvSpec, FieldSpec};
use crate::store::video::{CodecProfile, Container, VideoCodec, VideoReader, VideoWriter};
use crate::store::{
    CameraConfig, CommitRecord, Dataset, DatasetConfig, DatasetWriter, EpisodeMeta, FeatureStats,
    Frame, Manifest, RewardVersion, Shard, StepInput,
};

pub const CODEBASE_VERSION: &str = "v3.0";
pub const SIDECAR: &str = "meta/hbl/manifest.json";
const CHUNKS_SIZE: u64 = 1000;
const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
const EPISODES_PATH: &str = "meta/episodes/chunk-000/file-000.parquet";

const OBS_STATE: &str = "observation.state";
const ACTION: &str = "action";
const REWARD: &str = "next.reward";
const DONE: &str = "next.done";
const TRUNCATED: &str = "next.truncated";
const HBL_EPISODE_ID: &str = "hbl.episode_id";
const HBL_ACTION_INDEX: &str = "hbl.action_index";
const HBL_REWARD: &str = "hbl.reward";
const HBL_FINAL: &str = "hbl.is_final_observation";
const HBL_SIM: &str = "hbl.sim_state";

/// What to export.
#[derive(Debug, Clone)]
pub struct LeRobotOptions {
    /// Reward version for `next.reward`; the live version when `None`.
    pub reward_version: Option<String>,
    /// Only these episode ids (all when `None`).
    pub episodes: Option<Vec<u64>>,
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

/// The sidecar: what an hbl import needs to restore the dataset exactly.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Sidecar {
    hbl_version: String,
    reward_version: String,
    manifest: Manifest,
    episodes: Vec<SidecarEpisode>,
    /// Per depth camera: how the 12-bit values of its video map back to stored codes.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    depth: BTreeMap<String, DepthMapping>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct SidecarEpisode {
    episode_index: u64,
    episode_id: u64,
    seed: u64,
    policy: String,
    length: u32,
    terminated: bool,
    truncated: bool,
    success: bool,
    returns: BTreeMap<String, f64>,
}

fn chunk_file(n: u64) -> (u64, u64) {
    (n / CHUNKS_SIZE, n % CHUNKS_SIZE)
}

fn fill_path(template: &str, key: &str, chunk: u64, file: u64) -> String {
    template
        .replace("{video_key}", key)
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"))
}

fn parquet_props() -> Result<WriterProperties> {
    let level = ZstdLevel::try_new(3).map_err(|e| ExportError::Plan(format!("zstd level: {e}")))?;
    Ok(WriterProperties::builder()
        .set_compression(Compression::ZSTD(level))
        .set_created_by(format!("hbl {}", env!("CARGO_PKG_VERSION")))
        .build())
}

fn write_parquet(path: &Path, batch: &RecordBatch, metadata: &[(&str, String)]) -> Result<()> {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent)
            .map_err(|e| ExportError::io("creating a directory", parent, e))?;
    }
    let file =
        fs::File::create(path).map_err(|e| ExportError::io("creating a Parquet file", path, e))?;
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(parquet_props()?))
        .map_err(|e| ExportError::parquet(path, e))?;
    for (k, v) in metadata {
        w.append_key_value_metadata(parquet::file::metadata::KeyValue::new(
            k.to_string(),
            v.clone(),
        ));
    }
    w.write(batch).map_err(|e| ExportError::parquet(path, e))?;
    w.close().map_err(|e| ExportError::parquet(path, e))?;
    Ok(())
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent)
            .map_err(|e| ExportError::io("creating a directory", parent, e))?;
    }
    let bytes =
        serde_json::to_vec_pretty(value).map_err(|e| ExportError::bad(path, e.to_string()))?;
    fs::write(path, bytes).map_err(|e| ExportError::io("writing a JSON file", path, e))
}

fn item(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("item", dt, true))
}

/// LeRobot reads a feature of shape `[1]` as a scalar column, any other as a fixed-size list.
fn vec_type(dt: DataType, width: usize) -> DataType {
    if width == 1 {
        dt
    } else {
        DataType::FixedSizeList(item(dt), width as i32)
    }
}

/// A column of `width` values per row: the values themselves when `width` is 1 (LeRobot reads
/// a 1-dimensional feature as a plain number), else a fixed-size list.
fn fixed_list(values: ArrayRef, width: usize) -> Result<ArrayRef> {
    if width == 1 {
        return Ok(values);
    }
    let dt = values.data_type().clone();
    Ok(Arc::new(
        FixedSizeListArray::try_new(item(dt), width as i32, values, None)
            .map_err(|e| ExportError::Plan(format!("building a list column: {e}")))?,
    ))
}

/// Per-dimension statistics of a vector feature.
#[derive(Debug, Clone, Default)]
struct VecStats(Vec<FeatureStats>);

impl VecStats {
    fn push(&mut self, v: &[f64]) {
        if self.0.len() < v.len() {
            self.0.resize(v.len(), FeatureStats::default());
        }
        for (s, &x) in self.0.iter_mut().zip(v) {
            s.push(x);
        }
    }

    fn merge(&mut self, other: &VecStats) {
        if self.0.len() < other.0.len() {
            self.0.resize(other.0.len(), FeatureStats::default());
        }
        for (s, o) in self.0.iter_mut().zip(&other.0) {
            s.merge(o);
        }
    }

    fn count(&self) -> u64 {
        self.0.first().map_or(0, |s| s.count)
    }

    fn to_json(&self) -> Value {
        let f = |g: &dyn Fn(&FeatureStats) -> f64| -> Vec<f64> { self.0.iter().map(g).collect() };
        json!({
            "min": f(&|s| s.min),
            "max": f(&|s| s.max),
            "mean": f(&|s| s.mean),
            "std": f(&|s| s.std()),
            "count": [self.count()],
        })
    }

    /// Image statistics in LeRobot's per-channel `[C, 1, 1]` layout.
    fn to_image_json(&self) -> Value {
        let f = |g: &dyn Fn(&FeatureStats) -> f64| -> Vec<Vec<Vec<f64>>> {
            self.0.iter().map(|s| vec![vec![g(s)]]).collect()
        };
        json!({
            "min": f(&|s| s.min),
            "max": f(&|s| s.max),
            "mean": f(&|s| s.mean),
            "std": f(&|s| s.std()),
            "count": [self.count()],
        })
    }
}

fn feature(dtype: &str, shape: usize, names: Option<Vec<String>>) -> Value {
    json!({"dtype": dtype, "shape": [shape], "names": names})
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
    super::require_verified(src)?;
    let ds = Dataset::open(src)?;
    let m = ds.manifest().clone();
    let episodes = super::select_episodes(&ds, opts.episodes.as_deref())?;
    if episodes.is_empty() {
        return Err(ExportError::Plan(format!(
            "{} has no episodes to export",
            src.display()
        )));
    }
    let reward = opts
        .reward_version
        .clone()
        .unwrap_or_else(|| m.live_reward.clone());
    if let Some(e) = episodes.iter().find(|e| !e.returns.contains_key(&reward)) {
        return Err(ExportError::Plan(format!(
            "reward version {reward:?} is missing from episode {} (it has: {}); hint: run hbl reshape, or pick --reward from those",
            e.episode_id,
            e.returns.keys().cloned().collect::<Vec<_>>().join(", ")
        )));
    }
    let (num, den) = m.fps;
    if den == 0 || num % den != 0 {
        return Err(ExportError::Plan(format!(
            "LeRobot needs an integer frame rate; this dataset has {num}/{den} fps"
        )));
    }
    let fps = num / den;
    let created = super::create_output_dir(out)?;
    let result = export_into(&ds, &episodes, &reward, fps, out, opts);
    match result {
        Ok(mut summary) => {
            summary.elapsed_s = started.elapsed().as_secs_f64();
            Ok(summary)
        }
        Err(e) => {
            super::clean_output_dir(out, created);
            Err(e)
        }
    }
}

fn export_into(
    ds: &Dataset,
    episodes: &[CommitRecord],
    reward: &str,
    fps: u32,
    out: &Path,
    opts: &LeRobotOptions,
) -> Result<LeRobotSummary> {
    let m = ds.manifest();
    let env = &m.env;
    let (s, a, w) = (
        env.state_dim as usize,
        env.action.dim(),
        env.sim_state_len(),
    );
    let task = opts.task.clone().unwrap_or_else(|| env.name.clone());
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
    // Cameras: remux where every episode's stream can be copied, else re-encode; depth as
    // lossless 12-bit HEVC over the range the data spans (skipped without libx265).
    let mut cameras: Vec<CameraOut> = Vec::new();
    let mut camera_reports = Vec::new();
    let ids: Vec<u64> = episodes.iter().map(|e| e.episode_id).collect();
    for c in &m.cameras {
        let key = format!("observation.images.{}", c.spec.name);
        let mut mapping = None;
        if c.spec.kind == CameraKind::Depth {
            if !depth::encoder_available() {
                tracing::warn!(camera = %c.spec.name, "no libx265 in this FFmpeg: depth camera not exported");
                camera_reports.push(CameraExport {
                    camera: c.spec.name.clone(),
                    key: String::new(),
                    mode: "skipped".into(),
                    files: 0,
                    reason: format!(
                        "this FFmpeg has no {}, which LeRobot depth (HEVC gray12le) needs; install an FFmpeg built with libx265",
                        depth::ENCODER
                    ),
                });
                unmapped.push(FieldNote {
                    field: format!("depth camera {}", c.spec.name),
                    placement: format!("not exported (no {} encoder)", depth::ENCODER),
                });
                continue;
            }
            let step = c
                .profile
                .depth_step_mm
                .unwrap_or(crate::store::video::DEFAULT_DEPTH_STEP_MM);
            let (lo, hi) = depth::code_range(ds, &ids, &c.spec.name)?;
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
            mapping = Some(dm);
        }
        let copyable = mapping.is_none()
            && !opts.force_reencode
            && c.profile.container == Container::Mp4
            && matches!(c.profile.codec, VideoCodec::H264 | VideoCodec::Av1)
            && same_codec_config(ds, episodes, c)?;
        cameras.push(CameraOut {
            name: c.spec.name.clone(),
            key,
            spec: c.spec.clone(),
            remux: copyable,
            file_index: 0,
            files: 0,
            sink: None,
            offset_frames: 0,
            stats: VecStats::default(),
            depth: mapping,
            file_ids: Vec::new(),
        });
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
    let schema: SchemaRef = Arc::new(Schema::new(fields));

    let mut data_writer: Option<(ArrowWriter<fs::File>, PathBuf)> = None;
    let mut data_file_index = 0u64;
    let mut data_files = 0usize;
    let mut global_index = 0u64;
    let mut ep_rows: Vec<EpisodeRow> = Vec::with_capacity(episodes.len());
    let mut stats: BTreeMap<&'static str, VecStats> = BTreeMap::new();
    let mut sidecar_eps = Vec::with_capacity(episodes.len());
    let spf = f64::from(1u32) / f64::from(fps);
    let stats_every = episodes.len().div_ceil(100).max(1);

    for (pos, record) in episodes.iter().enumerate() {
        let id = record.episode_id;
        let cols = ds.read_step_columns(id)?;
        let rewards = ds.read_rewards(id, reward)?;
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
        let batch = RecordBatch::try_new(schema.clone(), columns)
            .map_err(|e| ExportError::Plan(format!("building the frame table: {e}")))?;
        // Data file: one row group per episode, a new file past the size cap.
        if data_writer.is_none() {
            let (c, f) = chunk_file(data_file_index);
            let path = out.join(fill_path(DATA_PATH, "", c, f));
            if let Some(parent) = path.parent() {
                fs::create_dir_all(parent)
                    .map_err(|e| ExportError::io("creating a directory", parent, e))?;
            }
            let file = fs::File::create(&path)
                .map_err(|e| ExportError::io("creating a data file", &path, e))?;
            let writer = ArrowWriter::try_new(file, schema.clone(), Some(parquet_props()?))
                .map_err(|e| ExportError::parquet(&path, e))?;
            data_writer = Some((writer, path));
            data_files += 1;
        }
        let (data_chunk, data_file) = chunk_file(data_file_index);
        if let Some((writer, path)) = data_writer.as_mut() {
            writer
                .write(&batch)
                .map_err(|e| ExportError::parquet(&*path, e))?;
            writer
                .flush()
                .map_err(|e| ExportError::parquet(&*path, e))?;
            if writer.bytes_written() as u64 >= opts.data_file_bytes {
                if let Some((writer, path)) = data_writer.take() {
                    writer.close().map_err(|e| ExportError::parquet(&path, e))?;
                }
                data_file_index += 1;
            }
        }
        // Videos.
        let mut video_refs = Vec::with_capacity(cameras.len());
        for cam in cameras.iter_mut() {
            let cfg = ds.camera(&cam.name)?.clone();
            if cam.sink.is_none() {
                let path = cam.path(out);
                if let Some(parent) = path.parent() {
                    fs::create_dir_all(parent)
                        .map_err(|e| ExportError::io("creating a directory", parent, e))?;
                }
                cam.sink = Some(if cam.depth.is_some() {
                    Sink::Depth(
                        DepthVideoWriter::create(
                            &path,
                            cam.spec.width_px,
                            cam.spec.height_px,
                            (fps, 1),
                        )?,
                        path,
                    )
                } else if cam.remux {
                    Sink::Remux(RemuxWriter::new(&path, (fps, 1)))
                } else {
                    Sink::Encode(
                        VideoWriter::create(&path, &cam.spec, &CodecProfile::h264(), (fps, 1))?,
                        path,
                    )
                });
                cam.offset_frames = 0;
                cam.files += 1;
            }
            let from = cam.offset_frames;
            let mut buf = vec![0u8; cam.spec.frame_bytes()];
            // Image statistics from three frames of at most ~100 episodes spread over the
            // export (LeRobot samples too; opening a decoder per episode is most of the cost).
            let picks = [0usize, t / 2, t];
            if cam.depth.is_none() && pos % stats_every == 0 {
                let mut reader = ds.frames(id, &cam.name)?;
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
                    cam.stats.merge(&VecStats(per_channel.to_vec()));
                }
            }
            let copied = match cam.sink.as_mut() {
                Some(Sink::Depth(writer, path)) => {
                    let mapping = cam.depth.ok_or_else(|| {
                        ExportError::bad(&*path, "depth camera without a depth mapping")
                    })?;
                    let mut values =
                        vec![0u16; cam.spec.width_px as usize * cam.spec.height_px as usize];
                    // Depth statistics in millimetres (of what the video gives back).
                    let mut mm = FeatureStats::default();
                    let n = depth::for_each_code_frame(ds, id, &cam.name, |k, codes| {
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
                    cam.stats.merge(&VecStats(vec![mm]));
                    cam.file_ids.push(id);
                    n as u64
                }
                Some(Sink::Remux(r)) => {
                    let name =
                        crate::store::manifest::video_file(&cam.name, cfg.profile.file_extension());
                    r.append(&ds.episode_dir(id).join(name))?
                }
                Some(Sink::Encode(writer, _)) => {
                    let mut reader = ds.frames(id, &cam.name)?;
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
                        cam.name
                    ),
                ));
            }
            cam.offset_frames += copied;
            let (vc, vf) = chunk_file(cam.file_index);
            video_refs.push((
                cam.key.clone(),
                vc,
                vf,
                from as f64 / f64::from(fps),
                cam.offset_frames as f64 / f64::from(fps),
            ));
            if cam.bytes() >= opts.video_file_bytes {
                cam.close(ds)?;
                cam.file_index += 1;
            }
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
    if let Some((writer, path)) = data_writer.take() {
        writer.close().map_err(|e| ExportError::parquet(&path, e))?;
    }
    for cam in cameras.iter_mut() {
        cam.close(ds)?;
    }

    // meta/episodes, meta/tasks, meta/stats.json, meta/info.json, the sidecar.
    write_episodes_table(&out.join(EPISODES_PATH), &ep_rows, &cameras, &task)?;
    write_tasks(&out.join("meta/tasks.parquet"), &[task.clone()])?;
    let mut stats_json = serde_json::Map::new();
    for (k, v) in &stats {
        stats_json.insert((*k).to_string(), v.to_json());
    }
    for cam in &cameras {
        stats_json.insert(cam.key.clone(), cam.stats.to_image_json());
    }
    write_json(&out.join("meta/stats.json"), &Value::Object(stats_json))?;

    let mut features = serde_json::Map::new();
    for cam in &cameras {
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
    features.insert(OBS_STATE.into(), feature("float32", s, Some(state_names)));
    features.insert(ACTION.into(), feature("float32", a, Some(action_names)));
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
        features.insert(HBL_SIM.into(), feature("float64", w, Some(sim_names)));
    }
    let info = json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": env.name,
        "total_episodes": episodes.len(),
        "total_frames": global_index,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": opts.data_file_bytes / (1 << 20),
        "video_files_size_in_mb": opts.video_file_bytes / (1 << 20),
        "fps": fps,
        "splits": {"train": format!("0:{}", episodes.len())},
        "data_path": DATA_PATH,
        "video_path": if cameras.is_empty() { Value::Null } else { Value::String(VIDEO_PATH.into()) },
        "features": features,
    });
    write_json(&out.join("meta/info.json"), &info)?;
    let sidecar = Sidecar {
        hbl_version: env!("CARGO_PKG_VERSION").into(),
        reward_version: reward.to_string(),
        manifest: m.clone(),
        episodes: sidecar_eps,
        depth: cameras
            .iter()
            .filter_map(|c| c.depth.map(|d| (c.name.clone(), d)))
            .collect(),
    };
    write_json(&out.join(SIDECAR), &sidecar)?;

    for cam in &cameras {
        if let Some(dm) = &cam.depth {
            camera_reports.push(CameraExport {
                camera: cam.name.clone(),
                key: cam.key.clone(),
                mode: "depth".into(),
                files: cam.files,
                reason: format!(
                    "12-bit HEVC gray12le, lossless ({}, every frame intra, decoded back and checked); depth {}",
                    depth::ENCODER,
                    dm.precision()
                ),
            });
            continue;
        }
        camera_reports.push(CameraExport {
            camera: cam.name.clone(),
            key: cam.key.clone(),
            mode: if cam.remux { "remux" } else { "reencode" }.into(),
            files: cam.files,
            reason: if cam.remux {
                "packets copied, timestamps rewritten".into()
            } else {
                "stored stream cannot be copied into MP4 as is (codec or differing configurations): re-encoded to H.264".into()
            },
        });
    }
    let bytes = dir_size(out);
    Ok(LeRobotSummary {
        out: out.to_path_buf(),
        episodes: episodes.len(),
        frames: global_index,
        steps: episodes.iter().map(|e| u64::from(e.length)).sum(),
        fps,
        reward_version: reward.to_string(),
        data_files,
        cameras: camera_reports,
        unmapped,
        bytes,
        elapsed_s: 0.0,
    })
}

/// The `info.json` feature of a depth camera, in LeRobot's depth convention
/// (`lerobot.configs.video.DepthEncoderConfig`): 12-bit values, linear between
/// `video.depth_min` and `video.depth_max` metres, plus hbl's exact mapping.
fn depth_feature(spec: &CameraSpec, dm: &DepthMapping, fps: u32) -> Value {
    json!({
        "dtype": "video",
        "shape": [spec.height_px, spec.width_px, 1],
        "names": ["height", "width", "channels"],
        "info": {
            "video.height": spec.height_px,
            "video.width": spec.width_px,
            "video.codec": "hevc",
            "video.pix_fmt": depth::PIX_FMT,
            "video.is_depth_map": true,
            "is_depth_map": true,
            "video.fps": fps,
            "video.channels": 1,
            "has_audio": false,
            "video.g": 1,
            "video.crf": null,
            "video.preset": "fast",
            "video.extra_options": {"x265-params": DepthVideoWriter::X265_PARAMS},
            "video.lossless": true,
            "video.depth_min": dm.depth_min_m(),
            "video.depth_max": dm.depth_max_m(),
            "video.shift": 0.0,
            "video.use_log": false,
            "video.quant_bits": 12,
            "video.qmax": depth::QMAX,
            "depth_unit": "mm",
            "hbl.depth_step_mm": dm.step_mm,
            "hbl.depth_min_code": dm.min_code,
            "hbl.depth_codes_per_value": dm.codes_per_value,
            "hbl.depth_quantum_mm": dm.quantum_mm(),
            "hbl.depth_max_error_mm": dm.max_error_mm(),
        },
    })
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

struct EpisodeRow {
    index: u64,
    length: u64,
    data: (u64, u64),
    from: u64,
    to: u64,
    /// (key, chunk, file, from_timestamp, to_timestamp)
    videos: Vec<(String, u64, u64, f64, f64)>,
    episode_id: u64,
    stats: BTreeMap<&'static str, VecStats>,
}

fn write_episodes_table(
    path: &Path,
    rows: &[EpisodeRow],
    cameras: &[CameraOut],
    task: &str,
) -> Result<()> {
    let i64col = |f: &dyn Fn(&EpisodeRow) -> u64| -> ArrayRef {
        Arc::new(Int64Array::from(
            rows.iter().map(|r| f(r) as i64).collect::<Vec<_>>(),
        ))
    };
    let mut fields = Vec::new();
    let mut cols: Vec<ArrayRef> = Vec::new();
    let mut push = |name: String, dt: DataType, col: ArrayRef| {
        fields.push(Field::new(name, dt, true));
        cols.push(col);
    };
    push(
        "episode_index".into(),
        DataType::Int64,
        i64col(&|r| r.index),
    );
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for _ in rows {
        tasks.values().append_value(task);
        tasks.append(true);
    }
    let tasks = tasks.finish();
    push("tasks".into(), tasks.data_type().clone(), Arc::new(tasks));
    push("length".into(), DataType::Int64, i64col(&|r| r.length));
    push(
        "data/chunk_index".into(),
        DataType::Int64,
        i64col(&|r| r.data.0),
    );
    push(
        "data/file_index".into(),
        DataType::Int64,
        i64col(&|r| r.data.1),
    );
    push(
        "dataset_from_index".into(),
        DataType::Int64,
        i64col(&|r| r.from),
    );
    push(
        "dataset_to_index".into(),
        DataType::Int64,
        i64col(&|r| r.to),
    );
    for (ci, cam) in cameras.iter().enumerate() {
        let k = &cam.key;
        push(
            format!("videos/{k}/chunk_index"),
            DataType::Int64,
            i64col(&|r| r.videos[ci].1),
        );
        push(
            format!("videos/{k}/file_index"),
            DataType::Int64,
            i64col(&|r| r.videos[ci].2),
        );
        push(
            format!("videos/{k}/from_timestamp"),
            DataType::Float64,
            Arc::new(Float64Array::from(
                rows.iter().map(|r| r.videos[ci].3).collect::<Vec<_>>(),
            )),
        );
        push(
            format!("videos/{k}/to_timestamp"),
            DataType::Float64,
            Arc::new(Float64Array::from(
                rows.iter().map(|r| r.videos[ci].4).collect::<Vec<_>>(),
            )),
        );
    }
    push(
        "meta/episodes/chunk_index".into(),
        DataType::Int64,
        i64col(&|_| 0),
    );
    push(
        "meta/episodes/file_index".into(),
        DataType::Int64,
        i64col(&|_| 0),
    );
    push(
        HBL_EPISODE_ID.replace('.', "/"),
        DataType::Int64,
        i64col(&|r| r.episode_id),
    );
    let keys: Vec<&'static str> = rows
        .first()
        .map(|r| r.stats.keys().copied().collect())
        .unwrap_or_default();
    for key in keys {
        for stat in ["min", "max", "mean", "std"] {
            let mut b = ListBuilder::new(Float64Builder::new());
            for r in rows {
                if let Some(v) = r.stats.get(key) {
                    for s in &v.0 {
                        b.values().append_value(match stat {
                            "min" => s.min,
                            "max" => s.max,
                            "mean" => s.mean,
                            _ => s.std(),
                        });
                    }
                }
                b.append(true);
            }
            let arr = b.finish();
            push(
                format!("stats/{key}/{stat}"),
                arr.data_type().clone(),
                Arc::new(arr),
            );
        }
        let mut b = ListBuilder::new(Int64Builder::new());
        for r in rows {
            b.values()
                .append_value(r.stats.get(key).map_or(0, |v| v.count() as i64));
            b.append(true);
        }
        let arr = b.finish();
        push(
            format!("stats/{key}/count"),
            arr.data_type().clone(),
            Arc::new(arr),
        );
    }
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
        .map_err(|e| ExportError::parquet(path, e))?;
    write_parquet(path, &batch, &[])
}

/// `meta/tasks.parquet` as pandas writes it: a `task_index` column indexed by the task string.
fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
    let fields = vec![
        Field::new("task_index", DataType::Int64, true),
        Field::new("__index_level_0__", DataType::Utf8, true),
    ];
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "hbl", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    // pyarrow takes the pandas metadata from the Arrow schema stored in the file.
    let schema = Arc::new(Schema::new_with_metadata(
        fields,
        std::collections::HashMap::from([("pandas".to_string(), pandas.to_string())]),
    ));
    let batch = RecordBatch::try_new(
        schema,
        vec![
            Arc::new(Int64Array::from(
                (0..tasks.len() as i64).collect::<Vec<_>>(),
            )),
            Arc::new(StringArray::from(tasks.to_vec())),
        ],
    )
    .map_err(|e| ExportError::parquet(path, e))?;
    write_parquet(path, &batch, &[])
}

// ---------------------------------------------------------------------------------------------
// Import
// ---------------------------------------------------------------------------------------------

/// How to import.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Bins per action dimension for datasets with continuous actions (capped so the product
    /// fits in u32).
    pub action_bins: u32,
    /// How far (seconds) a video frame may be from the time a row asks for (LeRobot: 1e-4).
    pub tolerance_s: f64,
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            action_bins: 21,
            tolerance_s: 1e-4,
        }
    }
}

/// What an import did.
#[derive(Debug, Clone, Serialize)]
pub struct ImportSummary {
    pub out: PathBuf,
    /// `hbl` (restored from the sidecar) or `lerobot` (a dataset hbl did not write).
    pub source: String,
    pub episodes: usize,
    pub steps: u64,
    pub frames: u64,
    pub cameras: Vec<String>,
    /// How LeRobot fields were mapped and what was left out.
    pub notes: Vec<FieldNote>,
    pub elapsed_s: f64,
}

/// A column of a loaded data file, any numeric type, as f64 rows.
fn rows_f64(path: &Path, batches: &[RecordBatch], name: &str) -> Result<Option<Vec<Vec<f64>>>> {
    let mut out = Vec::new();
    let mut found = false;
    for b in batches {
        let Some(col) = b.column_by_name(name) else {
            continue;
        };
        found = true;
        for r in 0..col.len() {
            out.push(values_at(col, r).ok_or_else(|| {
                ExportError::bad(
                    path,
                    format!(
                        "column {name:?} has an unsupported type {:?}",
                        col.data_type()
                    ),
                )
            })?);
        }
    }
    Ok(found.then_some(out))
}

fn scalar_values(arr: &dyn Array, from: usize, len: usize) -> Option<Vec<f64>> {
    let any = arr.as_any();
    macro_rules! try_num {
        ($t:ty) => {
            if let Some(a) = any.downcast_ref::<$t>() {
                return Some((from..from + len).map(|i| a.value(i) as f64).collect());
            }
        };
    }
    try_num!(Float32Array);
    try_num!(Float64Array);
    try_num!(Int64Array);
    try_num!(Int32Array);
    try_num!(UInt32Array);
    try_num!(UInt64Array);
    if let Some(a) = any.downcast_ref::<BooleanArray>() {
        return Some(
            (from..from + len)
                .map(|i| if a.value(i) { 1.0 } else { 0.0 })
                .collect(),
        );
    }
    None
}

fn values_at(col: &ArrayRef, r: usize) -> Option<Vec<f64>> {
    if let Some(l) = col.as_any().downcast_ref::<FixedSizeListArray>() {
        let v = l.value(r);
        return scalar_values(v.as_ref(), 0, v.len());
    }
    if let Some(l) = col.as_any().downcast_ref::<ListArray>() {
        let v = l.value(r);
        return scalar_values(v.as_ref(), 0, v.len());
    }
    if let Some(l) = col.as_any().downcast_ref::<LargeListArray>() {
        let v = l.value(r);
        return scalar_values(v.as_ref(), 0, v.len());
    }
    scalar_values(col.as_ref(), r, 1)
}

fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>> {
    let file =
        fs::File::open(path).map_err(|e| ExportError::io("opening a Parquet file", path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| ExportError::parquet(path, e))?
        .with_batch_size(65536)
        .build()
        .map_err(|e| ExportError::parquet(path, e))?;
    let mut out = Vec::new();
    for b in reader {
        out.push(b.map_err(|e| ExportError::parquet(path, e))?);
    }
    Ok(out)
}

fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let chunks =
        fs::read_dir(dir).map_err(|e| ExportError::io("listing a LeRobot directory", dir, e))?;
    for c in chunks.flatten() {
        if c.path().is_dir() {
            for f in fs::read_dir(c.path())
                .map_err(|e| ExportError::io("listing a LeRobot directory", c.path(), e))?
                .flatten()
            {
                if f.path().extension().is_some_and(|e| e == "parquet") {
                    out.push(f.path());
                }
            }
        }
    }
    out.sort();
    Ok(out)
}

/// One LeRobot episode as the episodes table describes it.
#[derive(Debug, Clone)]
struct SrcEpisode {
    index: u64,
    length: u64,
    data_path: PathBuf,
    /// Per video key: (file, from_timestamp).
    videos: Vec<(PathBuf, f64, f64)>,
}

/// The rows of one episode, loaded.
struct SrcRows {
    state: Vec<Vec<f64>>,
    action: Vec<Vec<f64>>,
    reward: Option<Vec<f64>>,
    done: Option<Vec<f64>>,
    timestamp: Vec<f64>,
    index: Vec<f64>,
    extras: Vec<Vec<Vec<f64>>>,
    hbl_action_index: Option<Vec<f64>>,
    hbl_reward: Option<Vec<f64>>,
    hbl_sim: Option<Vec<Vec<f64>>>,
    hbl_final: Option<Vec<f64>>,
    hbl_id: Option<Vec<f64>>,
}

/// A loaded data file and the row ranges of its episodes.
struct DataCache {
    path: PathBuf,
    batches: Vec<RecordBatch>,
}

fn load_rows(cache: &mut Option<DataCache>, ep: &SrcEpisode, extras: &[String]) -> Result<SrcRows> {
    if cache.as_ref().is_none_or(|c| c.path != ep.data_path) {
        if !ep.data_path.exists() {
            return Err(ExportError::bad(
                &ep.data_path,
                format!("data file of episode {} is missing", ep.index),
            ));
        }
        *cache = Some(DataCache {
            path: ep.data_path.clone(),
            batches: read_parquet(&ep.data_path)?,
        });
    }
    let Some(c) = cache.as_ref() else {
        return Err(ExportError::bad(&ep.data_path, "data file not loaded"));
    };
    let path = &c.path;
    let need = |name: &str| -> Result<Vec<Vec<f64>>> {
        rows_f64(path, &c.batches, name)?
            .ok_or_else(|| ExportError::bad(path, format!("no column {name:?}")))
    };
    let episode_index = need("episode_index")?;
    let frame_index = need("frame_index")?;
    let mut rows: Vec<usize> = (0..episode_index.len())
        .filter(|&r| episode_index[r].first().copied() == Some(ep.index as f64))
        .collect();
    rows.sort_by(|&x, &y| {
        frame_index[x]
            .first()
            .partial_cmp(&frame_index[y].first())
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    if rows.len() as u64 != ep.length {
        return Err(ExportError::bad(
            path,
            format!(
                "episode {} has {} rows, the episodes table says {}",
                ep.index,
                rows.len(),
                ep.length
            ),
        ));
    }
    let pick =
        |all: Vec<Vec<f64>>| -> Vec<Vec<f64>> { rows.iter().map(|&r| all[r].clone()).collect() };
    let pick1 = |all: Vec<Vec<f64>>| -> Vec<f64> {
        rows.iter()
            .map(|&r| all[r].first().copied().unwrap_or(0.0))
            .collect()
    };
    let opt = |name: &str| -> Result<Option<Vec<Vec<f64>>>> { rows_f64(path, &c.batches, name) };
    Ok(SrcRows {
        state: pick(need(OBS_STATE)?),
        action: pick(need(ACTION)?),
        reward: opt(REWARD)?.map(pick1),
        done: opt(DONE)?.map(pick1),
        timestamp: pick1(need("timestamp")?),
        index: pick1(need("index")?),
        extras: extras
            .iter()
            .map(|n| need(n).map(pick))
            .collect::<Result<_>>()?,
        hbl_action_index: opt(HBL_ACTION_INDEX)?.map(pick1),
        hbl_reward: opt(HBL_REWARD)?.map(pick1),
        hbl_sim: opt(HBL_SIM)?.map(pick),
        hbl_final: opt(HBL_FINAL)?.map(pick1),
        hbl_id: opt(HBL_EPISODE_ID)?.map(pick1),
    })
}

/// An open video file of the source with its frame times in seconds.
struct SrcVideo {
    path: PathBuf,
    reader: SrcReader,
    index: Vec<crate::store::video::FrameIndexEntry>,
    times: Vec<f64>,
}

/// The decoder of a source video: RGB through the store's reader, depth as raw samples.
enum SrcReader {
    Rgb(VideoReader),
    Depth(DepthVideoReader),
}

/// How a depth feature's decoded values become millimetres.
#[derive(Debug, Clone, Copy)]
enum DepthDecode {
    /// Written by hbl: the sidecar's mapping gives the stored codes back.
    Hbl(DepthMapping),
    /// LeRobot's own quantisation, from the feature's `info`.
    LeRobot(LeRobotDepth),
}

impl DepthDecode {
    fn mm(&self, value: u16) -> f32 {
        match self {
            DepthDecode::Hbl(m) => m.mm(value),
            DepthDecode::LeRobot(l) => l.mm(value),
        }
    }

    /// The quantisation step of the imported depth camera: the original one for hbl data,
    /// else one whose 16-bit range reaches `depth_max`.
    fn step_mm(&self) -> f64 {
        match self {
            DepthDecode::Hbl(m) => m.step_mm,
            DepthDecode::LeRobot(l) => depth::step_for_max_mm(l.depth_max_m * 1000.0),
        }
    }

    fn describe(&self) -> String {
        match self {
            DepthDecode::Hbl(m) => format!(
                "hbl's 12-bit mapping from {SIDECAR}: stored codes of {} mm back {}",
                m.step_mm,
                m.precision()
            ),
            DepthDecode::LeRobot(l) => format!(
                "LeRobot's {} dequantisation over {}..{} m (shift {} m, qmax {}), stored as millimetres with a {} mm step",
                if l.use_log { "logarithmic" } else { "linear" },
                l.depth_min_m,
                l.depth_max_m,
                l.shift_m,
                l.qmax,
                self.step_mm()
            ),
        }
    }
}

fn open_video(path: &Path, spec: &CameraSpec) -> Result<SrcVideo> {
    if !path.exists() {
        return Err(ExportError::bad(path, "video file is missing"));
    }
    let index = crate::store::video::index_file(path)?;
    let reader = match spec.kind {
        CameraKind::Rgb => SrcReader::Rgb(VideoReader::open(path, spec)?),
        CameraKind::Depth => {
            SrcReader::Depth(DepthVideoReader::open(path, spec.width_px, spec.height_px)?)
        }
    };
    let (num, den) = match &reader {
        SrcReader::Rgb(r) => r.stream_time_base(),
        SrcReader::Depth(r) => r.stream_time_base(),
    };
    let times = index
        .iter()
        .map(|e| e.pts as f64 * f64::from(num) / f64::from(den))
        .collect();
    Ok(SrcVideo {
        path: path.to_path_buf(),
        reader,
        index,
        times,
    })
}

impl SrcVideo {
    /// The frame number whose time is within `tol` of `t`.
    fn frame_at(&self, t: f64, tol: f64) -> Result<u32> {
        let i = self.times.partition_point(|&x| x < t - tol);
        match self.times.get(i) {
            Some(&x) if (x - t).abs() <= tol => Ok(i as u32),
            other => Err(ExportError::bad(
                &self.path,
                format!(
                    "no frame at {t:.6} s (nearest {}); the video and the episodes table disagree",
                    other.map_or("none".to_string(), |x| format!("{x:.6} s"))
                ),
            )),
        }
    }

    fn frames_between(&self, from: f64, to: f64, tol: f64) -> usize {
        self.times
            .iter()
            .filter(|&&x| x >= from - tol && x < to - tol)
            .count()
    }
}

fn sanitize(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect();
    let s = s.trim_matches('_').to_string();
    if s.is_empty() { "x".into() } else { s }
}

fn feature_names(ft: &Value, n: usize, prefix: &str) -> Vec<String> {
    let list = match ft.get("names") {
        Some(Value::Array(a)) => a
            .iter()
            .filter_map(|v| v.as_str().map(str::to_string))
            .collect::<Vec<_>>(),
        Some(Value::Object(o)) => o
            .values()
            .filter_map(|v| v.as_array())
            .flatten()
            .filter_map(|v| v.as_str().map(str::to_string))
            .collect(),
        _ => vec![],
    };
    if list.len() == n {
        list
    } else {
        (0..n).map(|i| format!("{prefix}{i}")).collect()
    }
}

fn shape_len(ft: &Value) -> usize {
    ft.get("shape").and_then(|s| s.as_array()).map_or(1, |a| {
        a.iter().filter_map(|v| v.as_u64()).product::<u64>() as usize
    })
}

/// Imports the LeRobot v3.0 dataset at `src` into a new hbl dataset at `out`. Everything is
/// checked (every data file and video present, frame counts agreeing with the episodes table)
/// before `out` is created; on a later failure nothing is left at `out`.
pub fn import_lerobot(src: &Path, out: &Path, opts: &ImportOptions) -> Result<ImportSummary> {
    let started = Instant::now();
    let info_path = src.join("meta/info.json");
    let info_bytes = fs::read(&info_path)
        .map_err(|e| ExportError::io("reading LeRobot's info.json", &info_path, e))?;
    let info: Value = serde_json::from_slice(&info_bytes)
        .map_err(|e| ExportError::bad(&info_path, e.to_string()))?;
    let version = info
        .get("codebase_version")
        .and_then(|v| v.as_str())
        .unwrap_or("");
    if !version.starts_with("v3.") {
        return Err(ExportError::bad(
            &info_path,
            format!(
                "codebase_version {version:?}: only LeRobot v3.x datasets are read; hint: convert with LeRobot's convert_dataset_v21_to_v30"
            ),
        ));
    }
    let fps = info
        .get("fps")
        .and_then(|v| v.as_f64())
        .filter(|f| *f > 0.0 && f.fract() == 0.0)
        .ok_or_else(|| ExportError::bad(&info_path, "fps is not a positive integer"))?
        as u32;
    let features = info
        .get("features")
        .and_then(|v| v.as_object())
        .ok_or_else(|| ExportError::bad(&info_path, "no features"))?;
    for required in [OBS_STATE, ACTION] {
        if !features.contains_key(required) {
            return Err(ExportError::bad(
                &info_path,
                format!(
                    "feature {required:?} is missing; hbl needs a state vector and an action vector"
                ),
            ));
        }
    }
    let data_template = info
        .get("data_path")
        .and_then(|v| v.as_str())
        .unwrap_or(DATA_PATH)
        .to_string();
    let video_template = info
        .get("video_path")
        .and_then(|v| v.as_str())
        .unwrap_or(VIDEO_PATH)
        .to_string();
    let mut video_keys: Vec<String> = features
        .iter()
        .filter(|(_, f)| f.get("dtype").and_then(|d| d.as_str()) == Some("video"))
        .map(|(k, _)| k.clone())
        .collect();
    let sidecar: Option<Sidecar> = fs::read(src.join(SIDECAR))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .filter(|_| features.contains_key(HBL_FINAL));
    if let Some(sc) = &sidecar {
        // Frames are handed to the writer in the order of the dataset's cameras.
        video_keys.sort_by_key(|k| {
            sc.manifest
                .cameras
                .iter()
                .position(|c| format!("observation.images.{}", c.spec.name) == *k)
                .unwrap_or(usize::MAX)
        });
    }
    let mut notes = Vec::new();
    let known = [
        OBS_STATE,
        ACTION,
        REWARD,
        DONE,
        TRUNCATED,
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
        HBL_EPISODE_ID,
        HBL_ACTION_INDEX,
        HBL_REWARD,
        HBL_FINAL,
        HBL_SIM,
    ];
    let mut extras = Vec::new();
    for (k, f) in features {
        let dtype = f.get("dtype").and_then(|d| d.as_str()).unwrap_or("");
        if known.contains(&k.as_str()) || dtype == "video" {
            continue;
        }
        if matches!(dtype, "float32" | "float64" | "int64" | "int32" | "bool") && sidecar.is_none()
        {
            extras.push(k.clone());
        } else {
            notes.push(FieldNote {
                field: k.clone(),
                placement: format!("not imported (dtype {dtype})"),
            });
        }
    }

    // The episodes table.
    let ep_files = parquet_files(&src.join("meta/episodes"))?;
    if ep_files.is_empty() {
        return Err(ExportError::bad(
            src.join("meta/episodes"),
            "no episodes table",
        ));
    }
    let mut src_eps = Vec::new();
    for path in &ep_files {
        let batches = read_parquet(path)?;
        let col1 = |name: &str| -> Result<Vec<f64>> {
            Ok(rows_f64(path, &batches, name)?
                .ok_or_else(|| ExportError::bad(path, format!("no column {name:?}")))?
                .into_iter()
                .map(|v| v.first().copied().unwrap_or(0.0))
                .collect())
        };
        let idx = col1("episode_index")?;
        let len = col1("length")?;
        let dc = col1("data/chunk_index")?;
        let df = col1("data/file_index")?;
        let mut vids = Vec::new();
        for k in &video_keys {
            vids.push((
                col1(&format!("videos/{k}/chunk_index"))?,
                col1(&format!("videos/{k}/file_index"))?,
                col1(&format!("videos/{k}/from_timestamp"))?,
                col1(&format!("videos/{k}/to_timestamp"))?,
            ));
        }
        for r in 0..idx.len() {
            src_eps.push(SrcEpisode {
                index: idx[r] as u64,
                length: len[r] as u64,
                data_path: src.join(fill_path(&data_template, "", dc[r] as u64, df[r] as u64)),
                videos: video_keys
                    .iter()
                    .zip(&vids)
                    .map(|(k, (c, f, from, to))| {
                        (
                            src.join(fill_path(&video_template, k, c[r] as u64, f[r] as u64)),
                            from[r],
                            to[r],
                        )
                    })
                    .collect(),
            });
        }
    }
    src_eps.sort_by_key(|e| e.index);

    // Cameras (depth maps are features flagged `is_depth_map`).
    let mut cam_specs = Vec::new();
    let mut depth_decodes: Vec<Option<DepthDecode>> = Vec::new();
    for k in &video_keys {
        let f = &features[k];
        let vinfo = f
            .get("info")
            .or_else(|| f.get("video_info"))
            .cloned()
            .unwrap_or(Value::Null);
        let flag = |key: &str| vinfo.get(key).and_then(|v| v.as_bool()).unwrap_or(false);
        let is_depth = flag("is_depth_map") || flag("video.is_depth_map");
        let shape: Vec<u64> = f
            .get("shape")
            .and_then(|s| s.as_array())
            .map(|a| a.iter().filter_map(|v| v.as_u64()).collect())
            .unwrap_or_default();
        let names: Vec<&str> = f
            .get("names")
            .and_then(|s| s.as_array())
            .map(|a| a.iter().filter_map(|v| v.as_str()).collect())
            .unwrap_or_default();
        let channels_ok = |c: u64| c == 3 || (is_depth && c == 1);
        let (h, w) = match (shape.as_slice(), names.first().copied()) {
            ([c, h, w], Some("channels" | "channel")) if channels_ok(*c) => (*h, *w),
            ([h, w, c], _) if !is_depth || *c == 1 => (*h, *w),
            ([h, w], _) if is_depth => (*h, *w),
            _ => {
                return Err(ExportError::bad(
                    &info_path,
                    format!(
                        "video feature {k:?} has shape {shape:?}, expected [height, width, 3] (or [height, width, 1] for a depth map)"
                    ),
                ));
            }
        };
        let name = sanitize(k.strip_prefix("observation.images.").unwrap_or(k));
        let spec = if is_depth {
            CameraSpec {
                kind: CameraKind::Depth,
                ..CameraSpec::rgb(&name, w as u32, h as u32)
            }
        } else {
            CameraSpec::rgb(&name, w as u32, h as u32)
        };
        spec.validate()
            .map_err(|m| ExportError::bad(&info_path, format!("video feature {k:?}: {m}")))?;
        let decode = if is_depth {
            let hbl = sidecar.as_ref().and_then(|sc| sc.depth.get(&name).copied());
            let decode = match hbl {
                Some(m) => DepthDecode::Hbl(m),
                None => {
                    let l = LeRobotDepth::from_info(&vinfo);
                    l.validate().map_err(|m| {
                        ExportError::bad(&info_path, format!("depth feature {k:?}: {m}"))
                    })?;
                    DepthDecode::LeRobot(l)
                }
            };
            notes.push(FieldNote {
                field: format!("depth map {k}"),
                placement: format!("depth camera {name}: {}", decode.describe()),
            });
            Some(decode)
        } else {
            None
        };
        cam_specs.push(spec);
        depth_decodes.push(decode);
    }
    let profile_of = |spec: &CameraSpec, decode: &Option<DepthDecode>| match decode {
        Some(d) if spec.kind == CameraKind::Depth => CodecProfile::depth_with_step(d.step_mm()),
        _ => CodecProfile::h264(),
    };

    // Pre-pass: every file present, every episode's rows and frames where the table says.
    let mut videos: BTreeMap<PathBuf, SrcVideo> = BTreeMap::new();
    let mut cache: Option<DataCache> = None;
    let a_dim = shape_len(&features[ACTION]);
    let s_dim = shape_len(&features[OBS_STATE]);
    let mut a_min = vec![f64::INFINITY; a_dim];
    let mut a_max = vec![f64::NEG_INFINITY; a_dim];
    let mut max_len = 1u64;
    for ep in &src_eps {
        if ep.length == 0 {
            return Err(ExportError::bad(
                &ep.data_path,
                format!("episode {} has no frames", ep.index),
            ));
        }
        let rows = load_rows(&mut cache, ep, &extras)?;
        for (r, (s, a)) in rows.state.iter().zip(&rows.action).enumerate() {
            if s.len() != s_dim || a.len() != a_dim {
                return Err(ExportError::bad(
                    &ep.data_path,
                    format!(
                        "episode {} frame {r}: state/action length differs from info.json",
                        ep.index
                    ),
                ));
            }
            for (i, &v) in a.iter().enumerate() {
                a_min[i] = a_min[i].min(v);
                a_max[i] = a_max[i].max(v);
            }
        }
        max_len = max_len.max(ep.length);
        for ((path, from, to), spec) in ep.videos.iter().zip(&cam_specs) {
            if !videos.contains_key(path) {
                videos.insert(
                    path.clone(),
                    open_video(path, spec).map_err(|e| match e {
                        ExportError::BadInput { path, message } => {
                            ExportError::bad(path, format!("episode {}: {message}", ep.index))
                        }
                        other => other,
                    })?,
                );
            }
            let v = &videos[path];
            let n = v.frames_between(*from, *to, opts.tolerance_s);
            if n as u64 != ep.length {
                return Err(ExportError::bad(
                    path,
                    format!(
                        "episode {} has {} frames but {n} video frames between {from:.4} s and {to:.4} s (camera {})",
                        ep.index, ep.length, spec.name
                    ),
                ));
            }
            for &t in &rows.timestamp {
                v.frame_at(from + t, opts.tolerance_s)?;
            }
        }
    }

    // The spec of the new dataset.
    let (config, source) = match &sidecar {
        Some(sc) => {
            let mut cams: Vec<CameraConfig> = sc
                .manifest
                .cameras
                .iter()
                .filter(|c| cam_specs.iter().any(|s| s.name == c.spec.name))
                .cloned()
                .collect();
            if cams.len() != cam_specs.len()
                || cams.iter().zip(&cam_specs).any(|(c, s)| {
                    (&c.spec.name, c.spec.kind, c.spec.width_px, c.spec.height_px)
                        != (&s.name, s.kind, s.width_px, s.height_px)
                })
            {
                cams = cam_specs
                    .iter()
                    .zip(&depth_decodes)
                    .map(|(s, d)| CameraConfig {
                        spec: s.clone(),
                        profile: profile_of(s, d),
                    })
                    .collect();
            }
            let live = sc
                .manifest
                .reward_versions
                .iter()
                .find(|v| v.name == sc.reward_version)
                .cloned()
                .unwrap_or_else(|| {
                    RewardVersion::new(&sc.reward_version, "lerobot/next.reward", json!({}))
                });
            notes.push(FieldNote {
                field: "environment spec, ids, seeds, policies, flags".into(),
                placement: format!("restored from {SIDECAR}"),
            });
            notes.push(FieldNote {
                field: format!("reward {}", sc.reward_version),
                placement: "the live reward version of the new dataset".into(),
            });
            (
                DatasetConfig {
                    env: sc.manifest.env.clone(),
                    cameras: cams,
                    fps: sc.manifest.fps,
                    shard: Shard::default(),
                    live_reward: live,
                },
                "hbl",
            )
        }
        None => {
            let max_bins = max_bins_for(a_dim);
            let bins = opts.action_bins.clamp(1, max_bins.max(1));
            if bins < opts.action_bins {
                tracing::warn!(
                    requested = opts.action_bins,
                    used = bins,
                    dims = a_dim,
                    "fewer action bins so the discrete action count fits in 32 bits"
                );
            }
            let names = feature_names(&features[ACTION], a_dim, "a");
            let dims = (0..a_dim)
                .map(|i| ActionDim {
                    name: names[i].clone(),
                    bins,
                    low: a_min[i].min(a_max[i]),
                    high: a_max[i].max(a_min[i]),
                })
                .collect();
            let mut sim_fields = vec![
                FieldSpec::new("lerobot_index", DType::F64, 1),
                FieldSpec::new("lerobot_timestamp_s", DType::F64, 1),
                FieldSpec::new("lerobot_repeated", DType::Bool, 1),
            ];
            for k in &extras {
                let name = sanitize(k);
                sim_fields.push(FieldSpec::new(
                    &name,
                    DType::F64,
                    shape_len(&features[k]).max(1) as u32,
                ));
                notes.push(FieldNote {
                    field: k.clone(),
                    placement: format!("sim_state.{name} (f64)"),
                });
            }
            let robot = info
                .get("robot_type")
                .and_then(|v| v.as_str())
                .filter(|s| !s.is_empty())
                .map(str::to_string);
            let dirname = src
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "dataset".into());
            let env = EnvSpec {
                name: format!("lerobot:{}", robot.unwrap_or(dirname)),
                version: 1,
                state_dim: s_dim as u32,
                state_names: feature_names(&features[OBS_STATE], s_dim, "s"),
                action: ActionSpec { dims },
                control_period_ns: 1_000_000_000 / u64::from(fps),
                max_steps: u32::try_from(max_len).unwrap_or(u32::MAX),
                sim_state_fields: sim_fields,
            };
            env.validate()
                .map_err(|m| ExportError::bad(&info_path, m))?;
            notes.push(FieldNote { field: "action (continuous)".into(), placement: format!("stored exactly; action_index = nearest of {bins} bins per dimension over the data's range") });
            notes.push(FieldNote { field: "final observation".into(), placement: "LeRobot stores none: the last frame is repeated (sim_state.lerobot_repeated = true)".into() });
            notes.push(FieldNote {
                field: "next.done".into(),
                placement: "terminated when the last frame's next.done is true, else truncated"
                    .into(),
            });
            notes.push(FieldNote {
                field: "index, timestamp".into(),
                placement: "sim_state.lerobot_index, sim_state.lerobot_timestamp_s".into(),
            });
            let cams = cam_specs
                .iter()
                .zip(&depth_decodes)
                .map(|(s, d)| CameraConfig {
                    spec: s.clone(),
                    profile: profile_of(s, d),
                })
                .collect();
            let live = RewardVersion::new("lerobot", "lerobot/next.reward", json!({}));
            (
                DatasetConfig {
                    env,
                    cameras: cams,
                    fps: (fps, 1),
                    shard: Shard::default(),
                    live_reward: live,
                },
                "lerobot",
            )
        }
    };

    let existed = out.exists();
    let writer = DatasetWriter::create(out, config)?;
    let result = write_import(
        &writer,
        &src_eps,
        &extras,
        &cam_specs
            .iter()
            .cloned()
            .zip(depth_decodes.iter().copied())
            .collect::<Vec<_>>(),
        &mut videos,
        sidecar.as_ref(),
        opts,
    );
    drop(writer);
    match result {
        Ok((steps, frames)) => {
            if let Err(e) = crate::store::write_card(out) {
                tracing::warn!(error = %e, "could not write the dataset card");
            }
            Ok(ImportSummary {
                out: out.to_path_buf(),
                source: source.into(),
                episodes: src_eps.len(),
                steps,
                frames,
                cameras: cam_specs.iter().map(|c| c.name.clone()).collect(),
                notes,
                elapsed_s: started.elapsed().as_secs_f64(),
            })
        }
        Err(e) => {
            super::clean_output_dir(out, !existed);
            Err(e)
        }
    }
}

/// A decoded frame of one camera, as the writer takes it.
enum FrameBuf {
    Rgb(Vec<u8>),
    /// The video's samples and the millimetres they stand for.
    Depth(Vec<u16>, Vec<f32>),
}

impl FrameBuf {
    fn frame(&self) -> Frame<'_> {
        match self {
            FrameBuf::Rgb(b) => Frame::Rgb(b),
            FrameBuf::Depth(_, mm) => Frame::Depth(mm),
        }
    }
}

fn max_bins_for(dims: usize) -> u32 {
    let mut b = 1u32;
    while (b as u64 + 1)
        .checked_pow(dims as u32)
        .is_some_and(|n| n <= u64::from(u32::MAX))
        && b < 65535
    {
        b += 1;
    }
    b
}

fn write_import(
    writer: &DatasetWriter,
    eps: &[SrcEpisode],
    extras: &[String],
    cams: &[(CameraSpec, Option<DepthDecode>)],
    videos: &mut BTreeMap<PathBuf, SrcVideo>,
    sidecar: Option<&Sidecar>,
    opts: &ImportOptions,
) -> Result<(u64, u64)> {
    let spec = writer.manifest().env.clone();
    let mut cache: Option<DataCache> = None;
    let mut steps = 0u64;
    let mut frames = 0u64;
    let mut bufs: Vec<FrameBuf> = cams
        .iter()
        .map(|(c, _)| match c.kind {
            CameraKind::Rgb => FrameBuf::Rgb(vec![0u8; c.frame_bytes()]),
            CameraKind::Depth => {
                let px = c.width_px as usize * c.height_px as usize;
                FrameBuf::Depth(vec![0u16; px], vec![0f32; px])
            }
        })
        .collect();
    for ep in eps {
        let rows = load_rows(&mut cache, ep, extras)?;
        let n = rows.state.len();
        let side = sidecar.and_then(|s| s.episodes.iter().find(|e| e.episode_index == ep.index));
        let hbl_rows = sidecar.is_some()
            && rows
                .hbl_final
                .as_ref()
                .is_some_and(|f| f.last() == Some(&1.0));
        let meta = EpisodeMeta {
            seed: side.map_or(ep.index, |s| s.seed),
            policy: side.map_or_else(|| "lerobot".to_string(), |s| s.policy.clone()),
        };
        let id = match (&rows.hbl_id, side) {
            (_, Some(s)) => Some(s.episode_id),
            (Some(ids), None) => ids.first().map(|&v| v as u64),
            _ => Some(ep.index),
        };
        let mut ew = writer.begin_episode(meta, id)?;
        let mut decode = |r: usize, bufs: &mut Vec<FrameBuf>| -> Result<()> {
            for (ci, (path, from, _)) in ep.videos.iter().enumerate() {
                let v = videos
                    .get_mut(path)
                    .ok_or_else(|| ExportError::bad(path, "video not opened"))?;
                let k = v.frame_at(from + rows.timestamp[r], opts.tolerance_s)?;
                let SrcVideo { reader, index, .. } = v;
                match (reader, &mut bufs[ci], cams.get(ci).and_then(|(_, d)| *d)) {
                    (SrcReader::Rgb(reader), FrameBuf::Rgb(buf), _) => {
                        reader.read_frame_rgb(index, k, buf)?
                    }
                    (SrcReader::Depth(reader), FrameBuf::Depth(values, mm), Some(d)) => {
                        reader.read(k, values)?;
                        for (m, &v) in mm.iter_mut().zip(values.iter()) {
                            *m = d.mm(v);
                        }
                    }
                    _ => {
                        return Err(ExportError::bad(
                            path,
                            "camera kind and video kind disagree",
                        ));
                    }
                }
            }
            Ok(())
        };
        let sim_of = |r: usize, repeated: bool| -> Vec<f64> {
            if hbl_rows {
                return rows
                    .hbl_sim
                    .as_ref()
                    .map_or_else(Vec::new, |s| s[r].clone());
            }
            let mut v = vec![
                rows.index[r],
                rows.timestamp[r],
                if repeated { 1.0 } else { 0.0 },
            ];
            for e in &rows.extras {
                v.extend_from_slice(&e[r]);
            }
            v
        };
        let obs_of = |r: usize| -> Vec<f32> { rows.state[r].iter().map(|&v| v as f32).collect() };
        decode(0, &mut bufs)?;
        {
            let frames_ref: Vec<Frame> = bufs.iter().map(FrameBuf::frame).collect();
            ew.reset(&obs_of(0), &sim_of(0, false), &frames_ref)?;
        }
        let transitions = if hbl_rows { n - 1 } else { n };
        let terminated = match side {
            Some(s) if hbl_rows => s.terminated,
            _ => {
                rows.done
                    .as_ref()
                    .and_then(|d| d.last().copied())
                    .unwrap_or(0.0)
                    != 0.0
            }
        };
        for k in 0..transitions {
            let (action_index, action) = if hbl_rows {
                let ai = rows.hbl_action_index.as_ref().map_or(0.0, |v| v[k]) as u32;
                let values = spec.action.values(ai).ok_or_else(|| {
                    ExportError::bad(
                        &ep.data_path,
                        format!("episode {}: action index {ai} out of range", ep.index),
                    )
                })?;
                (ai, values)
            } else {
                let bins: Vec<u32> = spec
                    .action
                    .dims
                    .iter()
                    .zip(&rows.action[k])
                    .map(|(d, &v)| d.nearest_bin(v))
                    .collect();
                let ai = spec
                    .action
                    .flatten(&bins)
                    .ok_or_else(|| ExportError::bad(&ep.data_path, "action bins do not flatten"))?;
                (ai, rows.action[k].clone())
            };
            let reward = if hbl_rows {
                rows.hbl_reward.as_ref().map_or(0.0, |v| v[k])
            } else {
                rows.reward.as_ref().map_or(0.0, |v| v[k])
            };
            let next = if k + 1 < n { k + 1 } else { n - 1 };
            let repeated = k + 1 >= n;
            if !repeated {
                decode(next, &mut bufs)?;
            }
            let frames_ref: Vec<Frame> = bufs.iter().map(FrameBuf::frame).collect();
            let last = k + 1 == transitions;
            ew.step(StepInput {
                action_index,
                action: &action,
                reward,
                observation: &obs_of(next),
                sim_state: &sim_of(next, repeated),
                frames: &frames_ref,
                terminated: last && terminated,
                truncated: last && !terminated,
            })?;
        }
        let success = side.map_or(terminated, |s| s.success);
        ew.commit(success)?;
        steps += transitions as u64;
        frames += transitions as u64 + 1;
    }
    Ok((steps, frames))
}
