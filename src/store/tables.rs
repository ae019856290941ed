//! The store's Parquet tables: the step table, reward-version tables and per-camera frame
//! indexes — their Arrow schemas, how columns become files and files become columns again.
//!
//! The step table of an episode of `T` actions has `T + 1` rows, one per observation
//! (RLDS-style): row `k` holds observation `k`, the simulator-state record at `k`, and the
//! action taken from it (null on the last row, which holds the final observation).
//! `terminated` / `truncated` are set only on the last row, and say how the episode ended.
//! Reward tables are aligned with the step table: row `k` holds the reward of the transition
//! `k → k + 1` (null on the last row), and since format version 3 each row also names its
//! episode, so a glob over the files sums rewards per episode without a join. Tables of
//! versions 1 and 2 (no `episode_id` column) are still read. This module knows nothing of
//! checksums or directories.

use std::sync::Arc;

use arrow_array::builder::{BooleanBuilder, Float64Builder, UInt32Builder};
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array,
    Int64Array, RecordBatch, StructArray, UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, FieldRef, Fields, Schema, SchemaRef};
use bytes::Bytes;
use parquet::arrow::ArrowWriter;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::{ParquetMetaData, ParquetMetaDataReader};
use parquet::file::properties::WriterProperties;
use parquet::file::reader::{ChunkReader, Length};

use super::video::FrameIndexEntry;
use crate::spec::{DType, EnvSpec, FieldSpec};

/// Column names of the step table, in order.
pub mod col {
    pub const EPISODE_ID: &str = "episode_id";
    pub const STEP_INDEX: &str = "step_index";
    pub const TIME_NS: &str = "time_ns";
    pub const IS_FIRST: &str = "is_first";
    pub const IS_LAST: &str = "is_last";
    pub const TERMINATED: &str = "terminated";
    pub const TRUNCATED: &str = "truncated";
    pub const ACTION_INDEX: &str = "action_index";
    pub const ACTION: &str = "action";
    pub const OBSERVATION: &str = "observation";
    pub const SIM_STATE: &str = "sim_state";
}

/// An error in this module: the caller adds the path.
#[derive(Debug)]
pub struct TableError(pub String);

impl std::fmt::Display for TableError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl<E: std::error::Error> From<E> for TableError {
    fn from(e: E) -> Self {
        TableError(e.to_string())
    }
}

type TResult<T> = Result<T, TableError>;

fn item(dt: DataType) -> FieldRef {
    Arc::new(Field::new("item", dt, false))
}

fn scalar_type(dtype: DType) -> DataType {
    match dtype {
        DType::F64 => DataType::Float64,
        DType::F32 => DataType::Float32,
        DType::I32 => DataType::Int32,
        DType::Bool => DataType::Boolean,
    }
}

fn sim_field(f: &FieldSpec) -> Field {
    let dt = scalar_type(f.dtype);
    if f.len == 1 {
        Field::new(&f.name, dt, false)
    } else {
        Field::new(
            &f.name,
            DataType::FixedSizeList(item(dt), f.len as i32),
            false,
        )
    }
}

fn sim_fields(env: &EnvSpec) -> Fields {
    env.sim_state_fields.iter().map(sim_field).collect()
}

/// The Arrow schema of an environment's step table.
pub fn steps_schema(env: &EnvSpec) -> SchemaRef {
    let a = env.action.dim() as i32;
    let s = env.state_dim as i32;
    Arc::new(Schema::new(vec![
        Field::new(col::EPISODE_ID, DataType::UInt64, false),
        Field::new(col::STEP_INDEX, DataType::UInt32, false),
        Field::new(col::TIME_NS, DataType::Int64, false),
        Field::new(col::IS_FIRST, DataType::Boolean, false),
        Field::new(col::IS_LAST, DataType::Boolean, false),
        Field::new(col::TERMINATED, DataType::Boolean, false),
        Field::new(col::TRUNCATED, DataType::Boolean, false),
        Field::new(col::ACTION_INDEX, DataType::UInt32, true),
        Field::new(
            col::ACTION,
            DataType::FixedSizeList(item(DataType::Float64), a),
            true,
        ),
        Field::new(
            col::OBSERVATION,
            DataType::FixedSizeList(item(DataType::Float32), s),
            false,
        ),
        Field::new(col::SIM_STATE, DataType::Struct(sim_fields(env)), false),
    ]))
}

/// The schema of a reward-version table (format version 3): `episode_id` first, as in the step
/// table.
pub fn reward_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(col::EPISODE_ID, DataType::UInt64, false),
        Field::new(col::STEP_INDEX, DataType::UInt32, false),
        Field::new("reward", DataType::Float64, true),
    ]))
}

/// The schema of a reward-version table written by format versions 1 and 2 (no `episode_id`:
/// the rows are those of the step table beside it). Readers still accept it.
pub fn reward_schema_v1() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(col::STEP_INDEX, DataType::UInt32, false),
        Field::new("reward", DataType::Float64, true),
    ]))
}

/// The schema of a camera's frame index.
pub fn frame_index_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("frame", DataType::UInt32, false),
        Field::new("pts", DataType::Int64, false),
        Field::new("dts", DataType::Int64, false),
        Field::new("keyframe", DataType::Boolean, false),
        Field::new("byte_offset", DataType::UInt64, false),
        Field::new("size_bytes", DataType::UInt32, false),
    ]))
}

/// One episode's step data in columns, as the writer accumulates it and the reader returns it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepColumns {
    pub episode_id: u64,
    /// `state_dim` values per row.
    pub observation: Vec<f32>,
    /// `action_dim` values per row; the last row's are zeros (null in the file).
    pub action: Vec<f64>,
    /// One per row; `None` on the last row.
    pub action_index: Vec<Option<u32>>,
    /// `sim_state_len` values per row, in field order.
    pub sim_state: Vec<f64>,
    /// Integer time of each row in nanoseconds.
    pub time_ns: Vec<i64>,
    pub terminated: bool,
    pub truncated: bool,
}

impl StepColumns {
    pub fn rows(&self) -> usize {
        self.time_ns.len()
    }
}

fn props(level: i32) -> TResult<WriterProperties> {
    Ok(WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(level)?))
        // Episode files are small and read whole: per-page statistics and dictionaries cost
        // more footer parsing than they save (measured on the state-only read path).
        .set_statistics_enabled(parquet::file::properties::EnabledStatistics::None)
        .set_dictionary_enabled(false)
        .set_created_by(format!("hbl {}", env!("CARGO_PKG_VERSION")))
        .build())
}

fn to_parquet(batch: &RecordBatch, metadata: &[(&str, String)]) -> TResult<Vec<u8>> {
    let mut buf = Vec::with_capacity(4096);
    let mut w = ArrowWriter::try_new(&mut buf, batch.schema(), Some(props(3)?))?;
    for (k, v) in metadata {
        w.append_key_value_metadata(parquet::file::metadata::KeyValue::new(
            k.to_string(),
            v.clone(),
        ));
    }
    w.write(batch)?;
    w.close()?;
    Ok(buf)
}

/// Encodes an episode's steps as a Parquet file in memory.
pub fn encode_steps(env: &EnvSpec, c: &StepColumns) -> TResult<Vec<u8>> {
    let batch = steps_batch(env, c)?;
    to_parquet(
        &batch,
        &[("hbl.table", "steps".into()), ("hbl.env", env.name.clone())],
    )
}

/// An episode's steps as one record batch of the step-table schema.
pub fn steps_batch(env: &EnvSpec, c: &StepColumns) -> TResult<RecordBatch> {
    let rows = c.rows();
    let schema = steps_schema(env);
    let a = env.action.dim();
    let s = env.state_dim as usize;
    let last = rows.saturating_sub(1);
    let flag = |f: &dyn Fn(usize) -> bool| -> ArrayRef {
        Arc::new(BooleanArray::from((0..rows).map(f).collect::<Vec<_>>()))
    };
    let action_valid: Vec<bool> = c.action_index.iter().map(|x| x.is_some()).collect();
    let action_values: ArrayRef = Arc::new(Float64Array::from(c.action.clone()));
    let action = FixedSizeListArray::try_new(
        item(DataType::Float64),
        a as i32,
        action_values,
        Some(arrow_buffer_nulls(&action_valid)),
    )?;
    let obs = FixedSizeListArray::try_new(
        item(DataType::Float32),
        s as i32,
        Arc::new(Float32Array::from(c.observation.clone())),
        None,
    )?;
    let sim = encode_sim_state(env, &c.sim_state, rows)?;
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from(vec![c.episode_id; rows])),
        Arc::new(UInt32Array::from((0..rows as u32).collect::<Vec<_>>())),
        Arc::new(Int64Array::from(c.time_ns.clone())),
        flag(&|k| k == 0),
        flag(&|k| k == last),
        flag(&|k| k == last && c.terminated),
        flag(&|k| k == last && c.truncated),
        Arc::new(UInt32Array::from(c.action_index.clone())),
        Arc::new(action),
        Arc::new(obs),
        Arc::new(sim),
    ];
    Ok(RecordBatch::try_new(schema, columns)?)
}

fn arrow_buffer_nulls(valid: &[bool]) -> arrow_buffer::NullBuffer {
    arrow_buffer::NullBuffer::from(valid.to_vec())
}

fn encode_sim_state(env: &EnvSpec, flat: &[f64], rows: usize) -> TResult<StructArray> {
    let width = env.sim_state_len();
    if flat.len() != width * rows {
        return Err(TableError(format!(
            "sim_state has {} values for {rows} rows of {width}",
            flat.len()
        )));
    }
    let mut offset = 0usize;
    let mut arrays: Vec<ArrayRef> = Vec::with_capacity(env.sim_state_fields.len());
    for f in &env.sim_state_fields {
        let len = f.len as usize;
        let values = (0..rows).flat_map(|r| {
            flat[r * width + offset..r * width + offset + len]
                .iter()
                .copied()
        });
        let scalar: ArrayRef = match f.dtype {
            DType::F64 => Arc::new(Float64Array::from_iter_values(values)),
            DType::F32 => Arc::new(Float32Array::from_iter_values(values.map(|v| v as f32))),
            DType::I32 => Arc::new(Int32Array::from_iter_values(values.map(|v| v as i32))),
            DType::Bool => Arc::new(BooleanArray::from(
                values.map(|v| v != 0.0).collect::<Vec<_>>(),
            )),
        };
        let array: ArrayRef = if f.len == 1 {
            scalar
        } else {
            Arc::new(FixedSizeListArray::try_new(
                item(scalar_type(f.dtype)),
                f.len as i32,
                scalar,
                None,
            )?)
        };
        arrays.push(array);
        offset += len;
    }
    Ok(StructArray::try_new(sim_fields(env), arrays, None)?)
}

/// Compares a file's schema with the expected one, or with the older layout of the same table
/// that readers still accept; names the first difference from the expected one.
pub fn check_schema(found: &Schema, expected: &Schema) -> TResult<()> {
    let current = check_fields(found, expected);
    if current.is_err()
        && older_layout(expected).is_some_and(|old| check_fields(found, &old).is_ok())
    {
        return Ok(());
    }
    current
}

/// The layout a table had before its current one, which readers still accept: a reward table
/// of format versions 1 and 2 has no `episode_id` column.
fn older_layout(expected: &Schema) -> Option<SchemaRef> {
    (*expected == *reward_schema()).then(reward_schema_v1)
}

fn check_fields(found: &Schema, expected: &Schema) -> TResult<()> {
    if found.fields().len() != expected.fields().len() {
        return Err(TableError(format!(
            "{} columns, expected {} ({})",
            found.fields().len(),
            expected.fields().len(),
            expected
                .fields()
                .iter()
                .map(|f| f.name().as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    for (f, e) in found.fields().iter().zip(expected.fields()) {
        if f.name() != e.name()
            || f.data_type() != e.data_type()
            || f.is_nullable() != e.is_nullable()
        {
            return Err(TableError(format!(
                "column {:?} is {:?}{}, expected {:?} {:?}{}",
                f.name(),
                f.data_type(),
                if f.is_nullable() { " (nullable)" } else { "" },
                e.name(),
                e.data_type(),
                if e.is_nullable() { " (nullable)" } else { "" }
            )));
        }
    }
    Ok(())
}

/// Reads every batch of a Parquet file held in memory, checking its schema; with `columns`,
/// reads only those top-level columns (a projection, in the file's order).
pub fn read_batches(
    bytes: Bytes,
    expected: &Schema,
    columns: Option<&[&str]>,
) -> TResult<Vec<RecordBatch>> {
    let builder = ParquetRecordBatchReaderBuilder::try_new(bytes)?;
    check_schema(builder.schema(), expected)?;
    let builder = match columns {
        None => builder,
        Some(names) => {
            // By name in the file's own schema: an older layout has other column positions.
            let found = builder.schema().clone();
            let indices: Vec<usize> = names
                .iter()
                .map(|n| found.index_of(n).map_err(|e| TableError(e.to_string())))
                .collect::<TResult<_>>()?;
            let mask = ProjectionMask::roots(builder.parquet_schema(), indices);
            builder.with_projection(mask)
        }
    };
    let reader = builder.with_batch_size(8192).build()?;
    let mut out = Vec::new();
    for batch in reader {
        out.push(batch?);
    }
    Ok(out)
}

fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str) -> TResult<&'a T> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| TableError(format!("column {name:?} is missing or has the wrong type")))
}

fn list_values<'a, T: 'static>(list: &'a FixedSizeListArray, name: &str) -> TResult<&'a T> {
    list.values()
        .as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| TableError(format!("column {name:?} has the wrong item type")))
}

/// Decodes step-table batches (all of one episode) back into columns, checking the
/// invariants the writer guarantees (row order, first/last flags, nulls only on the last row).
pub fn decode_steps(env: &EnvSpec, batches: &[RecordBatch]) -> TResult<StepColumns> {
    let mut c = StepColumns::default();
    let width = env.sim_state_len();
    let mut row = 0u32;
    let total: usize = batches.iter().map(|b| b.num_rows()).sum();
    if total == 0 {
        return Err(TableError("step table has no rows".into()));
    }
    for batch in batches {
        let ep = column::<UInt64Array>(batch, col::EPISODE_ID)?;
        let step = column::<UInt32Array>(batch, col::STEP_INDEX)?;
        let time = column::<Int64Array>(batch, col::TIME_NS)?;
        let first = column::<BooleanArray>(batch, col::IS_FIRST)?;
        let last = column::<BooleanArray>(batch, col::IS_LAST)?;
        let term = column::<BooleanArray>(batch, col::TERMINATED)?;
        let trunc = column::<BooleanArray>(batch, col::TRUNCATED)?;
        let aidx = column::<UInt32Array>(batch, col::ACTION_INDEX)?;
        let action = column::<FixedSizeListArray>(batch, col::ACTION)?;
        let action_values = list_values::<Float64Array>(action, col::ACTION)?;
        let obs = column::<FixedSizeListArray>(batch, col::OBSERVATION)?;
        let obs_values = list_values::<Float32Array>(obs, col::OBSERVATION)?;
        let sim = column::<StructArray>(batch, col::SIM_STATE)?;
        for i in 0..batch.num_rows() {
            let global = row as usize;
            let is_last_row = global + 1 == total;
            if step.value(i) != row {
                return Err(TableError(format!(
                    "row {global}: step_index {} out of order",
                    step.value(i)
                )));
            }
            if global == 0 {
                c.episode_id = ep.value(i);
            } else if ep.value(i) != c.episode_id {
                return Err(TableError(format!(
                    "row {global}: episode_id {} differs from {}",
                    ep.value(i),
                    c.episode_id
                )));
            }
            if first.value(i) != (global == 0) || last.value(i) != is_last_row {
                return Err(TableError(format!(
                    "row {global}: is_first/is_last flags are wrong"
                )));
            }
            if !is_last_row && (term.value(i) || trunc.value(i)) {
                return Err(TableError(format!(
                    "row {global}: terminated/truncated set before the last row"
                )));
            }
            if is_last_row {
                c.terminated = term.value(i);
                c.truncated = trunc.value(i);
            }
            if aidx.is_null(i) != is_last_row || action.is_null(i) != is_last_row {
                return Err(TableError(format!(
                    "row {global}: action must be null exactly on the last row"
                )));
            }
            c.action_index.push(if aidx.is_null(i) {
                None
            } else {
                Some(aidx.value(i))
            });
            c.time_ns.push(time.value(i));
            row += 1;
        }
        c.action.extend_from_slice(
            &action_values.values()[action.value_offset_at(0)..]
                [..batch.num_rows() * env.action.dim()],
        );
        c.observation.extend_from_slice(
            &obs_values.values()[obs.value_offset_at(0)..]
                [..batch.num_rows() * env.state_dim as usize],
        );
        decode_sim_state(env, sim, &mut c.sim_state, width)?;
    }
    // Last row's action values are placeholders; normalise them so round trips compare equal.
    let a = env.action.dim();
    let n = c.action.len();
    for v in &mut c.action[n - a..] {
        *v = 0.0;
    }
    Ok(c)
}

fn decode_sim_state(
    env: &EnvSpec,
    sim: &StructArray,
    out: &mut Vec<f64>,
    width: usize,
) -> TResult<()> {
    let rows = sim.len();
    let start = out.len();
    out.resize(start + rows * width, 0.0);
    let mut offset = 0usize;
    for (f, array) in env.sim_state_fields.iter().zip(sim.columns()) {
        let len = f.len as usize;
        let scalars: ArrayRef = if f.len == 1 {
            array.clone()
        } else {
            let list = array
                .as_any()
                .downcast_ref::<FixedSizeListArray>()
                .ok_or_else(|| TableError(format!("sim_state field {:?} is not a list", f.name)))?;
            list.values().slice(list.value_offset_at(0), rows * len)
        };
        let get: Box<dyn Fn(usize) -> f64> = match f.dtype {
            DType::F64 => {
                let a = downcast::<Float64Array>(&scalars, &f.name)?.clone();
                Box::new(move |i| a.value(i))
            }
            DType::F32 => {
                let a = downcast::<Float32Array>(&scalars, &f.name)?.clone();
                Box::new(move |i| f64::from(a.value(i)))
            }
            DType::I32 => {
                let a = downcast::<Int32Array>(&scalars, &f.name)?.clone();
                Box::new(move |i| f64::from(a.value(i)))
            }
            DType::Bool => {
                let a = downcast::<BooleanArray>(&scalars, &f.name)?.clone();
                Box::new(move |i| if a.value(i) { 1.0 } else { 0.0 })
            }
        };
        for r in 0..rows {
            for j in 0..len {
                out[start + r * width + offset + j] = get(r * len + j);
            }
        }
        offset += len;
    }
    Ok(())
}

fn downcast<'a, T: 'static>(a: &'a ArrayRef, name: &str) -> TResult<&'a T> {
    a.as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| TableError(format!("sim_state field {name:?} has the wrong type")))
}

/// Reads only the observation column into a flat vector (the state-only fast path).
pub fn decode_observations(
    env: &EnvSpec,
    batches: &[RecordBatch],
    out: &mut Vec<f32>,
) -> TResult<()> {
    for batch in batches {
        let obs = column::<FixedSizeListArray>(batch, col::OBSERVATION)?;
        let values = list_values::<Float32Array>(obs, col::OBSERVATION)?;
        out.extend_from_slice(
            &values.values()[obs.value_offset_at(0)..][..batch.num_rows() * env.state_dim as usize],
        );
    }
    Ok(())
}

/// Encodes episode `episode_id`'s reward table: `rewards[k]` for rows `0..T`, null on row `T`.
pub fn encode_rewards(
    episode_id: u64,
    rewards: &[f64],
    name: &str,
    params_sha256: &str,
) -> TResult<Vec<u8>> {
    let batch = reward_batch(episode_id, &reward_rows(rewards))?;
    to_parquet(&batch, &reward_metadata(name, params_sha256))
}

/// An episode's reward rows as stored: one per transition, then null on the final
/// observation's row.
pub fn reward_rows(rewards: &[f64]) -> Vec<Option<f64>> {
    rewards
        .iter()
        .map(|&r| Some(r))
        .chain(std::iter::once(None))
        .collect()
}

fn reward_metadata(name: &str, params_sha256: &str) -> Vec<(&'static str, String)> {
    vec![
        ("hbl.table", "reward".into()),
        ("hbl.reward.name", name.into()),
        ("hbl.reward.params_sha256", params_sha256.into()),
    ]
}

/// Episode `episode_id`'s reward rows (`step_index` 0.., the values as given, null where
/// `None`).
pub fn reward_batch(episode_id: u64, values: &[Option<f64>]) -> TResult<RecordBatch> {
    let mut step = UInt32Builder::with_capacity(values.len());
    let mut r = Float64Builder::with_capacity(values.len());
    for (k, v) in values.iter().enumerate() {
        let k =
            u32::try_from(k).map_err(|_| TableError(format!("{} reward rows", values.len())))?;
        step.append_value(k);
        r.append_option(*v);
    }
    Ok(RecordBatch::try_new(
        reward_schema(),
        vec![
            Arc::new(UInt64Array::from(vec![episode_id; values.len()])),
            Arc::new(step.finish()),
            Arc::new(r.finish()),
        ],
    )?)
}

/// Every reward row of a table as read (`None` where null), for rewriting a shard's table.
pub fn decode_reward_values(batches: &[RecordBatch]) -> TResult<Vec<Option<f64>>> {
    let mut out = Vec::new();
    for batch in batches {
        let r = column::<Float64Array>(batch, "reward")?;
        out.extend((0..batch.num_rows()).map(|i| (!r.is_null(i)).then(|| r.value(i))));
    }
    Ok(out)
}

/// Decodes episode `episode_id`'s reward table into `T` rewards, checking alignment with a
/// `rows`-row step table (and, in a table that has the column, every row's `episode_id`).
pub fn decode_rewards(batches: &[RecordBatch], episode_id: u64, rows: usize) -> TResult<Vec<f64>> {
    if batches
        .first()
        .is_some_and(|b| b.column_by_name(col::EPISODE_ID).is_some())
    {
        check_episode_id(batches, episode_id)?;
    }
    // `rows` comes from a commit record: reserve what the table holds, not what it claims.
    let held: usize = batches.iter().map(RecordBatch::num_rows).sum();
    let mut out = Vec::with_capacity(rows.min(held));
    let mut seen = 0usize;
    for batch in batches {
        let step = column::<UInt32Array>(batch, "step_index")?;
        let r = column::<Float64Array>(batch, "reward")?;
        for i in 0..batch.num_rows() {
            if step.value(i) as usize != seen {
                return Err(TableError(format!(
                    "reward row {seen}: step_index {} out of order",
                    step.value(i)
                )));
            }
            let last = seen + 1 == rows;
            if r.is_null(i) != last {
                return Err(TableError(format!(
                    "reward row {seen}: reward must be null exactly on the last row"
                )));
            }
            if !last {
                out.push(r.value(i));
            }
            seen += 1;
        }
    }
    if seen != rows {
        return Err(TableError(format!("{seen} reward rows for {rows} steps")));
    }
    Ok(out)
}

/// Encodes a camera's frame index.
pub fn encode_frame_index(index: &[FrameIndexEntry]) -> TResult<Vec<u8>> {
    let batch = frame_index_batch(index, None)?;
    to_parquet(&batch, &[("hbl.table", "frame_index".into())])
}

/// A frame index as one record batch; with an episode id, in the shard schema (an
/// `episode_id` column first).
pub fn frame_index_batch(
    index: &[FrameIndexEntry],
    episode_id: Option<u64>,
) -> TResult<RecordBatch> {
    let mut key = BooleanBuilder::with_capacity(index.len());
    for e in index {
        key.append_value(e.keyframe);
    }
    let mut columns: Vec<ArrayRef> = Vec::with_capacity(7);
    if let Some(id) = episode_id {
        columns.push(Arc::new(UInt64Array::from(vec![id; index.len()])));
    }
    columns.extend([
        Arc::new(UInt32Array::from_iter_values(index.iter().map(|e| e.frame))) as ArrayRef,
        Arc::new(Int64Array::from_iter_values(index.iter().map(|e| e.pts))),
        Arc::new(Int64Array::from_iter_values(index.iter().map(|e| e.dts))),
        Arc::new(key.finish()),
        Arc::new(UInt64Array::from_iter_values(
            index.iter().map(|e| e.byte_offset),
        )),
        Arc::new(UInt32Array::from_iter_values(
            index.iter().map(|e| e.size_bytes),
        )),
    ]);
    let schema = match episode_id {
        Some(_) => shard_frame_index_schema(),
        None => frame_index_schema(),
    };
    Ok(RecordBatch::try_new(schema, columns)?)
}

/// The schema of a shard's frame index: the episode's frame index with its `episode_id`.
pub fn shard_frame_index_schema() -> SchemaRef {
    let mut fields = vec![Arc::new(Field::new(
        col::EPISODE_ID,
        DataType::UInt64,
        false,
    ))];
    fields.extend(frame_index_schema().fields().iter().cloned());
    Arc::new(Schema::new(fields))
}

/// Checks that every row of a shard table's batches belongs to episode `id`.
pub fn check_episode_id(batches: &[RecordBatch], id: u64) -> TResult<()> {
    for batch in batches {
        let ep = column::<UInt64Array>(batch, col::EPISODE_ID)?;
        if let Some(other) = ep.values().iter().find(|&&v| v != id) {
            return Err(TableError(format!(
                "rows of episode {other} where episode {id} was expected"
            )));
        }
    }
    Ok(())
}

/// Decodes a frame index, checking that frames are numbered `0..n` in order.
pub fn decode_frame_index(batches: &[RecordBatch]) -> TResult<Vec<FrameIndexEntry>> {
    let mut out = Vec::new();
    for batch in batches {
        let frame = column::<UInt32Array>(batch, "frame")?;
        let pts = column::<Int64Array>(batch, "pts")?;
        let dts = column::<Int64Array>(batch, "dts")?;
        let key = column::<BooleanArray>(batch, "keyframe")?;
        let off = column::<UInt64Array>(batch, "byte_offset")?;
        let size = column::<UInt32Array>(batch, "size_bytes")?;
        for i in 0..batch.num_rows() {
            if frame.value(i) as usize != out.len() {
                return Err(TableError(format!(
                    "frame index row {}: frame {} out of order",
                    out.len(),
                    frame.value(i)
                )));
            }
            out.push(FrameIndexEntry {
                frame: frame.value(i),
                pts: pts.value(i),
                dts: dts.value(i),
                keyframe: key.value(i),
                byte_offset: off.value(i),
                size_bytes: size.value(i),
            });
        }
    }
    Ok(out)
}

/// Writes a shard table in memory: episodes in the order pushed, in row groups ended by
/// `end_row_group`, with no page index (so a table is its row groups back to back, then the
/// footer).
pub struct RowGroupFile {
    writer: ArrowWriter<Vec<u8>>,
    row_groups: usize,
}

impl RowGroupFile {
    pub fn steps(env: &EnvSpec, shard: &str) -> TResult<Self> {
        Self::new(
            steps_schema(env),
            &[
                ("hbl.table", "steps".into()),
                ("hbl.env", env.name.clone()),
                ("hbl.shard", shard.into()),
            ],
        )
    }

    pub fn rewards(name: &str, params_sha256: &str, shard: &str) -> TResult<Self> {
        let mut meta = reward_metadata(name, params_sha256);
        meta.push(("hbl.shard", shard.into()));
        Self::new(reward_schema(), &meta)
    }

    pub fn frame_index(camera: &str, shard: &str) -> TResult<Self> {
        Self::new(
            shard_frame_index_schema(),
            &[
                ("hbl.table", "frame_index".into()),
                ("hbl.camera", camera.into()),
                ("hbl.shard", shard.into()),
            ],
        )
    }

    fn new(schema: SchemaRef, metadata: &[(&str, String)]) -> TResult<Self> {
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(3)?))
            .set_statistics_enabled(parquet::file::properties::EnabledStatistics::None)
            .set_dictionary_enabled(false)
            .set_offset_index_disabled(true)
            .set_max_row_group_row_count(None)
            .set_max_row_group_bytes(None)
            .set_created_by(format!("hbl {}", env!("CARGO_PKG_VERSION")))
            .build();
        let mut writer = ArrowWriter::try_new(Vec::with_capacity(1 << 20), schema, Some(props))?;
        for (k, v) in metadata {
            writer.append_key_value_metadata(parquet::file::metadata::KeyValue::new(
                k.to_string(),
                v.clone(),
            ));
        }
        Ok(RowGroupFile {
            writer,
            row_groups: 0,
        })
    }

    /// Appends one episode's rows to the current row group.
    pub fn push(&mut self, batch: &RecordBatch) -> TResult<()> {
        if batch.num_rows() == 0 {
            return Err(TableError("an episode's table has no rows".into()));
        }
        self.writer.write(batch)?;
        Ok(())
    }

    /// Ends the current row group (which must hold rows).
    pub fn end_row_group(&mut self) -> TResult<()> {
        if self.writer.in_progress_rows() == 0 {
            return Err(TableError("an empty row group".into()));
        }
        self.writer.flush()?;
        self.row_groups += 1;
        Ok(())
    }

    /// Bytes written so far (row groups).
    pub fn bytes_written(&self) -> usize {
        self.writer.bytes_written()
    }

    pub fn finish(self) -> TResult<Vec<u8>> {
        if self.writer.in_progress_rows() != 0 {
            return Err(TableError("rows after the last row group".into()));
        }
        let expected = self.row_groups;
        let bytes = self.writer.into_inner()?;
        let found = ParquetMetaDataReader::new()
            .parse_and_finish(&Bytes::from(bytes.clone()))?
            .num_row_groups();
        if found != expected {
            return Err(TableError(format!(
                "wrote {found} row groups where {expected} were ended"
            )));
        }
        Ok(bytes)
    }
}

/// The byte layout of a shard table: each row group's range and where the footer starts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TableLayout {
    /// `(start, end)` of each row group.
    pub row_groups: Vec<(u64, u64)>,
    pub tail_offset: u64,
}

/// The layout of a table from its metadata, checking that row groups lie back to back from
/// the magic bytes to the footer (what a shard table must look like).
pub fn table_layout(meta: &ParquetMetaData, file_len: u64) -> TResult<TableLayout> {
    let mut row_groups = Vec::with_capacity(meta.num_row_groups());
    let mut at = 4u64;
    for (i, rg) in meta.row_groups().iter().enumerate() {
        let mut start = u64::MAX;
        let mut end = 0u64;
        for c in rg.columns() {
            let (s, len) = checked_range(c)?;
            start = start.min(s);
            end = end.max(s + len);
        }
        if rg.columns().is_empty() || start != at || end > file_len {
            return Err(TableError(format!(
                "row group {i} is not where a shard table keeps it (bytes {start}..{end}, expected from {at})"
            )));
        }
        row_groups.push((start, end));
        at = end;
    }
    Ok(TableLayout {
        row_groups,
        tail_offset: at,
    })
}

fn checked_range(c: &parquet::file::metadata::ColumnChunkMetaData) -> TResult<(u64, u64)> {
    let start = c.dictionary_page_offset().unwrap_or(c.data_page_offset());
    let len = c.compressed_size();
    if start < 0 || len < 0 {
        return Err(TableError("negative column chunk offset or size".into()));
    }
    Ok((start as u64, len as u64))
}

/// Parses a whole table's metadata from its bytes.
pub fn parse_metadata(bytes: &Bytes) -> TResult<ParquetMetaData> {
    Ok(ParquetMetaDataReader::new().parse_and_finish(bytes)?)
}

/// Parses a table's footer from its tail bytes (`tail_offset..file_len`), checking the schema.
pub fn parse_footer(
    tail: Bytes,
    tail_offset: u64,
    file_len: u64,
    expected: &Schema,
) -> TResult<ArrowReaderMetadata> {
    let reader = RangeBytes {
        offset: tail_offset,
        bytes: tail,
        file_len,
    };
    let meta = ParquetMetaDataReader::new().parse_and_finish(&reader)?;
    let meta = ArrowReaderMetadata::try_new(Arc::new(meta), ArrowReaderOptions::new())?;
    check_schema(meta.schema(), expected)?;
    Ok(meta)
}

/// Reads one row group of a table whose metadata is known, from that row group's bytes alone
/// (`bytes` start at file offset `offset`), as one batch; with `columns`, only those top-level
/// columns.
pub fn read_row_group(
    meta: &ArrowReaderMetadata,
    bytes: Bytes,
    offset: u64,
    file_len: u64,
    row_group: usize,
    columns: Option<&[&str]>,
) -> TResult<Vec<RecordBatch>> {
    let reader = RangeBytes {
        offset,
        bytes,
        file_len,
    };
    let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(reader, meta.clone())
        .with_row_groups(vec![row_group]);
    let builder = match columns {
        None => builder,
        Some(names) => {
            let schema = meta.schema();
            let indices: Vec<usize> = names
                .iter()
                .map(|n| schema.index_of(n).map_err(|e| TableError(e.to_string())))
                .collect::<TResult<_>>()?;
            let mask = ProjectionMask::roots(builder.parquet_schema(), indices);
            builder.with_projection(mask)
        }
    };
    // The whole row group as one batch, so an episode is one slice of it.
    let rows = meta.metadata().row_group(row_group).num_rows().max(1) as usize;
    let reader = builder.with_batch_size(rows).build()?;
    let mut out = Vec::new();
    for batch in reader {
        out.push(batch?);
    }
    Ok(out)
}

/// A part of a file held in memory, read through Parquet's `ChunkReader`: a request outside
/// the part is an error, so a reader can never silently use bytes that were not checked.
struct RangeBytes {
    offset: u64,
    bytes: Bytes,
    file_len: u64,
}

impl RangeBytes {
    fn slice(&self, start: u64, len: u64) -> parquet::errors::Result<Bytes> {
        let end = self.offset + self.bytes.len() as u64;
        if start < self.offset || start + len > end {
            return Err(parquet::errors::ParquetError::General(format!(
                "read of bytes {start}..{} outside the checked range {}..{end}",
                start + len,
                self.offset
            )));
        }
        let from = (start - self.offset) as usize;
        Ok(self.bytes.slice(from..from + len as usize))
    }
}

impl Length for RangeBytes {
    fn len(&self) -> u64 {
        self.file_len
    }
}

impl ChunkReader for RangeBytes {
    type T = bytes::buf::Reader<Bytes>;

    fn get_read(&self, start: u64) -> parquet::errors::Result<Self::T> {
        let end = self.offset + self.bytes.len() as u64;
        use bytes::Buf;
        Ok(self.slice(start, end.saturating_sub(start))?.reader())
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        self.slice(start, length as u64)
    }
}
