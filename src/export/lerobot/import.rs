//! LeRobot import: reads a v3.0 dataset — restored exactly from the sidecar and extra columns
//! when hbl wrote it, else mapped to a new spec — checking every data file and video against
//! the episodes table before the output is created.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array,
    Int64Array, LargeListArray, ListArray, RecordBatch, UInt32Array, UInt64Array,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::Serialize;
use serde_json::{Value, json};

use super::meta::*;
use crate::export::depth::{self, DepthMapping, DepthVideoReader, LeRobotDepth};
use crate::export::{ExportError, FieldNote, Result};
use crate::spec::{ActionDim, ActionSpec, CameraKind, CameraSpec, DType, EnvSpec, FieldSpec};
use crate::store::video::{CodecProfile, VideoReader};
use crate::store::{
    CameraConfig, DatasetConfig, DatasetWriter, EpisodeMeta, Frame, RewardVersion, Shard, StepInput,
};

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

/// The most values a vector feature (state, action, an extra field) may hold, and the most
/// along any one axis of a video feature's shape: far above real robots, and a bound on what
/// `info.json` makes the import allocate before a row is read.
const MAX_FEATURE_VALUES: u64 = 1 << 16;

/// The number of values of a feature (`check_shapes` has bounded it).
fn shape_len(ft: &Value) -> usize {
    ft.get("shape").and_then(|s| s.as_array()).map_or(1, |a| {
        a.iter()
            .filter_map(|v| v.as_u64())
            .try_fold(1u64, |acc, n| acc.checked_mul(n))
            .map_or(usize::MAX, |n| usize::try_from(n).unwrap_or(usize::MAX))
    })
}

/// Every feature's shape: each axis at most `MAX_FEATURE_VALUES`, and a vector feature's
/// values too, checked before anything is sized by them.
fn check_shapes(info_path: &Path, features: &serde_json::Map<String, Value>) -> Result<()> {
    for (k, f) in features {
        let Some(shape) = f.get("shape").and_then(|s| s.as_array()) else {
            continue;
        };
        let is_video = f.get("dtype").and_then(|d| d.as_str()) == Some("video");
        let axes: Option<Vec<u64>> = shape.iter().map(Value::as_u64).collect();
        let values = axes
            .as_ref()
            .and_then(|a| a.iter().try_fold(1u64, |acc, &n| acc.checked_mul(n)));
        let ok = match (&axes, values) {
            (Some(axes), Some(values)) => {
                axes.iter().all(|&n| n <= MAX_FEATURE_VALUES)
                    && (is_video || values <= MAX_FEATURE_VALUES)
            }
            _ => false,
        };
        if !ok {
            return Err(ExportError::bad(
                info_path,
                format!(
                    "feature {k:?} has shape {}, above {MAX_FEATURE_VALUES} values (or not a list of sizes)",
                    Value::Array(shape.clone())
                ),
            ));
        }
    }
    Ok(())
}

/// The most frames per second a source may declare (the store's own bound).
const MAX_SOURCE_FPS: f64 = crate::store::manifest::MAX_FPS as f64;

/// A file of the source named by one of `info.json`'s path templates: the filled template must
/// stay inside the source directory (relative, no `..`).
fn source_file(src: &Path, info_path: &Path, template: &str, rel: String) -> Result<PathBuf> {
    let inside = Path::new(&rel)
        .components()
        .all(|c| matches!(c, std::path::Component::Normal(_)));
    if !inside || rel.is_empty() {
        return Err(ExportError::bad(
            info_path,
            format!("path template {template:?} gives {rel:?}, which is not inside the dataset"),
        ));
    }
    Ok(src.join(rel))
}

/// Imports the LeRobot v3.0 dataset at `src` into a new hbl dataset at `out`. Everything is
/// checked (every data file and video present, frame counts agreeing with the episodes table)
/// before `out` is created; on a later failure nothing is left at `out`.
pub fn import_lerobot(src: &Path, out: &Path, opts: &ImportOptions) -> Result<ImportSummary> {
    let started = Instant::now();
    let plan = plan_import(src, opts)?;
    execute_import(plan, out, opts, started)
}

/// What `meta/info.json` (and hbl's sidecar, when hbl wrote the dataset) say of the source.
struct SourceInfo {
    info_path: PathBuf,
    info: Value,
    fps: u32,
    features: serde_json::Map<String, Value>,
    data_template: String,
    video_template: String,
    /// Video features, in the order of the sidecar's cameras when there is one.
    video_keys: Vec<String>,
    sidecar: Option<Sidecar>,
}

/// An import checked against the whole source, before anything is written.
struct ImportPlan {
    episodes: Vec<SrcEpisode>,
    /// Numeric features hbl has no column for, kept in `sim_state` (LeRobot sources only).
    extras: Vec<String>,
    cameras: Vec<(CameraSpec, Option<DepthDecode>)>,
    /// Every source video, opened by the checks.
    videos: BTreeMap<PathBuf, SrcVideo>,
    sidecar: Option<Sidecar>,
    config: DatasetConfig,
    /// `hbl` or `lerobot`.
    source: &'static str,
    notes: Vec<FieldNote>,
}

/// Reads and checks the source at `src`: its info, episodes table, cameras, every data file
/// and video, and the spec of the dataset it becomes.
fn plan_import(src: &Path, opts: &ImportOptions) -> Result<ImportPlan> {
    let si = read_info(src)?;
    let (extras, mut notes) = classify_features(&si);
    let episodes = read_episodes_table(src, &si)?;
    let (cam_specs, depth_decodes) = camera_specs(&si, &mut notes)?;
    let (videos, ranges) = check_sources(&episodes, &extras, &cam_specs, &si, opts)?;
    let (config, source) = match &si.sidecar {
        Some(sc) => (
            config_from_sidecar(sc, &cam_specs, &depth_decodes, &mut notes),
            "hbl",
        ),
        None => {
            let cameras = imported_cameras(&cam_specs, &depth_decodes);
            let config = config_for_lerobot(src, &si, &extras, cameras, &ranges, opts, &mut notes)?;
            (config, "lerobot")
        }
    };
    Ok(ImportPlan {
        episodes,
        extras,
        cameras: cam_specs.into_iter().zip(depth_decodes).collect(),
        videos,
        sidecar: si.sidecar,
        config,
        source,
        notes,
    })
}

/// Creates `out` with the plan's spec and writes every episode; on a failure removes what
/// it wrote.
fn execute_import(
    mut plan: ImportPlan,
    out: &Path,
    opts: &ImportOptions,
    started: Instant,
) -> Result<ImportSummary> {
    let existed = out.exists();
    let writer = DatasetWriter::create(out, plan.config.clone())?;
    let result = write_import(&writer, &mut plan, opts);
    drop(writer);
    match result {
        Ok((steps, frames)) => {
            if let Err(e) = crate::store::write_card(out) {
                tracing::warn!(error = %e, "could not write the dataset card");
            }
            Ok(ImportSummary {
                out: out.to_path_buf(),
                source: plan.source.into(),
                episodes: plan.episodes.len(),
                steps,
                frames,
                cameras: plan.cameras.iter().map(|(c, _)| c.name.clone()).collect(),
                notes: plan.notes,
                elapsed_s: started.elapsed().as_secs_f64(),
            })
        }
        Err(e) => {
            crate::export::clean_output_dir(out, !existed);
            Err(e)
        }
    }
}

/// `meta/info.json`: a v3.x dataset at an integer frame rate with a state and an action
/// feature; and the sidecar, when hbl wrote the dataset.
fn read_info(src: &Path) -> Result<SourceInfo> {
    let info_path = src.join("meta/info.json");
    let info_bytes = read_small(&info_path, "LeRobot's info.json")?;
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
        .filter(|f| *f > 0.0 && f.fract() == 0.0 && *f <= MAX_SOURCE_FPS)
        .ok_or_else(|| {
            ExportError::bad(
                &info_path,
                format!("fps is not an integer from 1 to {MAX_SOURCE_FPS}"),
            )
        })? as u32;
    let features = info
        .get("features")
        .and_then(|v| v.as_object())
        .cloned()
        .ok_or_else(|| ExportError::bad(&info_path, "no features"))?;
    check_shapes(&info_path, &features)?;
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
    let template = |key: &str, default: &str| {
        info.get(key)
            .and_then(|v| v.as_str())
            .unwrap_or(default)
            .to_string()
    };
    let data_template = template("data_path", DATA_PATH);
    let video_template = template("video_path", VIDEO_PATH);
    let mut video_keys: Vec<String> = features
        .iter()
        .filter(|(_, f)| f.get("dtype").and_then(|d| d.as_str()) == Some("video"))
        .map(|(k, _)| k.clone())
        .collect();
    let sidecar = read_sidecar(src)?.filter(|_| features.contains_key(HBL_FINAL));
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
    Ok(SourceInfo {
        info_path,
        info,
        fps,
        features,
        data_template,
        video_template,
        video_keys,
        sidecar,
    })
}

/// hbl's sidecar (`meta/hbl/manifest.json`), when there is one: a sidecar that is there but
/// does not parse is refused, by name, rather than silently importing without it.
fn read_sidecar(src: &Path) -> Result<Option<Sidecar>> {
    let path = src.join(SIDECAR);
    if !path.exists() {
        return Ok(None);
    }
    let bytes = read_small(&path, "hbl's sidecar")?;
    let sidecar = serde_json::from_slice(&bytes)
        .map_err(|e| ExportError::bad(&path, format!("hbl's sidecar does not parse: {e}")))?;
    Ok(Some(sidecar))
}

/// A metadata file of the source, refused if it is not a regular file or is past the store's
/// cap on a JSON file.
fn read_small(path: &Path, what: &str) -> Result<Vec<u8>> {
    use crate::store::manifest::{MAX_JSON_BYTES, read_limited};
    Ok(read_limited(path, what, MAX_JSON_BYTES)?)
}

/// The features beyond hbl's own and the videos: numeric ones of a LeRobot source become
/// extra `sim_state` fields, the rest are noted as not imported.
fn classify_features(si: &SourceInfo) -> (Vec<String>, Vec<FieldNote>) {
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
    let mut notes = Vec::new();
    for (k, f) in &si.features {
        let dtype = f.get("dtype").and_then(|d| d.as_str()).unwrap_or("");
        if known.contains(&k.as_str()) || dtype == "video" {
            continue;
        }
        if matches!(dtype, "float32" | "float64" | "int64" | "int32" | "bool")
            && si.sidecar.is_none()
        {
            extras.push(k.clone());
        } else {
            notes.push(FieldNote {
                field: k.clone(),
                placement: format!("not imported (dtype {dtype})"),
            });
        }
    }
    (extras, notes)
}

/// The episodes table (`meta/episodes/`): each episode's length, data file and video spans,
/// by episode index.
fn read_episodes_table(src: &Path, si: &SourceInfo) -> Result<Vec<SrcEpisode>> {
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
        for k in &si.video_keys {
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
                data_path: source_file(
                    src,
                    &si.info_path,
                    &si.data_template,
                    fill_path(&si.data_template, "", dc[r] as u64, df[r] as u64),
                )?,
                videos: si
                    .video_keys
                    .iter()
                    .zip(&vids)
                    .map(|(k, (c, f, from, to))| {
                        let rel = fill_path(&si.video_template, k, c[r] as u64, f[r] as u64);
                        Ok((
                            source_file(src, &si.info_path, &si.video_template, rel)?,
                            from[r],
                            to[r],
                        ))
                    })
                    .collect::<Result<_>>()?,
            });
        }
    }
    src_eps.sort_by_key(|e| e.index);
    Ok(src_eps)
}

/// The cameras of the video features (depth maps are features flagged `is_depth_map`), with
/// how each depth camera's values become millimetres (noted in `notes`).
fn camera_specs(
    si: &SourceInfo,
    notes: &mut Vec<FieldNote>,
) -> Result<(Vec<CameraSpec>, Vec<Option<DepthDecode>>)> {
    let mut cam_specs = Vec::new();
    let mut depth_decodes: Vec<Option<DepthDecode>> = Vec::new();
    for k in &si.video_keys {
        let (spec, decode) = camera_spec(si, k, notes)?;
        cam_specs.push(spec);
        depth_decodes.push(decode);
    }
    Ok((cam_specs, depth_decodes))
}

/// The camera of video feature `k`.
fn camera_spec(
    si: &SourceInfo,
    k: &str,
    notes: &mut Vec<FieldNote>,
) -> Result<(CameraSpec, Option<DepthDecode>)> {
    let info_path = &si.info_path;
    let f = &si.features[k];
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
                info_path,
                format!(
                    "video feature {k:?} has shape {shape:?}, expected [height, width, 3] (or [height, width, 1] for a depth map)"
                ),
            ));
        }
    };
    let name = crate::export::field_name(k.strip_prefix("observation.images.").unwrap_or(k));
    let spec = if is_depth {
        CameraSpec {
            kind: CameraKind::Depth,
            ..CameraSpec::rgb(&name, w as u32, h as u32)
        }
    } else {
        CameraSpec::rgb(&name, w as u32, h as u32)
    };
    spec.validate()
        .map_err(|m| ExportError::bad(info_path, format!("video feature {k:?}: {m}")))?;
    if !is_depth {
        return Ok((spec, None));
    }
    let hbl = si
        .sidecar
        .as_ref()
        .and_then(|sc| sc.depth.get(&name).copied());
    let decode = match hbl {
        Some(m) => DepthDecode::Hbl(m),
        None => {
            let l = LeRobotDepth::from_info(&vinfo);
            l.validate()
                .map_err(|m| ExportError::bad(info_path, format!("depth feature {k:?}: {m}")))?;
            DepthDecode::LeRobot(l)
        }
    };
    notes.push(FieldNote {
        field: format!("depth map {k}"),
        placement: format!("depth camera {name}: {}", decode.describe()),
    });
    Ok((spec, Some(decode)))
}

/// The range of the source's actions and its longest episode, which a LeRobot source's spec
/// is made from.
struct ActionRanges {
    a_min: Vec<f64>,
    a_max: Vec<f64>,
    max_len: u64,
}

/// The pre-pass: every file present, every episode's rows and frames where the table says.
/// Returns the opened videos.
fn check_sources(
    src_eps: &[SrcEpisode],
    extras: &[String],
    cam_specs: &[CameraSpec],
    si: &SourceInfo,
    opts: &ImportOptions,
) -> Result<(BTreeMap<PathBuf, SrcVideo>, ActionRanges)> {
    let mut videos: BTreeMap<PathBuf, SrcVideo> = BTreeMap::new();
    let mut cache: Option<DataCache> = None;
    let a_dim = shape_len(&si.features[ACTION]);
    let s_dim = shape_len(&si.features[OBS_STATE]);
    let mut ranges = ActionRanges {
        a_min: vec![f64::INFINITY; a_dim],
        a_max: vec![f64::NEG_INFINITY; a_dim],
        max_len: 1,
    };
    for ep in src_eps {
        if ep.length == 0 {
            return Err(ExportError::bad(
                &ep.data_path,
                format!("episode {} has no frames", ep.index),
            ));
        }
        let rows = load_rows(&mut cache, ep, extras)?;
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
                ranges.a_min[i] = ranges.a_min[i].min(v);
                ranges.a_max[i] = ranges.a_max[i].max(v);
            }
        }
        ranges.max_len = ranges.max_len.max(ep.length);
        check_episode_videos(ep, &rows, cam_specs, &mut videos, opts)?;
    }
    Ok((videos, ranges))
}

/// Episode `ep`'s videos: opened once each, as many frames in its span as it has rows, one at
/// every row's time.
fn check_episode_videos(
    ep: &SrcEpisode,
    rows: &SrcRows,
    cam_specs: &[CameraSpec],
    videos: &mut BTreeMap<PathBuf, SrcVideo>,
    opts: &ImportOptions,
) -> Result<()> {
    for ((path, from, to), spec) in ep.videos.iter().zip(cam_specs) {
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
    Ok(())
}

/// The codec profile an imported camera is stored with.
fn profile_of(spec: &CameraSpec, decode: &Option<DepthDecode>) -> CodecProfile {
    match decode {
        Some(d) if spec.kind == CameraKind::Depth => CodecProfile::depth_with_step(d.step_mm()),
        _ => CodecProfile::h264(),
    }
}

/// The cameras of the new dataset, as imported.
fn imported_cameras(
    cam_specs: &[CameraSpec],
    depth_decodes: &[Option<DepthDecode>],
) -> Vec<CameraConfig> {
    cam_specs
        .iter()
        .zip(depth_decodes)
        .map(|(s, d)| CameraConfig {
            spec: s.clone(),
            profile: profile_of(s, d),
        })
        .collect()
}

/// The spec of a dataset hbl wrote, restored from the sidecar (the cameras as imported when
/// they are not the sidecar's).
fn config_from_sidecar(
    sc: &Sidecar,
    cam_specs: &[CameraSpec],
    depth_decodes: &[Option<DepthDecode>],
    notes: &mut Vec<FieldNote>,
) -> DatasetConfig {
    let mut cams: Vec<CameraConfig> = sc
        .manifest
        .cameras
        .iter()
        .filter(|c| cam_specs.iter().any(|s| s.name == c.spec.name))
        .cloned()
        .collect();
    if cams.len() != cam_specs.len()
        || cams.iter().zip(cam_specs).any(|(c, s)| {
            (&c.spec.name, c.spec.kind, c.spec.width_px, c.spec.height_px)
                != (&s.name, s.kind, s.width_px, s.height_px)
        })
    {
        cams = imported_cameras(cam_specs, depth_decodes);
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
    DatasetConfig {
        env: sc.manifest.env.clone(),
        cameras: cams,
        fps: sc.manifest.fps,
        shard: Shard::default(),
        live_reward: live,
    }
}

/// The spec of a dataset hbl did not write: actions binned over the data's range, LeRobot's
/// index, timestamp and extra features in `sim_state`.
fn config_for_lerobot(
    src: &Path,
    si: &SourceInfo,
    extras: &[String],
    cameras: Vec<CameraConfig>,
    ranges: &ActionRanges,
    opts: &ImportOptions,
    notes: &mut Vec<FieldNote>,
) -> Result<DatasetConfig> {
    let features = &si.features;
    let a_dim = shape_len(&features[ACTION]);
    let s_dim = shape_len(&features[OBS_STATE]);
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
    let (a_min, a_max) = (&ranges.a_min, &ranges.a_max);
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
    for k in extras {
        let name = crate::export::field_name(k);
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
    let robot = si
        .info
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
        control_period_ns: 1_000_000_000 / u64::from(si.fps),
        max_steps: u32::try_from(ranges.max_len).unwrap_or(u32::MAX),
        sim_state_fields: sim_fields,
    };
    env.validate()
        .map_err(|m| ExportError::bad(&si.info_path, m))?;
    notes.push(FieldNote { field: "action (continuous)".into(), placement: format!("stored exactly; action_index = nearest of {bins} bins per dimension over the data's range") });
    notes.push(FieldNote {
        field: "final observation".into(),
        placement:
            "LeRobot stores none: the last frame is repeated (sim_state.lerobot_repeated = true)"
                .into(),
    });
    notes.push(FieldNote {
        field: "next.done".into(),
        placement: "terminated when the last frame's next.done is true, else truncated".into(),
    });
    notes.push(FieldNote {
        field: "index, timestamp".into(),
        placement: "sim_state.lerobot_index, sim_state.lerobot_timestamp_s".into(),
    });
    Ok(DatasetConfig {
        env,
        cameras,
        fps: (si.fps, 1),
        shard: Shard::default(),
        live_reward: RewardVersion::new("lerobot", "lerobot/next.reward", json!({})),
    })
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

/// Writes every episode of the plan (its videos opened by the checks) through `writer`.
/// Returns the steps and frames written.
fn write_import(
    writer: &DatasetWriter,
    plan: &mut ImportPlan,
    opts: &ImportOptions,
) -> Result<(u64, u64)> {
    let spec = writer.manifest().env.clone();
    let mut cache: Option<DataCache> = None;
    let mut steps = 0u64;
    let mut frames = 0u64;
    let mut bufs: Vec<FrameBuf> = plan
        .cameras
        .iter()
        .map(|(c, _)| match c.kind {
            CameraKind::Rgb => FrameBuf::Rgb(vec![0u8; c.frame_bytes()]),
            CameraKind::Depth => {
                let px = c.width_px as usize * c.height_px as usize;
                FrameBuf::Depth(vec![0u16; px], vec![0f32; px])
            }
        })
        .collect();
    for ep in &plan.episodes {
        let rows = load_rows(&mut cache, ep, &plan.extras)?;
        let side = plan
            .sidecar
            .as_ref()
            .and_then(|s| s.episodes.iter().find(|e| e.episode_index == ep.index));
        let hbl_rows = plan.sidecar.is_some()
            && rows
                .hbl_final
                .as_ref()
                .is_some_and(|f| f.last() == Some(&1.0));
        let mut source = EpisodeSource {
            ep,
            rows: &rows,
            hbl_rows,
            cams: &plan.cameras,
            videos: &mut plan.videos,
            tolerance_s: opts.tolerance_s,
        };
        let transitions = source.write(writer, &spec, side, &mut bufs)?;
        steps += transitions as u64;
        frames += transitions as u64 + 1;
    }
    Ok((steps, frames))
}

/// One source episode being written: its rows, the videos its frames are decoded from, and
/// whether its rows are hbl's own (written by hbl, the final observation a row of its own).
struct EpisodeSource<'a> {
    ep: &'a SrcEpisode,
    rows: &'a SrcRows,
    hbl_rows: bool,
    cams: &'a [(CameraSpec, Option<DepthDecode>)],
    videos: &'a mut BTreeMap<PathBuf, SrcVideo>,
    tolerance_s: f64,
}

impl EpisodeSource<'_> {
    /// Writes and commits the episode (`side`: its sidecar record, when hbl wrote it).
    /// Returns its transitions.
    fn write(
        &mut self,
        writer: &DatasetWriter,
        spec: &EnvSpec,
        side: Option<&SidecarEpisode>,
        bufs: &mut [FrameBuf],
    ) -> Result<usize> {
        let (ep, rows, hbl_rows) = (self.ep, self.rows, self.hbl_rows);
        let n = rows.state.len();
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
        self.decode(0, bufs)?;
        {
            let frames_ref: Vec<Frame> = bufs.iter().map(FrameBuf::frame).collect();
            ew.reset(&self.obs_of(0), &self.sim_of(0, false), &frames_ref)?;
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
            let (action_index, action) = self.action(spec, k)?;
            let reward = if hbl_rows {
                rows.hbl_reward.as_ref().map_or(0.0, |v| v[k])
            } else {
                rows.reward.as_ref().map_or(0.0, |v| v[k])
            };
            let next = if k + 1 < n { k + 1 } else { n - 1 };
            let repeated = k + 1 >= n;
            if !repeated {
                self.decode(next, bufs)?;
            }
            let frames_ref: Vec<Frame> = bufs.iter().map(FrameBuf::frame).collect();
            let last = k + 1 == transitions;
            ew.step(StepInput {
                action_index,
                action: &action,
                reward,
                observation: &self.obs_of(next),
                sim_state: &self.sim_of(next, repeated),
                frames: &frames_ref,
                terminated: last && terminated,
                truncated: last && !terminated,
            })?;
        }
        let success = side.map_or(terminated, |s| s.success);
        ew.commit(success)?;
        Ok(transitions)
    }

    /// Decodes every camera's frame of row `r` into `bufs`.
    fn decode(&mut self, r: usize, bufs: &mut [FrameBuf]) -> Result<()> {
        for (ci, (path, from, _)) in self.ep.videos.iter().enumerate() {
            let v = self
                .videos
                .get_mut(path)
                .ok_or_else(|| ExportError::bad(path, "video not opened"))?;
            let k = v.frame_at(from + self.rows.timestamp[r], self.tolerance_s)?;
            let SrcVideo { reader, index, .. } = v;
            match (
                reader,
                &mut bufs[ci],
                self.cams.get(ci).and_then(|(_, d)| *d),
            ) {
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
    }

    /// The action of transition `k`: hbl's own index, or the nearest bins of the values.
    fn action(&self, spec: &EnvSpec, k: usize) -> Result<(u32, Vec<f64>)> {
        let (ep, rows) = (self.ep, self.rows);
        if self.hbl_rows {
            let ai = rows.hbl_action_index.as_ref().map_or(0.0, |v| v[k]) as u32;
            let values = spec.action.values(ai).ok_or_else(|| {
                ExportError::bad(
                    &ep.data_path,
                    format!("episode {}: action index {ai} out of range", ep.index),
                )
            })?;
            return Ok((ai, values));
        }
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
        Ok((ai, rows.action[k].clone()))
    }

    /// The `sim_state` of row `r`: hbl's own, or LeRobot's index, timestamp, whether the row
    /// repeats the last frame, and the extra features.
    fn sim_of(&self, r: usize, repeated: bool) -> Vec<f64> {
        let rows = self.rows;
        if self.hbl_rows {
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
    }

    fn obs_of(&self, r: usize) -> Vec<f32> {
        self.rows.state[r].iter().map(|&v| v as f32).collect()
    }
}
