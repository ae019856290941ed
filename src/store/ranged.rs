//! Ranged reads of a lazily mirrored video: a random frame read fetches the bytes it needs, not
//! the whole file.
//!
//! A video whose commit record lists chunk digests (`manifest::ChunkDigests`), of a dataset whose
//! source reads ranges (`FileSource::fetch_chunks`), is fetched into a partial copy beside its
//! final name (`.partial-<name>`: the file's full size, chunks not fetched yet left as zeros).
//! Which bytes a frame needs comes from the frame index: the container's head (everything before
//! the first packets) and tail (from the last packet on: an MP4's `moov`, a Matroska file's cues)
//! once, then for frame `k` every byte from the end of the packet before its keyframe through
//! the packet `LOOKAHEAD_PACKETS` after it. Each chunk is hashed against its digest
//! before it is used — one already on disk as much as one just fetched — so a chunk of zeros, or
//! one a crash left half-written, is fetched again rather than trusted. Once every chunk is
//! there the whole file is checked as any listed file is and renamed to its final name.

use std::fs;
use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::error::{Result, StoreError};
use super::manifest::{self, ChunkDigests, FileEntry};
use super::source::FileSource;
use super::video::FrameIndexEntry;

/// The name of a partial copy: this, then the file's name, beside it.
pub const PARTIAL_PREFIX: &str = ".partial-";

/// Where the partial copy of the file at `final_path` is kept.
pub fn partial_path(final_path: &Path) -> PathBuf {
    let name = final_path
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    final_path.with_file_name(format!("{PARTIAL_PREFIX}{name}"))
}

/// Packets past the one asked for that a frame read also fetches: a single-threaded decoder
/// reads at most one more before it returns a frame, and the demuxer looks at the next packet's
/// header.
const LOOKAHEAD_PACKETS: usize = 2;
/// Packets at the start that opening the file reads (the demuxer probes the stream).
const PROBE_PACKETS: usize = 4;

/// A video being fetched chunk by chunk.
#[derive(Debug)]
pub(crate) struct PartialFile {
    source: Arc<dyn FileSource>,
    id: u64,
    entry: FileEntry,
    chunks: ChunkDigests,
    /// Where the file goes once complete.
    final_path: PathBuf,
    /// The partial copy.
    path: PathBuf,
    file: fs::File,
    /// Chunks hashed to their digests on disk.
    present: Vec<bool>,
}

impl PartialFile {
    /// The partial copy of episode `id`'s file `entry`, whose final place is `final_path`
    /// (created, or the one an earlier reader left); `None` where the entry lists no chunk
    /// digests or the source reads whole files only.
    pub(crate) fn open(
        source: &Arc<dyn FileSource>,
        id: u64,
        entry: &FileEntry,
        final_path: &Path,
    ) -> Result<Option<Self>> {
        // A file of one chunk (hbl lists no digests for it) is as well fetched whole.
        let Some(chunks) = entry.chunks.clone().filter(|c| c.len() > 1) else {
            return Ok(None);
        };
        if !source.reads_ranges() {
            return Ok(None);
        }
        manifest::check_chunk_layout(final_path, entry, &chunks)?;
        let path = partial_path(final_path);
        let file = fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| StoreError::io("opening a partial copy of a remote video", &path, e))?;
        let len = file
            .metadata()
            .map_err(|e| StoreError::io("reading a partial copy's size", &path, e))?
            .len();
        if len != entry.size_bytes {
            file.set_len(entry.size_bytes)
                .map_err(|e| StoreError::io("sizing a partial copy of a remote video", &path, e))?;
        }
        Ok(Some(Self {
            source: Arc::clone(source),
            id,
            present: vec![false; chunks.len()],
            entry: entry.clone(),
            chunks,
            final_path: final_path.to_path_buf(),
            path,
            file,
        }))
    }

    /// The partial copy, for a decoder.
    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// The whole file's size.
    pub(crate) fn size_bytes(&self) -> u64 {
        self.entry.size_bytes
    }

    /// Makes the bytes of `ranges` present and checked, fetching the chunks that are not;
    /// whether any was fetched.
    pub(crate) fn ensure(&mut self, ranges: &[Range<u64>]) -> Result<bool> {
        let mut wanted: Vec<usize> = Vec::new();
        for r in ranges.iter().filter(|r| r.start < r.end) {
            let first = (r.start / self.chunks.chunk_bytes) as usize;
            let last = ((r.end - 1) / self.chunks.chunk_bytes) as usize;
            wanted.extend(first..=last.min(self.chunks.len() - 1));
        }
        wanted.sort_unstable();
        wanted.dedup();
        let mut missing = Vec::new();
        for c in wanted {
            if !self.present[c] && !self.on_disk(c)? {
                missing.push(c);
            }
        }
        if !missing.is_empty() {
            self.fetch(&runs(&missing))?;
        }
        Ok(!missing.is_empty())
    }

    /// Whether the whole file is in its final place already (another reader completed it).
    pub(crate) fn completed_elsewhere(&self) -> bool {
        self.final_path.exists()
    }

    /// Whether every chunk is present.
    pub(crate) fn is_complete(&self) -> bool {
        self.present.iter().all(|&p| p)
    }

    /// Fetches every chunk not present yet, checks the whole file as any listed file is checked
    /// and puts it in its final place: the path to read it at.
    pub(crate) fn complete(mut self) -> Result<PathBuf> {
        if self.completed_elsewhere() {
            // Another reader of the mirror (or a pull) put the whole file in place: this copy
            // is of no use, and another reader of it opens the whole file too.
            manifest::check_file(&self.final_path, &self.entry)?;
            let _ = fs::remove_file(&self.path);
            return Ok(self.final_path);
        }
        let whole = 0..self.entry.size_bytes;
        self.ensure(std::slice::from_ref(&whole))?;
        if self.completed_elsewhere() {
            manifest::check_file(&self.final_path, &self.entry)?;
        } else if self.path.exists() {
            manifest::check_file(&self.path, &self.entry)?;
            fs::rename(&self.path, &self.final_path).map_err(|e| {
                StoreError::io("putting a fetched video in place", &self.final_path, e)
            })?;
        } else {
            // The cache's bound evicted the copy while it was read: what the open file holds
            // goes in place.
            let mut bytes = vec![0u8; self.entry.size_bytes as usize];
            self.file.read_exact_at(&mut bytes, 0).map_err(|e| {
                StoreError::io("reading a partial copy of a remote video", &self.path, e)
            })?;
            manifest::check_bytes(&self.final_path, &self.entry, &bytes)?;
            let tmp = self.final_path.with_file_name(format!(
                ".{}.fetch-{}",
                self.entry.name,
                std::process::id()
            ));
            manifest::write_synced(&tmp, &bytes)?;
            fs::rename(&tmp, &self.final_path).map_err(|e| {
                StoreError::io("putting a fetched video in place", &self.final_path, e)
            })?;
        }
        tracing::debug!(episode = self.id, file = %self.entry.name, "every chunk fetched: the file is in place");
        Ok(self.final_path)
    }

    /// Whether chunk `c` on disk hashes to its digest (marked present if so).
    fn on_disk(&mut self, c: usize) -> Result<bool> {
        let range = self.chunks.range(c, self.entry.size_bytes);
        let mut buf = vec![0u8; (range.end - range.start) as usize];
        self.file
            .read_exact_at(&mut buf, range.start)
            .map_err(|e| {
                StoreError::io("reading a partial copy of a remote video", &self.path, e)
            })?;
        let ok = manifest::sha256_hex(&buf) == self.chunks.sha256[c];
        self.present[c] |= ok;
        Ok(ok)
    }

    /// Fetches the runs of chunks `runs` (one call of the source), checks each chunk and
    /// writes them into the partial copy.
    fn fetch(&mut self, runs: &[Range<usize>]) -> Result<()> {
        let fetch_error = |message: String| StoreError::Fetch {
            path: self.final_path.clone(),
            message,
        };
        let fetched = self
            .source
            .fetch_chunks(self.id, &self.entry, runs)
            .ok_or_else(|| fetch_error("the source fetches whole files only".into()))?
            .map_err(fetch_error)?;
        if fetched.len() != runs.len() {
            return Err(fetch_error(format!(
                "{} runs of chunks came back for {}",
                fetched.len(),
                runs.len()
            )));
        }
        let size = self.entry.size_bytes;
        for (run, bytes) in runs.iter().zip(&fetched) {
            let Range { start, end } = self.chunks.run_range(run, size);
            if bytes.len() as u64 != end - start {
                return Err(fetch_error(format!(
                    "bytes {start}..{end} came back as {} bytes",
                    bytes.len()
                )));
            }
            if let Some((c, actual)) = self.chunks.first_mismatch(run, bytes, size) {
                return Err(manifest::chunk_mismatch(
                    &self.final_path,
                    &self.entry,
                    &self.chunks,
                    c,
                    &actual,
                ));
            }
            self.file.write_all_at(bytes, start).map_err(|e| {
                StoreError::io("writing a partial copy of a remote video", &self.path, e)
            })?;
            for c in run.clone() {
                self.present[c] = true;
            }
        }
        tracing::debug!(episode = self.id, file = %self.entry.name, ?runs, "fetched parts of a video");
        Ok(())
    }
}

/// Runs of consecutive chunk numbers in sorted `chunks`.
fn runs(chunks: &[usize]) -> Vec<Range<usize>> {
    let mut out: Vec<Range<usize>> = Vec::new();
    for &c in chunks {
        match out.last_mut() {
            Some(r) if r.end == c => r.end = c + 1,
            _ => out.push(c..c + 1),
        }
    }
    out
}

/// The bytes a decoder reads for frames `frames` of a file of `size_bytes` with `index`, the
/// container's head and tail included; `None` where the index's packets are not laid out in
/// frame order within the file (then the whole file is needed).
pub(crate) fn frame_ranges(
    index: &[FrameIndexEntry],
    frames: Range<usize>,
    size_bytes: u64,
) -> Option<Vec<Range<u64>>> {
    let n = index.len();
    let laid_out = index
        .windows(2)
        .all(|w| w[0].byte_offset + u64::from(w[0].size_bytes) <= w[1].byte_offset)
        && index
            .last()
            .is_some_and(|e| e.byte_offset + u64::from(e.size_bytes) <= size_bytes);
    if !laid_out || frames.start >= frames.end || frames.end > n {
        return None;
    }
    // From the end of packet i - 1 (the start of the file for the first).
    let start_of = |i: usize| {
        i.checked_sub(1)
            .map_or(0, |p| index[p].byte_offset + u64::from(index[p].size_bytes))
    };
    // To the start of packet i + 1 (the end of the file for the last).
    let end_of = |i: usize| index.get(i + 1).map_or(size_bytes, |e| e.byte_offset);
    let keyframe = index[..=frames.start].iter().rposition(|e| e.keyframe)?;
    let last = (frames.end - 1 + LOOKAHEAD_PACKETS).min(n - 1);
    Some(vec![
        0..end_of(PROBE_PACKETS.min(n - 1)),
        index[n - 1].byte_offset..size_bytes,
        start_of(keyframe)..end_of(last),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(frame: u32, keyframe: bool, byte_offset: u64, size_bytes: u32) -> FrameIndexEntry {
        FrameIndexEntry {
            frame,
            pts: i64::from(frame),
            dts: i64::from(frame),
            keyframe,
            byte_offset,
            size_bytes,
        }
    }

    #[test]
    fn a_frame_needs_the_head_the_tail_and_its_gop_up_to_the_lookahead() {
        // 20 packets of 100 bytes from byte 1000, a keyframe every 5, a tail of 500 bytes.
        let index: Vec<_> = (0..20)
            .map(|i| entry(i, i % 5 == 0, 1000 + 100 * u64::from(i), 90))
            .collect();
        let size = 1000 + 2000 + 500;
        let ranges = frame_ranges(&index, 12..13, size).unwrap();
        assert_eq!(ranges[0], 0..1500, "head through the probed packets");
        assert_eq!(ranges[1], 2900..size, "the last packet and the tail");
        assert_eq!(
            ranges[2],
            1990..2500,
            "after packet 9 to the start of packet 15"
        );
        // The end of the file bounds the lookahead.
        assert_eq!(frame_ranges(&index, 19..20, size).unwrap()[2], 2490..size);
        assert!(frame_ranges(&index, 0..21, size).is_none());
        let mut shuffled = index.clone();
        shuffled.swap(3, 4);
        assert!(frame_ranges(&shuffled, 12..13, size).is_none());
        assert_eq!(runs(&[1, 2, 3, 7, 9, 10]), vec![1..4, 7..8, 9..11]);
    }
}
