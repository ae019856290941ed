//! `RawDataset`: an hbl episode store opened for reading from Python, and `ArrowStream`, the
//! tables it hands over.
//!
//! Tables leave through the Arrow C stream interface: an `ArrowStream` implements the Arrow
//! PyCapsule protocol (`__arrow_c_stream__`), so `pyarrow.table(stream)` (or Polars, DuckDB)
//! takes the record batches hbl decoded without a copy through Python objects. The step
//! table is exactly the stored one (`hbl::store::Dataset::read_steps`, loose or compacted); the
//! episode table is built here from the commit records, one row per episode; a reward table
//! is one version's reward per transition. Frames are decoded in Rust (checked against their
//! SHA-256 first, as every read of the store is) into one `bytearray` that numpy reshapes to
//! `[n, h, w, 3]` (`uint8` RGB) or `[n, h, w]` (`float32` millimetres for a depth camera).
//! An `s3://bucket/prefix` path is mirrored whole into the cache first (`hbl::remote`), so
//! every reader, SQL over its files included, works on the mirror; with `fetch="lazy"` only its
//! commit records are, each file fetched when first read and a frame read by number fetching
//! its part of the video.

use std::sync::Arc;

use arrow_array::builder::{
    BooleanBuilder, Float64Builder, StringBuilder, UInt32Builder, UInt64Builder,
};
use arrow_array::ffi_stream::FFI_ArrowArrayStream;
use arrow_array::{ArrayRef, RecordBatch, RecordBatchIterator};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use hbl::remote::RemoteSource;
use hbl::spec::CameraKind;
use hbl::store::{Dataset, StoreError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyCapsule};

use crate::error::{internal, store_error, value_error};

/// Record batches with their schema, exported to any Arrow consumer as often as asked.
#[pyclass(module = "hbl._hbl", frozen)]
pub struct ArrowStream {
    schema: SchemaRef,
    batches: Vec<RecordBatch>,
}

#[pymethods]
impl ArrowStream {
    /// The Arrow PyCapsule protocol: a capsule holding an `ArrowArrayStream` over the batches.
    /// `requested_schema` is ignored (the tables have one schema each).
    #[pyo3(signature = (requested_schema = None))]
    fn __arrow_c_stream__<'py>(
        &self,
        py: Python<'py>,
        requested_schema: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyCapsule>> {
        let _ = requested_schema;
        let reader = RecordBatchIterator::new(
            self.batches.clone().into_iter().map(Ok),
            Arc::clone(&self.schema),
        );
        let stream = FFI_ArrowArrayStream::new(Box::new(reader));
        PyCapsule::new_with_value(py, stream, c"arrow_array_stream")
    }

    /// Rows over all batches.
    #[getter]
    fn num_rows(&self) -> usize {
        self.batches.iter().map(RecordBatch::num_rows).sum()
    }
}

impl ArrowStream {
    fn new(schema: SchemaRef, batches: Vec<RecordBatch>) -> Self {
        Self { schema, batches }
    }
}

/// An hbl dataset open for reading (see `hbl.Dataset`).
#[pyclass(module = "hbl._hbl", frozen)]
pub struct RawDataset {
    ds: Dataset,
    /// Where it is read from: the path given, or an s3:// dataset's mirror.
    dir: std::path::PathBuf,
    /// What fetches a lazy mirror's files (`fetch="lazy"`).
    source: Option<Arc<RemoteSource>>,
}

/// The cache bound of s3:// mirrors opened from Python: `$HBL_CACHE_MAX_MB` MiB, else 10 GiB.
fn cache_max_bytes() -> u64 {
    std::env::var("HBL_CACHE_MAX_MB")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(10240)
        << 20
}

/// An s3:// dataset mirrored into the cache (`$HBL_CACHE_DIR`, else `~/.cache/hbl`), whole or
/// (`files`) its commit records only, every object checked: the directory to open, and the
/// source of a lazy mirror's files.
fn mirror_remote(
    url: &hbl::remote::RemoteUrl,
    files: hbl::remote::PullFiles,
) -> Result<(std::path::PathBuf, Option<Arc<RemoteSource>>), String> {
    let remote = hbl::remote::Remote::connect(url, &hbl::remote::RemoteOptions::default())
        .map_err(|e| e.to_string())?;
    let cache = hbl::remote::default_cache_dir()
        .ok_or("no cache directory for s3:// datasets: set HBL_CACHE_DIR")?;
    hbl::remote::open_mirror(remote, &cache, cache_max_bytes(), files, &|| {})
        .map(|m| (m.dir, m.source))
        .map_err(|e| e.to_string())
}

/// What `frames` returns: (pixels, n, height, width, channels, numpy dtype name).
type FramesOut<'py> = (Bound<'py, PyByteArray>, usize, u32, u32, u32, &'static str);

#[pymethods]
impl RawDataset {
    /// Opens the dataset directory `path` (readers take no lock and see committed episodes);
    /// an s3:// one through its mirror, every file fetched first (`fetch="all"`) or each when
    /// first read (`"lazy"`: a frame read by number fetches its part of the video).
    #[new]
    #[pyo3(signature = (path, fetch = "all"))]
    fn new(py: Python<'_>, path: std::path::PathBuf, fetch: &str) -> PyResult<Self> {
        let files = match fetch {
            "all" => hbl::remote::PullFiles::All,
            "lazy" => hbl::remote::PullFiles::CommitRecordsOnly,
            other => {
                return Err(value_error(
                    "Dataset(fetch=...)",
                    format!("{other:?} is not \"all\" or \"lazy\""),
                ));
            }
        };
        let (dir, source) = match hbl::remote::RemoteUrl::parse(&path.to_string_lossy()) {
            None => (path, None),
            Some(url) => {
                let url = url.map_err(|e| value_error("Dataset(path=...)", e))?;
                py.detach(|| mirror_remote(&url, files))
                    .map_err(|e| internal("Dataset(path=...)", e))?
            }
        };
        let ds = py
            .detach(|| Dataset::open(&dir))
            .map_err(|e| store_error("Dataset(path=...)", &e))?;
        Ok(Self { ds, dir, source })
    }

    /// Fetches the step tables and reward tables `version` a lazy mirror lacks (checked), for
    /// SQL over its files; how many.
    fn fetch_tables(&self, py: Python<'_>, version: &str) -> PyResult<usize> {
        py.detach(|| self.ds.fetch_tables(version))
            .map_err(|e| store_error("Dataset.sql", &e))
    }

    /// What a lazy mirror fetched so far: requests and bytes of whole files and of ranges
    /// (`None` where nothing is fetched lazily).
    #[getter]
    fn fetched(&self) -> Option<std::collections::BTreeMap<&'static str, u64>> {
        let counts = self.source.as_ref()?.fetched();
        let get = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
        Some(
            [
                ("file_requests", get(&counts.file_requests)),
                ("file_bytes", get(&counts.file_bytes)),
                ("range_requests", get(&counts.range_requests)),
                ("range_bytes", get(&counts.range_bytes)),
            ]
            .into(),
        )
    }

    /// The directory read: the path given, or an s3:// dataset's mirror in the cache.
    #[getter]
    fn dir(&self) -> std::path::PathBuf {
        self.dir.clone()
    }

    /// The manifest (environment spec, cameras, reward versions, provenance), as JSON.
    #[getter]
    fn manifest_json(&self) -> PyResult<String> {
        serde_json::to_string(self.ds.manifest()).map_err(|e| internal("manifest", e))
    }

    /// The committed episode ids, ascending.
    fn episode_ids(&self) -> Vec<u64> {
        self.ds.episodes().iter().map(|e| e.episode_id).collect()
    }

    /// The episode table: one row per episode.
    fn episodes(&self) -> PyResult<ArrowStream> {
        let batch = episode_table(&self.ds).map_err(|e| internal("Dataset.episodes", e))?;
        Ok(ArrowStream::new(batch.schema(), vec![batch]))
    }

    /// The step table of `episode`: `length + 1` rows, as stored.
    fn steps(&self, py: Python<'_>, episode: u64) -> PyResult<ArrowStream> {
        let context = format!("Dataset.steps(episode={episode})");
        let batches = py
            .detach(|| self.ds.read_steps(episode))
            .map_err(|e| store_error(&context, &e))?;
        let schema = match batches.first() {
            Some(b) => b.schema(),
            None => hbl::store::tables::steps_schema(&self.ds.manifest().env),
        };
        Ok(ArrowStream::new(schema, batches))
    }

    /// Reward version `version` of `episode` (`episode_id`, `step_index`, `reward`), as this
    /// hbl stores it: `length + 1` rows, aligned with the steps (row k holds the reward of the
    /// transition k → k + 1), the last one null.
    fn rewards(&self, py: Python<'_>, episode: u64, version: &str) -> PyResult<ArrowStream> {
        let context = format!("Dataset.rewards(episode={episode}, version={version:?})");
        let rewards = py
            .detach(|| self.ds.read_rewards(episode, version))
            .map_err(|e| store_error(&context, &e))?;
        let rows = hbl::store::tables::reward_rows(&rewards);
        let batch =
            hbl::store::tables::reward_batch(episode, &rows).map_err(|e| internal(&context, e))?;
        Ok(ArrowStream::new(batch.schema(), vec![batch]))
    }

    /// Frames `start..stop` of `camera` of `episode`, decoded (RGB24, or depth in mm).
    #[pyo3(signature = (episode, camera, start = 0, stop = None))]
    fn frames<'py>(
        &self,
        py: Python<'py>,
        episode: u64,
        camera: &str,
        start: u32,
        stop: Option<u32>,
    ) -> PyResult<FramesOut<'py>> {
        let context = format!("Dataset.frames(episode={episode}, camera={camera:?})");
        let spec = self
            .ds
            .camera(camera)
            .map_err(|e| store_error(&context, &e))?
            .spec
            .clone();
        let (bytes, n) = py
            .detach(|| decode_frames(&self.ds, episode, camera, start, stop))
            .map_err(|e| match e {
                FramesError::Range(m) => value_error(&context, m),
                FramesError::Store(e) => store_error(&context, &e),
            })?;
        let (channels, dtype) = match spec.kind {
            CameraKind::Rgb => (3, "uint8"),
            CameraKind::Depth => (1, "float32"),
        };
        Ok((
            PyByteArray::new(py, &bytes),
            n,
            spec.height_px,
            spec.width_px,
            channels,
            dtype,
        ))
    }
}

enum FramesError {
    Range(String),
    Store(StoreError),
}

impl From<StoreError> for FramesError {
    fn from(e: StoreError) -> Self {
        FramesError::Store(e)
    }
}

/// Decodes frames `start..stop` (stop defaults to the last) into native-endian bytes.
fn decode_frames(
    ds: &Dataset,
    episode: u64,
    camera: &str,
    start: u32,
    stop: Option<u32>,
) -> Result<(Vec<u8>, usize), FramesError> {
    let mut reader = ds.frames(episode, camera)?;
    let len = u32::try_from(reader.len())
        .map_err(|_| FramesError::Range(format!("{} frames is too many", reader.len())))?;
    let stop = stop.unwrap_or(len);
    if start > stop || stop > len {
        return Err(FramesError::Range(format!(
            "frames {start}..{stop} are not within the episode's 0..{len}"
        )));
    }
    // A video read in parts fetches what these frames need in one go.
    reader.prefetch(start..stop)?;
    let spec = reader.camera().spec.clone();
    let px = spec.width_px as usize * spec.height_px as usize;
    let n = (stop - start) as usize;
    let mut out = Vec::with_capacity(n * spec.frame_bytes());
    match spec.kind {
        CameraKind::Rgb => {
            let mut frame = vec![0u8; px * 3];
            for k in start..stop {
                reader.read_rgb(k, &mut frame)?;
                out.extend_from_slice(&frame);
            }
        }
        CameraKind::Depth => {
            let mut frame = vec![0f32; px];
            for k in start..stop {
                reader.read_depth(k, &mut frame)?;
                out.extend(frame.iter().flat_map(|v| v.to_ne_bytes()));
            }
        }
    }
    Ok((out, n))
}

/// The episode table: ids, seeds, policy, length and ending, the return of every reward
/// version (null where an episode lacks it), frames per camera and the shard of a compacted
/// episode.
fn episode_table(ds: &Dataset) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let episodes = ds.episodes();
    let manifest = ds.manifest();
    let mut id = UInt64Builder::new();
    let mut env = StringBuilder::new();
    let mut seed = UInt64Builder::new();
    let mut policy = StringBuilder::new();
    let mut length = UInt32Builder::new();
    let (mut terminated, mut truncated, mut success) = (
        BooleanBuilder::new(),
        BooleanBuilder::new(),
        BooleanBuilder::new(),
    );
    let mut shard = StringBuilder::new();
    for e in episodes {
        id.append_value(e.episode_id);
        env.append_value(&e.env);
        seed.append_value(e.seed);
        policy.append_value(&e.policy);
        length.append_value(e.length);
        terminated.append_value(e.terminated);
        truncated.append_value(e.truncated);
        success.append_value(e.success);
        shard.append_option(e.compacted.as_ref().map(|c| c.shard.as_str()));
    }
    let mut fields = vec![
        Field::new("episode_id", DataType::UInt64, false),
        Field::new("env", DataType::Utf8, false),
        Field::new("seed", DataType::UInt64, false),
        Field::new("policy", DataType::Utf8, false),
        Field::new("length", DataType::UInt32, false),
        Field::new("terminated", DataType::Boolean, false),
        Field::new("truncated", DataType::Boolean, false),
        Field::new("success", DataType::Boolean, false),
    ];
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(id.finish()),
        Arc::new(env.finish()),
        Arc::new(seed.finish()),
        Arc::new(policy.finish()),
        Arc::new(length.finish()),
        Arc::new(terminated.finish()),
        Arc::new(truncated.finish()),
        Arc::new(success.finish()),
    ];
    for v in &manifest.reward_versions {
        let mut b = Float64Builder::new();
        for e in episodes {
            b.append_option(e.returns.get(&v.name).copied());
        }
        fields.push(Field::new(
            format!("return_{}", v.name),
            DataType::Float64,
            true,
        ));
        columns.push(Arc::new(b.finish()));
    }
    for c in &manifest.cameras {
        let mut b = UInt32Builder::new();
        for e in episodes {
            b.append_option(e.frames.get(&c.spec.name).copied());
        }
        fields.push(Field::new(
            format!("frames_{}", c.spec.name),
            DataType::UInt32,
            true,
        ));
        columns.push(Arc::new(b.finish()));
    }
    fields.push(Field::new("shard", DataType::Utf8, true));
    columns.push(Arc::new(shard.finish()));
    RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)
}
