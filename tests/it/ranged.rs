//! Ranged reads: a random frame of a lazily mirrored video fetches its GOP and the container's
//! head and tail, checked chunk by chunk, and decodes exactly as the whole file does.

use std::fs;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use hbl::spec::{CameraKind, CameraSpec};
use hbl::store::video::{CodecProfile, VideoCodec};
use hbl::store::{
    CameraConfig, Dataset, EpisodeMeta, FileEntry, FileSource, Frame, StepInput, register_source,
    verify,
};

use crate::common::*;

const PX: u32 = 64;
const STEPS: usize = 79;

/// Serves the files of a complete dataset, counting what it hands out.
#[derive(Debug)]
struct CountingSource {
    full: PathBuf,
    chunk_bytes: AtomicU64,
    /// Calls of `fetch_chunks` (each may ask for several runs).
    chunk_requests: AtomicU64,
    /// Flips a bit of the next chunks it serves.
    corrupt: AtomicBool,
    /// Serves the next runs one byte short.
    short: AtomicBool,
}

impl CountingSource {
    fn path(&self, id: u64, name: &str) -> PathBuf {
        self.full
            .join("episodes")
            .join(hbl::store::manifest::episode_dir_name(id))
            .join(name)
    }

    fn take_counts(&self) -> (u64, u64) {
        (
            self.chunk_requests.swap(0, Ordering::SeqCst),
            self.chunk_bytes.swap(0, Ordering::SeqCst),
        )
    }
}

impl FileSource for CountingSource {
    fn fetch(&self, id: u64, entry: &FileEntry, dest: &Path) -> Result<(), String> {
        fs::copy(self.path(id, &entry.name), dest)
            .map(|_| ())
            .map_err(|e| e.to_string())
    }

    fn fetch_chunks(
        &self,
        id: u64,
        entry: &FileEntry,
        runs: &[Range<usize>],
    ) -> Option<Result<Vec<bytes::Bytes>, String>> {
        let c = entry.chunks.as_ref()?;
        let file = fs::read(self.path(id, &entry.name)).ok()?;
        self.chunk_requests.fetch_add(1, Ordering::SeqCst);
        let mut out = Vec::new();
        for run in runs {
            let start = c.range(run.start, entry.size_bytes).start as usize;
            let end = c.range(run.end - 1, entry.size_bytes).end as usize;
            let mut bytes = file[start..end].to_vec();
            if self.corrupt.load(Ordering::SeqCst) {
                bytes[0] ^= 0x20;
            }
            if self.short.load(Ordering::SeqCst) {
                bytes.pop();
            }
            self.chunk_bytes
                .fetch_add(bytes.len() as u64, Ordering::SeqCst);
            out.push(bytes.into());
        }
        Some(Ok(out))
    }

    fn reads_ranges(&self) -> bool {
        true
    }
}

fn camera(name: &str, kind: CameraKind, profile: CodecProfile) -> CameraConfig {
    CameraConfig {
        spec: CameraSpec {
            kind,
            ..CameraSpec::rgb(name, PX, PX)
        },
        profile,
    }
}

/// A pseudo-random pixel value (frames of noise do not compress, so videos span many chunks).
fn noise(step: usize, i: usize) -> u8 {
    let mut x = (step as u64) << 32 | i as u64;
    x = x.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    x ^= x >> 29;
    (x.wrapping_mul(0xbf58_476d_1ce4_e5b9) >> 56) as u8
}

fn rgb(step: usize) -> Vec<u8> {
    (0..(PX * PX * 3) as usize)
        .map(|i| noise(step, i) / 2 + if (i / 3) % 64 < 32 { 100 } else { 20 })
        .collect()
}

fn depth(step: usize) -> Vec<f32> {
    (0..(PX * PX) as usize)
        .map(|i| 80.0 + f32::from(noise(step, i)) * 0.1)
        .collect()
}

/// One episode of `STEPS` steps seen by an H.264, an AV1, an FFV1 and a depth camera.
fn full_dataset(dir: &Path) -> u64 {
    assert!(
        VideoCodec::Av1.is_available(),
        "libsvtav1 is not in the linked FFmpeg; run scripts/setup.sh"
    );
    let w = create(
        dir,
        vec![
            camera("h264", CameraKind::Rgb, CodecProfile::h264()),
            camera("av1", CameraKind::Rgb, CodecProfile::av1()),
            camera("ffv1", CameraKind::Rgb, CodecProfile::ffv1()),
            camera("depth", CameraKind::Depth, CodecProfile::depth()),
        ],
    );
    let spec = synthetic_spec();
    let meta = EpisodeMeta {
        seed: 1,
        policy: "test".into(),
    };
    let mut ep = w.begin_episode(meta, None).unwrap();
    let id = ep.id();
    let (f, d) = (rgb(0), depth(0));
    let frames = [
        Frame::Rgb(&f),
        Frame::Rgb(&f),
        Frame::Rgb(&f),
        Frame::Depth(&d),
    ];
    ep.reset(&obs(id, 0), &sim(id, 0), &frames).unwrap();
    for k in 1..=STEPS {
        let (f, d) = (rgb(k), depth(k));
        let a = (k % 15) as u32;
        ep.step(StepInput {
            action_index: a,
            action: &spec.action.values(a).unwrap(),
            reward: 0.0,
            observation: &obs(id, k),
            sim_state: &sim(id, k),
            frames: &[
                Frame::Rgb(&f),
                Frame::Rgb(&f),
                Frame::Rgb(&f),
                Frame::Depth(&d),
            ],
            terminated: false,
            truncated: k == STEPS,
        })
        .unwrap();
    }
    ep.commit(false).unwrap();
    id
}

/// A mirror of `full` holding its manifest and commit records only, its files served by a
/// `CountingSource`.
fn lazy_mirror(full: &Path, lazy: &Path) -> Arc<CountingSource> {
    fs::create_dir_all(lazy.join("episodes")).unwrap();
    fs::copy(full.join("manifest.json"), lazy.join("manifest.json")).unwrap();
    for ep in fs::read_dir(full.join("episodes")).unwrap() {
        let ep = ep.unwrap();
        let to = lazy.join("episodes").join(ep.file_name());
        fs::create_dir_all(&to).unwrap();
        fs::copy(ep.path().join("commit.json"), to.join("commit.json")).unwrap();
    }
    let source = Arc::new(CountingSource {
        full: full.to_path_buf(),
        chunk_bytes: AtomicU64::new(0),
        chunk_requests: AtomicU64::new(0),
        corrupt: AtomicBool::new(false),
        short: AtomicBool::new(false),
    });
    register_source(lazy, source.clone());
    source
}

/// Frame `k` of `camera` as bytes, whatever its kind.
fn read(ds: &Dataset, reader: &mut hbl::store::FrameReader, camera: &str, k: u32) -> Vec<u8> {
    match ds.camera(camera).unwrap().spec.kind {
        CameraKind::Rgb => {
            let mut buf = vec![0u8; (PX * PX * 3) as usize];
            reader.read_rgb(k, &mut buf).unwrap();
            buf
        }
        CameraKind::Depth => {
            let mut buf = vec![0f32; (PX * PX) as usize];
            reader.read_depth(k, &mut buf).unwrap();
            buf.iter().flat_map(|v| v.to_le_bytes()).collect()
        }
    }
}

/// The full dataset (`full`) and its lazy mirror (`lazy`) under a new directory: the
/// directory, the episode's id, the mirror's source and the mirror opened.
fn mirrored() -> (tempfile::TempDir, u64, Arc<CountingSource>, Dataset) {
    let tmp = tempfile::tempdir().unwrap();
    let (full, lazy) = (tmp.path().join("full"), tmp.path().join("lazy"));
    let id = full_dataset(&full);
    let source = lazy_mirror(&full, &lazy);
    let ds = Dataset::open(&lazy).unwrap();
    (tmp, id, source, ds)
}

#[test]
fn a_random_frame_of_a_lazy_mirror_fetches_its_gop_and_decodes_as_the_whole_file() {
    let (tmp, id, source, ds) = mirrored();
    let lazy = tmp.path().join("lazy");
    let whole = Dataset::open(&tmp.path().join("full")).unwrap();
    let record = ds.episode(id).unwrap().clone();
    for camera in ["h264", "av1", "ffv1", "depth"] {
        let ext = ds.camera(camera).unwrap().profile.file_extension();
        let name = format!("cam-{camera}.{ext}");
        let entry = record.file(&name).unwrap();
        let chunks = entry
            .chunks
            .as_ref()
            .expect("a video of many chunks lists their digests");
        assert!(chunks.len() >= 4, "{camera}: {} chunks", chunks.len());
        let mut expected = whole.frames(id, camera).unwrap();
        let mut reader = ds.frames(id, camera).unwrap();
        let (_, opened) = source.take_counts();
        let mut fetched = opened;
        for k in [43u32, 5, 78, 44, 0] {
            assert_eq!(
                read(&ds, &mut reader, camera, k),
                read(&whole, &mut expected, camera, k),
                "{camera}: frame {k} read in parts is the frame of the whole file"
            );
            let (requests, bytes) = source.take_counts();
            assert!(
                requests <= 1,
                "{camera}: frame {k} took {requests} requests"
            );
            fetched += bytes;
            if k == 43 {
                assert!(
                    (opened + bytes) * 2 < entry.size_bytes,
                    "{camera}: opening and reading one frame fetched {} of {} bytes",
                    opened + bytes,
                    entry.size_bytes
                );
            }
        }
        let dir = ds.episode_dir(id);
        assert!(!dir.join(&name).exists(), "{camera}: not complete yet");
        // Reading the episode from its start fetches the rest and puts the file in place.
        let mut reader = ds.frames(id, camera).unwrap();
        let mut k = 0;
        while match ds.camera(camera).unwrap().spec.kind {
            CameraKind::Rgb => reader.next_rgb(&mut vec![0u8; (PX * PX * 3) as usize]),
            CameraKind::Depth => reader.next_depth(&mut vec![0f32; (PX * PX) as usize]),
        }
        .unwrap()
        {
            k += 1;
        }
        assert_eq!(k, STEPS + 1);
        let (_, rest) = source.take_counts();
        assert_eq!(
            fetched + rest,
            entry.size_bytes,
            "{camera}: each chunk fetched once"
        );
        assert!(
            dir.join(&name).exists(),
            "{camera}: the whole file is in place"
        );
        assert!(!dir.join(format!(".partial-{name}")).exists());
    }
    // With the tables fetched too, the mirror is a complete dataset.
    ds.read_steps(id).unwrap();
    ds.read_rewards(id, "v1").unwrap();
    let report = verify(&lazy).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
}

#[test]
fn a_damaged_chunk_is_refused_on_the_wire_and_fetched_again_from_disk() {
    let (_tmp, id, source, ds) = mirrored();
    let mut buf = vec![0u8; (PX * PX * 3) as usize];
    let size = ds
        .episode(id)
        .unwrap()
        .file("cam-ffv1.mkv")
        .unwrap()
        .size_bytes;
    // A frame the video does not have is refused without fetching more than its head.
    let mut reader = ds.frames(id, "ffv1").unwrap();
    let err = reader.read_rgb(500, &mut buf).unwrap_err().to_string();
    assert!(
        err.contains("frame 500 requested") && err.contains("80 frames"),
        "{err}"
    );
    let (_, head) = source.take_counts();
    assert!(head * 4 < size, "{head} of {size} bytes");
    // A chunk that arrives damaged is refused, naming the chunk and the file.
    source.corrupt.store(true, Ordering::SeqCst);
    let mut reader = ds.frames(id, "ffv1").unwrap();
    let err = reader
        .read_rgb(20, &mut buf)
        .expect_err("a damaged chunk is refused");
    let text = err.to_string();
    assert!(
        text.contains("checksum mismatch: chunk ") && text.contains("cam-ffv1.mkv"),
        "{text}"
    );
    source.corrupt.store(false, Ordering::SeqCst);
    // A reply shorter than the bytes asked for is refused too, naming the file.
    source.short.store(true, Ordering::SeqCst);
    let err = ds
        .frames(id, "ffv1")
        .unwrap()
        .read_rgb(20, &mut buf)
        .expect_err("a short reply is refused")
        .to_string();
    assert!(
        err.contains("cannot fetch a file of a remote dataset: bytes ")
            && err.contains("came back as")
            && err.contains("cam-ffv1.mkv"),
        "{err}"
    );
    source.short.store(false, Ordering::SeqCst);
    let mut reader = ds.frames(id, "ffv1").unwrap();
    reader.read_rgb(20, &mut buf).unwrap();
    assert_eq!(buf, rgb(20), "FFV1 is lossless");
    // A chunk damaged on disk (a crash mid-write) is hashed before use and fetched again.
    let partial = ds.episode_dir(id).join(".partial-cam-ffv1.mkv");
    let mut bytes = fs::read(&partial).unwrap();
    let (_, served) = source.take_counts();
    assert!(served > 0);
    let at = bytes.len() - 100;
    bytes[at] ^= 1;
    fs::write(&partial, &bytes).unwrap();
    let mut reader = ds.frames(id, "ffv1").unwrap();
    reader.read_rgb(20, &mut buf).unwrap();
    assert_eq!(buf, rgb(20));
    let (requests, again) = source.take_counts();
    assert_eq!(requests, 1, "only the damaged chunk is fetched again");
    let chunk_bytes = ds.episode(id).unwrap().file("cam-ffv1.mkv").unwrap();
    assert!(
        again <= chunk_bytes.chunks.as_ref().unwrap().chunk_bytes,
        "{again}"
    );
    // The cache's bound evicting the partial copy while it is read loses nothing: what the
    // open copy holds, completed, goes in place.
    fs::remove_file(&partial).unwrap();
    reader.prefetch(0..80).unwrap();
    let whole = ds.episode_dir(id).join("cam-ffv1.mkv");
    hbl::store::manifest::check_file(&whole, chunk_bytes).unwrap();
    reader.read_rgb(61, &mut buf).unwrap();
    assert_eq!(buf, rgb(61));
}

#[test]
fn verify_names_a_chunk_digest_that_disagrees_with_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let full = tmp.path().join("full");
    let id = full_dataset(&full);
    assert!(verify(&full).unwrap().is_ok());
    let commit = full
        .join("episodes")
        .join(hbl::store::manifest::episode_dir_name(id))
        .join("commit.json");
    let mut record: serde_json::Value =
        serde_json::from_slice(&fs::read(&commit).unwrap()).unwrap();
    let files = record["files"].as_array_mut().unwrap();
    let video = files
        .iter_mut()
        .find(|f| f["name"] == "cam-h264.mp4")
        .unwrap();
    let digest = &mut video["chunks"]["sha256"][2];
    *digest = serde_json::Value::String("0".repeat(64));
    fs::write(&commit, serde_json::to_vec_pretty(&record).unwrap()).unwrap();
    let report = verify(&full).unwrap();
    let problems = format!("{:?}", report.problems);
    assert!(!report.is_ok(), "{problems}");
    assert!(
        problems.contains("chunk 2 (bytes") && problems.contains("cam-h264.mp4"),
        "{problems}"
    );
    // Digests of another chunk size than the file's are refused, by verify and by a reader
    // in parts, before any part is fetched.
    let files = record["files"].as_array_mut().unwrap();
    let video = files
        .iter_mut()
        .find(|f| f["name"] == "cam-h264.mp4")
        .unwrap();
    video["chunks"]["chunk_bytes"] = serde_json::json!(1u64 << 62);
    fs::write(&commit, serde_json::to_vec_pretty(&record).unwrap()).unwrap();
    let problems = format!("{:?}", verify(&full).unwrap().problems);
    assert!(
        problems.contains("chunk digests of 4611686018427387904 bytes for a file of"),
        "{problems}"
    );
    let lazy = tmp.path().join("lazy");
    let source = lazy_mirror(&full, &lazy);
    let ds = Dataset::open(&lazy).unwrap();
    let err = ds.frames(id, "h264").err().unwrap().to_string();
    assert!(
        err.contains("chunk digests of 4611686018427387904 bytes"),
        "{err}"
    );
    assert_eq!(source.take_counts(), (0, 0));
}

#[test]
fn a_reader_whose_partial_copy_another_completed_reads_the_whole_file() {
    let (tmp, id, source, ds) = mirrored();
    let whole = Dataset::open(&tmp.path().join("full")).unwrap();
    let mut buf = vec![0u8; (PX * PX * 3) as usize];
    let mut expected = whole.frames(id, "h264").unwrap();
    let mut want = vec![0u8; buf.len()];
    // Two readers share one partial copy; the first reads the episode through and completes it.
    let mut second = ds.frames(id, "h264").unwrap();
    second.read_rgb(10, &mut buf).unwrap();
    let mut first = ds.frames(id, "h264").unwrap();
    first.read_rgb(43, &mut buf).unwrap();
    first.prefetch(0..80).unwrap();
    let dir = ds.episode_dir(id);
    assert!(dir.join("cam-h264.mp4").exists() && !dir.join(".partial-cam-h264.mp4").exists());
    source.take_counts();
    // The second finds the file in place and reads it, fetching nothing more.
    second.read_rgb(70, &mut buf).unwrap();
    expected.read_rgb(70, &mut want).unwrap();
    assert_eq!(buf, want);
    assert_eq!(source.take_counts(), (0, 0));
    // A reader whose copy another process replaced by the whole file (as a pull does: the
    // file put in place, the partial copy removed) reads that file instead of its own copy.
    let mut third = ds.frames(id, "av1").unwrap();
    third.read_rgb(5, &mut buf).unwrap();
    let full_video = tmp.path().join("full").join("episodes");
    let full_video = full_video
        .join(hbl::store::manifest::episode_dir_name(id))
        .join("cam-av1.mp4");
    fs::copy(&full_video, dir.join("cam-av1.mp4")).unwrap();
    fs::remove_file(dir.join(".partial-cam-av1.mp4")).unwrap();
    source.take_counts();
    third.read_rgb(60, &mut buf).unwrap();
    let mut expected = whole.frames(id, "av1").unwrap();
    expected.read_rgb(60, &mut want).unwrap();
    assert_eq!(buf, want);
    assert_eq!(source.take_counts(), (0, 0));
}
