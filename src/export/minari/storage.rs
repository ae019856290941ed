//! Minari's Arrow storage on disk (`minari/dataset/_storages/arrow_storage.py`): one directory
//! per episode, `data/<episode>/part-0.arrow` (Arrow IPC file, `data_format` `arrow`) or
//! `part-0.parquet` (`parquet`), each one record batch of `T + 1` rows — `observations`,
//! `actions`, `rewards`, `terminations`, `truncations` and optionally `infos` — the per-step
//! columns padded with a last row (zeros, false) so that they line up with the `T + 1`
//! observations. A space's column: `Box`, `MultiDiscrete` and `MultiBinary` as fixed-size
//! lists of the space's dtype (flattened row-major), `Discrete` as `int64`, `Dict` as a struct
//! of its subspaces by key. Images are stored as arrays (the dataset says `jpeg_encoding:
//! false`), never JPEG.
//!
//! Values travel as flat `f64` rows (exact for every dtype hbl writes), images as `u8`.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::types::*;
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, PrimitiveArray, RecordBatch, StructArray,
    UInt8Array,
};
use arrow_schema::{Field, Fields, Schema};
use bytes::Bytes;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use super::space::{NumType, Space};
use crate::export::{ExportError, Result};

/// Minari's storage backends hbl reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DataFormat {
    /// Arrow IPC files (`part-0.arrow`), Minari's `arrow` storage.
    Arrow,
    /// Parquet files (`part-0.parquet`), Minari's `parquet` storage.
    Parquet,
}

impl DataFormat {
    /// The `data_format` word of `metadata.json`.
    pub fn name(self) -> &'static str {
        match self {
            DataFormat::Arrow => "arrow",
            DataFormat::Parquet => "parquet",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "arrow" => Some(DataFormat::Arrow),
            "parquet" => Some(DataFormat::Parquet),
            _ => None,
        }
    }

    /// The file one episode's batch is written to, in its episode directory.
    pub fn file_name(self) -> &'static str {
        match self {
            DataFormat::Arrow => "part-0.arrow",
            DataFormat::Parquet => "part-0.parquet",
        }
    }
}

/// A flat array of `dtype` holding `values`.
pub fn flat_array(dtype: NumType, values: &[f64]) -> ArrayRef {
    macro_rules! prim {
        ($t:ty, $n:ty) => {
            Arc::new(PrimitiveArray::<$t>::from_iter_values(
                values.iter().map(|&v| v as $n),
            )) as ArrayRef
        };
    }
    match dtype {
        NumType::F32 => prim!(Float32Type, f32),
        NumType::F64 => prim!(Float64Type, f64),
        NumType::I8 => prim!(Int8Type, i8),
        NumType::I16 => prim!(Int16Type, i16),
        NumType::I32 => prim!(Int32Type, i32),
        NumType::I64 => prim!(Int64Type, i64),
        NumType::U8 => prim!(UInt8Type, u8),
        NumType::U16 => prim!(UInt16Type, u16),
        NumType::U32 => prim!(UInt32Type, u32),
        NumType::U64 => prim!(UInt64Type, u64),
        NumType::Bool => Arc::new(BooleanArray::from_iter(
            values.iter().map(|&v| Some(v != 0.0)),
        )),
    }
}

/// `rows` rows of `size` values each as a fixed-size list column.
pub fn fixed_list(values: ArrayRef, size: usize) -> Result<ArrayRef, String> {
    let field = Arc::new(Field::new("item", values.data_type().clone(), true));
    FixedSizeListArray::try_new(field, size as i32, values, None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| e.to_string())
}

/// The column of `rows` samples of `space`, from flat `f64` rows.
pub fn encode(space: &Space, rows: usize, values: &[f64]) -> Result<ArrayRef, String> {
    let n = space.flat_len();
    if values.len() != rows * n {
        return Err(format!(
            "{} values for {rows} rows of a {} space of {n}",
            values.len(),
            space.kind()
        ));
    }
    match space {
        Space::Box { dtype, .. } => fixed_list(flat_array(*dtype, values), n),
        Space::Discrete { .. } => Ok(flat_array(NumType::I64, values)),
        Space::MultiDiscrete { dtype, .. } => fixed_list(flat_array(*dtype, values), n),
        Space::MultiBinary { .. } => fixed_list(flat_array(NumType::I8, values), n),
        Space::Dict(subs) => {
            let mut fields = Vec::new();
            let mut arrays = Vec::new();
            let mut offset = 0;
            for (key, sub) in subs {
                let m = sub.flat_len();
                let part: Vec<f64> = (0..rows)
                    .flat_map(|r| values[r * n + offset..r * n + offset + m].iter().copied())
                    .collect();
                let array = encode(sub, rows, &part)?;
                fields.push(Field::new(key, array.data_type().clone(), true));
                arrays.push(array);
                offset += m;
            }
            struct_array(fields, arrays)
        }
    }
}

pub fn struct_array(fields: Vec<Field>, arrays: Vec<ArrayRef>) -> Result<ArrayRef, String> {
    StructArray::try_new(Fields::from(fields), arrays, None)
        .map(|a| Arc::new(a) as ArrayRef)
        .map_err(|e| e.to_string())
}

/// The values of a flat numeric (or boolean) array as `f64`.
pub fn to_f64(array: &dyn Array) -> Option<Vec<f64>> {
    let any = array.as_any();
    macro_rules! try_prim {
        ($t:ty) => {
            if let Some(a) = any.downcast_ref::<PrimitiveArray<$t>>() {
                return Some(a.values().iter().map(|&v| v as f64).collect());
            }
        };
    }
    try_prim!(Float32Type);
    try_prim!(Float64Type);
    try_prim!(Int8Type);
    try_prim!(Int16Type);
    try_prim!(Int32Type);
    try_prim!(Int64Type);
    try_prim!(UInt8Type);
    try_prim!(UInt16Type);
    try_prim!(UInt32Type);
    try_prim!(UInt64Type);
    if let Some(a) = any.downcast_ref::<BooleanArray>() {
        return Some(
            (0..a.len())
                .map(|i| f64::from(u8::from(a.value(i))))
                .collect(),
        );
    }
    None
}

/// The `rows × space.flat_len()` values of a column of `space`, flat.
pub fn decode(space: &Space, array: &dyn Array) -> Result<Vec<f64>, String> {
    let n = space.flat_len();
    let rows = array.len();
    let values = match space {
        Space::Discrete { .. } => to_f64(array),
        Space::Dict(subs) => {
            let s = array
                .as_any()
                .downcast_ref::<StructArray>()
                .ok_or_else(|| format!("a Dict column of type {}", array.data_type()))?;
            let mut out = vec![0.0; rows * n];
            let mut offset = 0;
            for (key, sub) in subs {
                let col = s
                    .column_by_name(key)
                    .ok_or_else(|| format!("the Dict column has no key {key:?}"))?;
                let part = decode(sub, col.as_ref()).map_err(|e| format!("{key}: {e}"))?;
                let m = sub.flat_len();
                for r in 0..rows {
                    out[r * n + offset..r * n + offset + m]
                        .copy_from_slice(&part[r * m..(r + 1) * m]);
                }
                offset += m;
            }
            Some(out)
        }
        _ => fixed_list_values(array, n)?.and_then(|v| to_f64(v.as_ref())),
    };
    let values = values.ok_or_else(|| {
        format!(
            "a {} column of type {} hbl cannot read",
            space.kind(),
            array.data_type()
        )
    })?;
    if values.len() != rows * n {
        return Err(format!(
            "{} values in {rows} rows of a {} space of {n}",
            values.len(),
            space.kind()
        ));
    }
    Ok(values)
}

/// The flat child values of a fixed-size list column of `size` (a length-1 sample may also be
/// a plain column). `Ok(None)` when the column is neither.
fn fixed_list_values(array: &dyn Array, size: usize) -> Result<Option<ArrayRef>, String> {
    if let Some(l) = array.as_any().downcast_ref::<FixedSizeListArray>() {
        if l.value_length() as usize != size {
            return Err(format!(
                "lists of {} values where the space has {size}",
                l.value_length()
            ));
        }
        let from = l.offset() * size;
        return Ok(Some(l.values().slice(from, l.len() * size)));
    }
    Ok(None)
}

/// The values of a column of `len` values per row (a fixed-size list, or a plain column for
/// `len` 1) as flat `f64`.
pub fn decode_rows(array: &dyn Array, len: usize) -> Option<Vec<f64>> {
    match fixed_list_values(array, len) {
        Ok(Some(v)) => to_f64(v.as_ref()),
        Ok(None) if len == 1 => to_f64(array),
        _ => None,
    }
}

/// The image rows (`u8`, `height × width × 3` each) of an image column.
pub fn decode_image(array: &dyn Array, frame_bytes: usize) -> Result<Vec<u8>, String> {
    let values = fixed_list_values(array, frame_bytes)?
        .ok_or_else(|| format!("an image column of type {}", array.data_type()))?;
    let bytes = values
        .as_any()
        .downcast_ref::<UInt8Array>()
        .ok_or_else(|| format!("image values of type {}", values.data_type()))?;
    Ok(bytes.values().to_vec())
}

/// Writes one episode's batch to `dir/<format's file name>`.
pub fn write_batch(dir: &Path, format: DataFormat, batch: &RecordBatch) -> Result<PathBuf> {
    fs::create_dir_all(dir)
        .map_err(|e| ExportError::io("creating an episode directory", dir, e))?;
    let path = dir.join(format.file_name());
    let file = fs::File::create(&path)
        .map_err(|e| ExportError::io("creating an episode file", &path, e))?;
    let err = |e: &dyn std::fmt::Display| ExportError::bad(&path, e.to_string());
    match format {
        DataFormat::Arrow => {
            let mut w = arrow_ipc::writer::FileWriter::try_new(
                std::io::BufWriter::new(file),
                &batch.schema(),
            )
            .map_err(|e| err(&e))?;
            w.write(batch).map_err(|e| err(&e))?;
            w.finish().map_err(|e| err(&e))?;
        }
        DataFormat::Parquet => {
            let props = parquet::file::properties::WriterProperties::builder()
                .set_compression(parquet::basic::Compression::ZSTD(Default::default()))
                .set_max_row_group_row_count(Some(batch.num_rows().max(1)))
                .build();
            let mut w =
                ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(|e| err(&e))?;
            w.write(batch).map_err(|e| err(&e))?;
            w.close().map_err(|e| err(&e))?;
        }
    }
    Ok(path)
}

/// Reads one episode directory: the one record batch of its data file (Minari reads one per
/// episode; `metadata.json` and names starting `_` or `.` are not data).
pub fn read_episode(dir: &Path, format: DataFormat) -> Result<(PathBuf, RecordBatch)> {
    let mut files = Vec::new();
    let entries =
        fs::read_dir(dir).map_err(|e| ExportError::io("listing an episode directory", dir, e))?;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name == super::meta::METADATA_FILE || name.starts_with('_') || name.starts_with('.') {
            continue;
        }
        files.push(entry.path());
    }
    files.sort();
    let [path] = files.as_slice() else {
        return Err(ExportError::bad(
            dir,
            format!(
                "an episode directory holds {} data files; Minari's {} storage writes one",
                files.len(),
                format.name()
            ),
        ));
    };
    // A regular file only (a link to a device would be read without end); its size bounds
    // the read.
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(
        &mut crate::store::manifest::open_regular(path, "an episode file")?,
        &mut bytes,
    )
    .map_err(|e| ExportError::io("reading an episode file", path, e))?;
    let bad = |e: &dyn std::fmt::Display| {
        ExportError::bad(path, format!("not a readable {} file: {e}", format.name()))
    };
    let batches: Vec<RecordBatch> = match format {
        DataFormat::Arrow => {
            let reader = arrow_ipc::reader::FileReader::try_new(std::io::Cursor::new(bytes), None)
                .map_err(|e| bad(&e))?;
            reader.collect::<Result<_, _>>().map_err(|e| bad(&e))?
        }
        DataFormat::Parquet => {
            let builder = ParquetRecordBatchReaderBuilder::try_new(Bytes::from(bytes))
                .map_err(|e| bad(&e))?;
            let rows = builder.metadata().file_metadata().num_rows().max(1) as usize;
            let reader = builder.with_batch_size(rows).build().map_err(|e| bad(&e))?;
            reader.collect::<Result<_, _>>().map_err(|e| bad(&e))?
        }
    };
    match <[RecordBatch; 1]>::try_from(batches) {
        Ok([batch]) => Ok((path.clone(), batch)),
        Err(b) => Err(ExportError::bad(
            path,
            format!("{} record batches; Minari reads one per episode", b.len()),
        )),
    }
}

/// A schema of the named columns, nullable, as Minari's writer leaves them.
pub fn schema_of(columns: &[(&str, &ArrayRef)]) -> Arc<Schema> {
    Arc::new(Schema::new(
        columns
            .iter()
            .map(|(n, a)| Field::new(*n, a.data_type().clone(), true))
            .collect::<Vec<_>>(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spaces_encode_and_decode_back() {
        let dict = Space::Dict(vec![
            ("a".into(), Space::Discrete { n: 3, start: 1 }),
            (
                "b".into(),
                Space::Box {
                    dtype: NumType::F32,
                    shape: vec![2],
                    low: vec![-1.0; 2],
                    high: vec![1.0; 2],
                },
            ),
        ]);
        let values = vec![1.0, 0.5, -0.25, 3.0, 0.0, 1.0];
        let col = encode(&dict, 2, &values).unwrap();
        assert_eq!(decode(&dict, col.as_ref()).unwrap(), values);
        let md = Space::MultiDiscrete {
            dtype: NumType::I64,
            nvec: vec![2, 5],
            start: vec![0, 0],
        };
        let col = encode(&md, 1, &[1.0, 4.0]).unwrap();
        assert!(matches!(
            col.data_type(),
            arrow_schema::DataType::FixedSizeList(_, 2)
        ));
        assert_eq!(decode(&md, col.as_ref()).unwrap(), vec![1.0, 4.0]);
        assert!(decode(&Space::MultiBinary { n: 3 }, col.as_ref()).is_err());
    }

    #[test]
    fn a_truncated_file_is_refused_naming_it() {
        let tmp = tempfile::tempdir().unwrap();
        let col = encode(&Space::Discrete { n: 2, start: 0 }, 3, &[0.0, 1.0, 0.0]).unwrap();
        let batch = RecordBatch::try_new(schema_of(&[("actions", &col)]), vec![col]).unwrap();
        for format in [DataFormat::Arrow, DataFormat::Parquet] {
            let dir = tmp.path().join(format.name());
            let path = write_batch(&dir, format, &batch).unwrap();
            assert_eq!(read_episode(&dir, format).unwrap().1, batch);
            let bytes = fs::read(&path).unwrap();
            fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
            let e = read_episode(&dir, format).unwrap_err().to_string();
            assert!(e.contains(format.file_name()), "{e}");
        }
    }
}
