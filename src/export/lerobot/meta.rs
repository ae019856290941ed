//! The LeRobot v3.0 layout both directions share — path templates, column names, the hbl
//! sidecar (`meta/hbl/manifest.json`) — and the writers of the `meta/` files and Parquet
//! columns the export produces: `info.json` features, `stats.json` statistics, the episodes
//! and tasks tables.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, FixedSizeListArray, Float64Array, Int64Array, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::export::depth::{self, DepthMapping, DepthVideoWriter};
use crate::export::{ExportError, Result};
use crate::spec::CameraSpec;
use crate::store::{FeatureStats, Manifest};

pub const CODEBASE_VERSION: &str = "v3.0";
pub const SIDECAR: &str = "meta/hbl/manifest.json";
pub(super) const CHUNKS_SIZE: u64 = 1000;
pub(super) const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub(super) const VIDEO_PATH: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
pub(super) const EPISODES_PATH: &str = "meta/episodes/chunk-000/file-000.parquet";

pub(super) const OBS_STATE: &str = "observation.state";
pub(super) const ACTION: &str = "action";
pub(super) const REWARD: &str = "next.reward";
pub(super) const DONE: &str = "next.done";
pub(super) const TRUNCATED: &str = "next.truncated";
pub(super) const HBL_EPISODE_ID: &str = "hbl.episode_id";
pub(super) const HBL_ACTION_INDEX: &str = "hbl.action_index";
pub(super) const HBL_REWARD: &str = "hbl.reward";
pub(super) const HBL_FINAL: &str = "hbl.is_final_observation";
pub(super) const HBL_SIM: &str = "hbl.sim_state";

/// The sidecar: what an hbl import needs to restore the dataset exactly.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct Sidecar {
    pub(super) hbl_version: String,
    pub(super) reward_version: String,
    pub(super) manifest: Manifest,
    pub(super) episodes: Vec<SidecarEpisode>,
    /// Per depth camera: how the 12-bit values of its video map back to stored codes.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub(super) depth: BTreeMap<String, DepthMapping>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct SidecarEpisode {
    pub(super) episode_index: u64,
    pub(super) episode_id: u64,
    pub(super) seed: u64,
    pub(super) policy: String,
    pub(super) length: u32,
    pub(super) terminated: bool,
    pub(super) truncated: bool,
    pub(super) success: bool,
    pub(super) returns: BTreeMap<String, f64>,
}

pub(super) fn chunk_file(n: u64) -> (u64, u64) {
    (n / CHUNKS_SIZE, n % CHUNKS_SIZE)
}

pub(super) fn fill_path(template: &str, key: &str, chunk: u64, file: u64) -> String {
    template
        .replace("{video_key}", key)
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"))
}

pub(super) fn parquet_props() -> Result<WriterProperties> {
    let level = ZstdLevel::try_new(3).map_err(|e| ExportError::Plan(format!("zstd level: {e}")))?;
    Ok(WriterProperties::builder()
        .set_compression(Compression::ZSTD(level))
        .set_created_by(format!("hbl {}", env!("CARGO_PKG_VERSION")))
        .build())
}

pub(super) fn write_parquet(
    path: &Path,
    batch: &RecordBatch,
    metadata: &[(&str, String)],
) -> Result<()> {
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

pub(super) fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent)
            .map_err(|e| ExportError::io("creating a directory", parent, e))?;
    }
    let bytes =
        serde_json::to_vec_pretty(value).map_err(|e| ExportError::bad(path, e.to_string()))?;
    fs::write(path, bytes).map_err(|e| ExportError::io("writing a JSON file", path, e))
}

pub(super) fn item(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("item", dt, true))
}

/// LeRobot reads a feature of shape `[1]` as a scalar column, any other as a fixed-size list.
pub(super) fn vec_type(dt: DataType, width: usize) -> DataType {
    if width == 1 {
        dt
    } else {
        DataType::FixedSizeList(item(dt), width as i32)
    }
}

/// A column of `width` values per row: the values themselves when `width` is 1 (LeRobot reads
/// a 1-dimensional feature as a plain number), else a fixed-size list.
pub(super) fn fixed_list(values: ArrayRef, width: usize) -> Result<ArrayRef> {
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
pub(super) struct VecStats(pub(super) Vec<FeatureStats>);

impl VecStats {
    pub(super) fn push(&mut self, v: &[f64]) {
        if self.0.len() < v.len() {
            self.0.resize(v.len(), FeatureStats::default());
        }
        for (s, &x) in self.0.iter_mut().zip(v) {
            s.push(x);
        }
    }

    pub(super) fn merge(&mut self, other: &VecStats) {
        if self.0.len() < other.0.len() {
            self.0.resize(other.0.len(), FeatureStats::default());
        }
        for (s, o) in self.0.iter_mut().zip(&other.0) {
            s.merge(o);
        }
    }

    pub(super) fn count(&self) -> u64 {
        self.0.first().map_or(0, |s| s.count)
    }

    pub(super) fn to_json(&self) -> Value {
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
    pub(super) fn to_image_json(&self) -> Value {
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

pub(super) fn feature(dtype: &str, shape: usize, names: Option<Vec<String>>) -> Value {
    json!({"dtype": dtype, "shape": [shape], "names": names})
}

/// The `info.json` feature of a depth camera, in LeRobot's depth convention
/// (`lerobot.configs.video.DepthEncoderConfig`): 12-bit values, linear between
/// `video.depth_min` and `video.depth_max` metres, plus hbl's exact mapping.
pub(super) fn depth_feature(spec: &CameraSpec, dm: &DepthMapping, fps: u32) -> Value {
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

pub(super) struct EpisodeRow {
    pub(super) index: u64,
    pub(super) length: u64,
    pub(super) data: (u64, u64),
    pub(super) from: u64,
    pub(super) to: u64,
    /// (key, chunk, file, from_timestamp, to_timestamp)
    pub(super) videos: Vec<(String, u64, u64, f64, f64)>,
    pub(super) episode_id: u64,
    pub(super) stats: BTreeMap<&'static str, VecStats>,
}

pub(super) fn write_episodes_table(
    path: &Path,
    rows: &[EpisodeRow],
    camera_keys: &[String],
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
    for (ci, k) in camera_keys.iter().enumerate() {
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
pub(super) fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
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
