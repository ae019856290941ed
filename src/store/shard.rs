//! Reading compacted shards (`shards/shard-NNNNNN/`, format version 2): one episode's rows of a
//! shard table are read and checked without touching the rest of the shard.
//!
//! Every table of a shard has the same row groups, each a run of whole episodes, back to back,
//! then the footer; `shard.json` lists the SHA-256 of each row group and of the footer. Reading
//! an episode of a table checks and parses the footer once (cached), reads its row group's bytes
//! alone, checks them against their SHA-256, decodes them (only the projected columns) and
//! slices the episode's rows out; a request for any byte outside the checked range is an error.
//! The cache holds parsed `shard.json` files, footers and the last few decoded row groups of
//! recently used shards, bounded in bytes, so a scan hashes and decodes each byte once and a
//! random read costs one row group.

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use arrow_array::RecordBatch;
use arrow_schema::SchemaRef;
use bytes::Bytes;
use parquet::arrow::arrow_reader::ArrowReaderMetadata;

use super::error::{Result, StoreError, schema_or_parquet};
use super::manifest::{self, ShardFile, ShardManifest};
use super::tables::{self, TableLayout};

/// Parsed shards and footers kept by one `Dataset` (and its clones), at most this many bytes
/// (estimated) besides the one in use.
const CACHE_BYTES: usize = 256 << 20;

/// Recently used shards of one dataset directory.
pub(crate) struct ShardCache {
    dir: PathBuf,
    inner: Mutex<Inner>,
}

#[derive(Default)]
struct Inner {
    map: HashMap<String, (Arc<ShardHandle>, u64), foldhash::fast::RandomState>,
    clock: u64,
}

impl std::fmt::Debug for ShardCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = lock(&self.inner).map.len();
        f.debug_struct("ShardCache")
            .field("dir", &self.dir)
            .field("cached_shards", &n)
            .finish()
    }
}

impl ShardCache {
    pub(crate) fn new(dir: &Path) -> Self {
        ShardCache {
            dir: dir.to_path_buf(),
            inner: Mutex::new(Inner::default()),
        }
    }

    /// The shard named `name`, loading its `shard.json` if it is not cached.
    pub(crate) fn handle(&self, name: &str) -> Result<Arc<ShardHandle>> {
        {
            let mut inner = lock(&self.inner);
            inner.clock += 1;
            let now = inner.clock;
            if let Some((h, used)) = inner.map.get_mut(name) {
                *used = now;
                return Ok(h.clone());
            }
        }
        if manifest::parse_shard_dir_name(name).is_none() {
            return Err(StoreError::BadManifest {
                path: manifest::shards_dir(&self.dir).join(name),
                message: "not a shard name (expected shard-NNNNNN)".into(),
            });
        }
        let handle = Arc::new(ShardHandle::open(
            &manifest::shards_dir(&self.dir).join(name),
        )?);
        let mut inner = lock(&self.inner);
        inner.clock += 1;
        let now = inner.clock;
        inner.map.insert(name.to_string(), (handle.clone(), now));
        // Evict the least recently used until the rest fits (the one just loaded stays).
        loop {
            let total: usize = inner.map.values().map(|(h, _)| h.memory()).sum();
            if total <= CACHE_BYTES || inner.map.len() <= 1 {
                break;
            }
            let oldest = inner
                .map
                .iter()
                .filter(|(k, _)| k.as_str() != name)
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| k.clone());
            match oldest {
                Some(k) => {
                    inner.map.remove(&k);
                }
                None => break,
            }
        }
        Ok(handle)
    }

    /// Forgets a shard (its `shard.json` changed on disk).
    pub(crate) fn invalidate(&self, name: &str) {
        lock(&self.inner).map.remove(name);
    }
}

/// An open shard: its manifest, the footers of the tables read so far, and the last few row
/// groups decoded.
pub(crate) struct ShardHandle {
    dir: PathBuf,
    manifest: ShardManifest,
    manifest_bytes: usize,
    /// Row group of each member, and the first row of each row group.
    group_of: Vec<usize>,
    group_first_row: Vec<u64>,
    tables: Mutex<HashMap<String, Arc<OpenTable>, foldhash::fast::RandomState>>,
    /// Held while a footer loads, so threads reading one shard load it once.
    loading: Mutex<()>,
}

/// Decoded row groups kept per table: a scan decodes each once, a reader of one episode
/// decodes one.
const DECODED_PER_TABLE: usize = 4;

struct OpenTable {
    file: fs::File,
    entry: ShardFile,
    meta: ArrowReaderMetadata,
    layout: TableLayout,
    memory: usize,
    /// (row group, projection) → the decoded row group, most recent last.
    decoded: Mutex<Vec<(DecodedKey, RecordBatch)>>,
}

/// A decoded row group: its index and the columns read (`None`: all).
type DecodedKey = (usize, Option<Vec<String>>);

impl ShardHandle {
    fn open(dir: &Path) -> Result<Self> {
        let path = dir.join(manifest::SHARD_FILE);
        // Reading checks the counts: the row groups hold exactly the members, whose rows are
        // contiguous.
        let manifest = manifest::read_shard_manifest(dir)?;
        let manifest_bytes = fs::metadata(&path).map(|m| m.len() as usize).unwrap_or(0);
        let mut group_of = Vec::with_capacity(manifest.episodes.len());
        let mut group_first_row = Vec::with_capacity(manifest.row_groups.len());
        for (g, &n) in manifest.row_groups.iter().enumerate() {
            group_first_row.push(
                manifest
                    .episodes
                    .get(group_of.len())
                    .map_or(0, |m| m.row_offset),
            );
            group_of.extend(std::iter::repeat_n(g, n as usize));
        }
        Ok(ShardHandle {
            dir: dir.to_path_buf(),
            manifest,
            manifest_bytes,
            group_of,
            group_first_row,
            tables: Mutex::new(HashMap::default()),
            loading: Mutex::new(()),
        })
    }

    pub(crate) fn manifest(&self) -> &ShardManifest {
        &self.manifest
    }

    fn memory(&self) -> usize {
        // Parsed JSON is a few times its text; footers and decoded row groups count theirs.
        3 * self.manifest_bytes
            + lock(&self.tables)
                .values()
                .map(|t| {
                    t.memory
                        + lock(&t.decoded)
                            .iter()
                            .map(|(_, b)| b.get_array_memory_size())
                            .sum::<usize>()
                })
                .sum::<usize>()
    }

    fn table(&self, name: &str, schema: &SchemaRef) -> Result<Arc<OpenTable>> {
        if let Some(t) = lock(&self.tables).get(name) {
            return Ok(t.clone());
        }
        let _loading = lock(&self.loading);
        if let Some(t) = lock(&self.tables).get(name) {
            return Ok(t.clone());
        }
        let path = self.dir.join(name);
        let bad = |message: String| StoreError::BadManifest {
            path: self.dir.join(manifest::SHARD_FILE),
            message,
        };
        let entry = self
            .manifest
            .file(name)
            .cloned()
            .ok_or_else(|| bad(format!("shard lists no file {name}")))?;
        let file =
            fs::File::open(&path).map_err(|e| StoreError::io("opening a shard table", &path, e))?;
        let len = file
            .metadata()
            .map_err(|e| StoreError::io("reading a shard table's size", &path, e))?
            .len();
        if len != entry.size_bytes {
            return Err(StoreError::Size {
                path,
                expected: entry.size_bytes,
                actual: len,
            });
        }
        if entry.tail_offset > len {
            return Err(bad(format!("footer of {name} starts past its end")));
        }
        let tail = read_at(&file, &path, entry.tail_offset, len - entry.tail_offset)?;
        check_range(&path, "footer", &entry.tail_sha256, &tail)?;
        let meta = tables::parse_footer(Bytes::from(tail), entry.tail_offset, len, schema)
            .map_err(|e| schema_or_parquet(&path, e))?;
        let layout = tables::table_layout(meta.metadata(), len)
            .map_err(|e| StoreError::parquet(&path, e))?;
        let groups = self.manifest.row_groups.len();
        if layout.tail_offset != entry.tail_offset
            || layout.row_groups.len() != groups
            || entry.row_groups.len() != groups
        {
            return Err(bad(format!(
                "{name} has {} row groups ending at {}, shard.json lists {groups} row groups, {} checksums and a footer at {}",
                layout.row_groups.len(),
                layout.tail_offset,
                entry.row_groups.len(),
                entry.tail_offset
            )));
        }
        check_group_rows(&self.manifest, meta.metadata(), name).map_err(bad)?;
        let memory = meta.metadata().memory_size() + 24 * layout.row_groups.len();
        let table = Arc::new(OpenTable {
            file,
            entry,
            meta,
            layout,
            memory,
            decoded: Mutex::new(Vec::new()),
        });
        lock(&self.tables).insert(name.to_string(), table.clone());
        Ok(table)
    }

    /// Member `member`'s rows of table `name` (only `columns` if given), from its row group
    /// checked against its SHA-256.
    pub(crate) fn read(
        &self,
        name: &str,
        schema: &SchemaRef,
        member: usize,
        columns: Option<&[&str]>,
    ) -> Result<(PathBuf, Vec<RecordBatch>)> {
        let path = self.dir.join(name);
        let t = self.table(name, schema)?;
        let m = self
            .manifest
            .episodes
            .get(member)
            .ok_or_else(|| StoreError::BadManifest {
                path: self.dir.join(manifest::SHARD_FILE),
                message: format!("no member {member}"),
            })?;
        let g = self.group_of[member];
        // Compared without building the key: most reads of a scan hit the cache.
        let is_key = |(group, projection): &DecodedKey| {
            *group == g
                && match (projection, columns) {
                    (None, None) => true,
                    (Some(have), Some(want)) => {
                        have.iter().map(String::as_str).eq(want.iter().copied())
                    }
                    _ => false,
                }
        };
        let cached = {
            let mut decoded = lock(&t.decoded);
            match decoded.iter().position(|(k, _)| is_key(k)) {
                Some(i) => {
                    let hit = decoded.remove(i);
                    let batch = hit.1.clone();
                    decoded.push(hit);
                    Some(batch)
                }
                None => None,
            }
        };
        let batch = match cached {
            Some(b) => b,
            None => {
                let (start, end) = t.layout.row_groups[g];
                let bytes = read_at(&t.file, &path, start, end - start)?;
                check_range(
                    &path,
                    &format!("row group {g}"),
                    &t.entry.row_groups[g],
                    &bytes,
                )?;
                let batches = tables::read_row_group(
                    &t.meta,
                    Bytes::from(bytes),
                    start,
                    t.entry.size_bytes,
                    g,
                    columns,
                )
                .map_err(|e| schema_or_parquet(&path, e))?;
                let batch = match batches.as_slice() {
                    [one] => one.clone(),
                    _ => {
                        return Err(StoreError::parquet(
                            &path,
                            format!("row group {g} decoded into {} batches", batches.len()),
                        ));
                    }
                };
                let mut decoded = lock(&t.decoded);
                if decoded.len() >= DECODED_PER_TABLE {
                    decoded.remove(0);
                }
                let key = (
                    g,
                    columns.map(|c| c.iter().map(|s| s.to_string()).collect()),
                );
                decoded.push((key, batch.clone()));
                batch
            }
        };
        let local = m.row_offset.checked_sub(self.group_first_row[g]);
        let end = local.and_then(|l| l.checked_add(m.rows));
        let (Some(local), Some(end)) = (local, end) else {
            return Err(StoreError::BadManifest {
                path: self.dir.join(manifest::SHARD_FILE),
                message: format!("member {member} starts before its row group {g}"),
            });
        };
        let (local, rows) = (local as usize, m.rows as usize);
        if end > batch.num_rows() as u64 {
            return Err(StoreError::BadManifest {
                path: self.dir.join(manifest::SHARD_FILE),
                message: format!(
                    "member {member} (rows {}+{rows}) lies outside row group {g} of {name}",
                    m.row_offset
                ),
            });
        }
        Ok((path, vec![batch.slice(local, rows)]))
    }
}

/// Checks each row group's row count against its members' rows.
fn check_group_rows(
    shard: &ShardManifest,
    meta: &parquet::file::metadata::ParquetMetaData,
    name: &str,
) -> std::result::Result<(), String> {
    let mut member = 0usize;
    for (g, (rg, &n)) in meta.row_groups().iter().zip(&shard.row_groups).enumerate() {
        let members = member
            .checked_add(n as usize)
            .and_then(|end| shard.episodes.get(member..end))
            .ok_or_else(|| format!("row group {g} of {name} lists members past the last"))?;
        let rows = members
            .iter()
            .try_fold(0u64, |acc, m| acc.checked_add(m.rows))
            .ok_or_else(|| format!("the rows of row group {g} of {name} overflow"))?;
        if rg.num_rows() as u64 != rows {
            return Err(format!(
                "row group {g} of {name} has {} rows, its {n} members have {rows}",
                rg.num_rows()
            ));
        }
        member += n as usize;
    }
    Ok(())
}

fn check_range(path: &Path, what: &str, expected: &str, bytes: &[u8]) -> Result<()> {
    let actual = manifest::sha256_hex(bytes);
    if actual != expected {
        return Err(StoreError::RangeChecksum {
            path: path.to_path_buf(),
            listed_in: "shard.json",
            what: what.to_string(),
            expected: expected.to_string(),
            actual,
        });
    }
    Ok(())
}

#[cfg(unix)]
fn read_at(file: &fs::File, path: &Path, offset: u64, len: u64) -> Result<Vec<u8>> {
    use std::os::unix::fs::FileExt;
    let mut buf = vec![0u8; len as usize];
    file.read_exact_at(&mut buf, offset)
        .map_err(|e| StoreError::io("reading a shard table", path, e))?;
    Ok(buf)
}

#[cfg(not(unix))]
fn read_at(_file: &fs::File, path: &Path, offset: u64, len: u64) -> Result<Vec<u8>> {
    use std::io::{Read, Seek};
    let mut f =
        fs::File::open(path).map_err(|e| StoreError::io("opening a shard table", path, e))?;
    f.seek(std::io::SeekFrom::Start(offset))
        .map_err(|e| StoreError::io("reading a shard table", path, e))?;
    let mut buf = vec![0u8; len as usize];
    f.read_exact(&mut buf)
        .map_err(|e| StoreError::io("reading a shard table", path, e))?;
    Ok(buf)
}

/// Describes a finished shard table for `shard.json`: size, SHA-256, footer and row groups.
pub(crate) fn describe_table(path: &Path, name: &str, bytes: &Bytes) -> Result<ShardFile> {
    let meta = tables::parse_metadata(bytes).map_err(|e| StoreError::parquet(path, e))?;
    let layout = tables::table_layout(&meta, bytes.len() as u64)
        .map_err(|e| StoreError::parquet(path, e))?;
    Ok(ShardFile {
        name: name.to_string(),
        size_bytes: bytes.len() as u64,
        sha256: manifest::sha256_hex(bytes),
        tail_offset: layout.tail_offset,
        tail_sha256: manifest::sha256_hex(&bytes[layout.tail_offset as usize..]),
        row_groups: layout
            .row_groups
            .iter()
            .map(|&(s, e)| manifest::sha256_hex(&bytes[s as usize..e as usize]))
            .collect(),
    })
}

/// Checks a whole shard table held in memory against its `shard.json` entry: size, SHA-256,
/// layout, footer and every row group's checksum, and row counts against the members.
pub(crate) fn check_table(
    path: &Path,
    entry: &ShardFile,
    bytes: &Bytes,
    shard: &ShardManifest,
) -> Result<()> {
    manifest::check_bytes(
        path,
        &manifest::FileEntry {
            name: entry.name.clone(),
            size_bytes: entry.size_bytes,
            sha256: entry.sha256.clone(),
            chunks: None,
        },
        bytes,
    )?;
    let described = describe_table(path, &entry.name, bytes)?;
    let bad = |message: String| StoreError::BadManifest {
        path: path.to_path_buf(),
        message,
    };
    if described.tail_offset != entry.tail_offset || described.tail_sha256 != entry.tail_sha256 {
        return Err(bad("the footer does not match shard.json".into()));
    }
    if described.row_groups.len() != shard.row_groups.len() {
        return Err(bad(format!(
            "{} row groups, shard.json lists {}",
            described.row_groups.len(),
            shard.row_groups.len()
        )));
    }
    if let Some(g) = (0..described.row_groups.len())
        .find(|&g| entry.row_groups.get(g) != Some(&described.row_groups[g]))
    {
        return Err(bad(format!(
            "row group {g} does not match its checksum in shard.json"
        )));
    }
    let meta = tables::parse_metadata(bytes).map_err(|e| StoreError::parquet(path, e))?;
    check_group_rows(shard, &meta, &entry.name).map_err(bad)
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // The guarded maps stay consistent if a reader panicked while holding them.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}
