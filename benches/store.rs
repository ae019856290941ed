//! Store benchmark: writes and reads 10,000 steps with one 224×224 RGB camera (Needle-Master-like
//! frames: flat background, gates, a moving needle triangle and its thread) and a 6-float state,
//! then prints steps/s written, frames/s decoded sequentially, random frame-access latency,
//! state-only read steps/s, bytes per step and peak memory; finally writes 20,000 more steps to
//! show whether peak memory grows with dataset length.
//!
//! Then compaction (`hbl store compact`), twice: 2,000 state-only Needle Master episodes
//! recorded once (short ones with `ou:expert`, 150-step ones with `straight`), copied, one
//! copy compacted; state-only read steps/s (a fresh `Dataset`'s first pass, and passes over an
//! open one), full step-table read steps/s, and `reshape` steps/s (reward v2, the whole
//! `hbl reshape` code path: open, read, compute, write, manifest, card) on the loose and the
//! compacted copy of the same data.
//!
//! `cargo bench --bench store` (set `HBL_BENCH_STEPS` to change the 10,000 and
//! `HBL_BENCH_EPISODES` the 2,000; `HBL_BENCH_ONLY=compact` runs only the compaction part).

use std::time::Instant;

use hbl::spec::{ActionDim, ActionSpec, CameraSpec, DType, EnvSpec, FieldSpec};
use hbl::store::video::CodecProfile;
use hbl::store::{
    CameraConfig, Dataset, DatasetConfig, DatasetWriter, EpisodeMeta, Frame, RewardVersion, Shard,
    StepInput,
};
use rand::{Rng, SeedableRng};
use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Stroke, Transform};

const SIZE: u32 = 224;
const EPISODE_STEPS: usize = 150;

fn spec() -> EnvSpec {
    EnvSpec {
        name: "bench:needle-like".into(),
        version: 1,
        state_dim: 6,
        state_names: vec![],
        action: ActionSpec {
            dims: vec![ActionDim {
                name: "steer".into(),
                bins: 51,
                low: -1.0,
                high: 1.0,
            }],
        },
        control_period_ns: 200_000_000,
        max_steps: 150,
        sim_state_fields: vec![
            FieldSpec::new("x_px", DType::F64, 1),
            FieldSpec::new("y_px", DType::F64, 1),
            FieldSpec::new("w_rad", DType::F64, 1),
            FieldSpec::new("next_gate", DType::I32, 1),
            FieldSpec::new("gate_status", DType::I32, 2),
        ],
    }
}

/// Draws a needle-like frame: background, two gates with caps, thread, needle triangle.
fn render(pix: &mut Pixmap, trail: &[(f32, f32)], heading: f32, out: &mut Vec<u8>) {
    pix.fill(Color::from_rgba8(99, 153, 174, 255));
    let mut paint = Paint::default();
    paint.anti_alias = false;
    let rect = |x: f32, y: f32, w: f32, h: f32| {
        PathBuilder::from_rect(tiny_skia::Rect::from_xywh(x, y, w, h).expect("rect"))
    };
    for gx in [80.0f32, 130.0] {
        paint.set_color_rgba8(251, 216, 114, 255);
        pix.fill_path(
            &rect(gx, 90.0, 15.0, 45.0),
            &paint,
            FillRule::Winding,
            Transform::identity(),
            None,
        );
        paint.set_color_rgba8(255, 50, 12, 255);
        pix.fill_path(
            &rect(gx, 86.0, 15.0, 4.0),
            &paint,
            FillRule::Winding,
            Transform::identity(),
            None,
        );
        paint.set_color_rgba8(255, 12, 150, 255);
        pix.fill_path(
            &rect(gx, 135.0, 15.0, 4.0),
            &paint,
            FillRule::Winding,
            Transform::identity(),
            None,
        );
    }
    if trail.len() > 1 {
        let mut pb = PathBuilder::new();
        pb.move_to(trail[0].0, trail[0].1);
        for p in &trail[1..] {
            pb.line_to(p.0, p.1);
        }
        if let Some(path) = pb.finish() {
            paint.set_color_rgba8(167, 188, 214, 255);
            let stroke = Stroke {
                width: 1.5,
                ..Stroke::default()
            };
            pix.stroke_path(&path, &paint, &stroke, Transform::identity(), None);
        }
    }
    let &(x, y) = trail.last().expect("trail");
    let (c, s) = (heading.cos(), heading.sin());
    let mut pb = PathBuilder::new();
    pb.move_to(x, y);
    pb.line_to(x + 31.0 * c - 8.0 * s, y + 27.0 * s + 8.0 * c);
    pb.line_to(x + 31.0 * c + 8.0 * s, y + 27.0 * s - 8.0 * c);
    pb.close();
    if let Some(path) = pb.finish() {
        paint.set_color_rgba8(0, 0, 0, 255);
        pix.fill_path(
            &path,
            &paint,
            FillRule::Winding,
            Transform::identity(),
            None,
        );
    }
    out.clear();
    for px in pix.data().chunks_exact(4) {
        out.extend_from_slice(&px[..3]);
    }
}

fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

static COMMIT_NS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

fn write_steps(w: &DatasetWriter, steps: usize, rng: &mut rand_chacha::ChaCha8Rng) -> usize {
    let spec = spec();
    let mut pix = Pixmap::new(SIZE, SIZE).expect("pixmap");
    let mut frame = Vec::with_capacity((SIZE * SIZE * 3) as usize);
    let mut written = 0;
    while written < steps {
        let len = EPISODE_STEPS.min(steps - written);
        let mut ep = w
            .begin_episode(
                EpisodeMeta {
                    seed: rng.random(),
                    policy: "bench".into(),
                },
                None,
            )
            .expect("begin");
        let (mut x, mut y, mut h) = (10.0f32, 20.0f32, 0.0f32);
        let mut trail = vec![(x, y)];
        let state = |x: f32, y: f32, h: f32| [x / 224.0, y / 224.0, h, 0.4, 0.5, 0.0];
        let sim =
            |x: f32, y: f32, h: f32| [f64::from(x), f64::from(y), f64::from(h), 0.0, 0.0, 0.0];
        render(&mut pix, &trail, h, &mut frame);
        ep.reset(&state(x, y, h), &sim(x, y, h), &[Frame::Rgb(&frame)])
            .expect("reset");
        for k in 0..len {
            let a: u32 = rng.random_range(20..31);
            let dw = spec.action.values(a).expect("action")[0] as f32 * 0.3;
            h += dw;
            x = (x + 2.0 * h.cos()).clamp(0.0, 223.0);
            y = (y + 2.0 * h.sin()).clamp(0.0, 223.0);
            trail.push((x, y));
            render(&mut pix, &trail, h, &mut frame);
            let action = [spec.action.dims[0].value(a)];
            ep.step(StepInput {
                action_index: a,
                action: &action,
                reward: -0.001,
                observation: &state(x, y, h),
                sim_state: &sim(x, y, h),
                frames: &[Frame::Rgb(&frame)],
                terminated: false,
                truncated: k + 1 == len,
            })
            .expect("step");
        }
        let t = Instant::now();
        ep.commit(false).expect("commit");
        COMMIT_NS.fetch_add(
            t.elapsed().as_nanos() as u64,
            std::sync::atomic::Ordering::Relaxed,
        );
        written += len;
    }
    written
}

fn main() {
    if std::env::var("HBL_BENCH_ONLY").as_deref() != Ok("compact") {
        video_and_tables();
    }
    // Short episodes (the expert finishes in about 26 steps) and full-length ones (driving
    // straight, every episode runs to the 150-step limit).
    for policy in ["ou:expert", "straight"] {
        compaction(policy);
    }
}

fn copy_dir(src: &std::path::Path, dst: &std::path::Path) {
    std::fs::create_dir_all(dst).expect("mkdir");
    for entry in std::fs::read_dir(src).expect("read_dir") {
        let entry = entry.expect("entry");
        let to = dst.join(entry.file_name());
        if entry.file_type().expect("type").is_dir() {
            copy_dir(&entry.path(), &to);
        } else if entry.file_name() != ".lock" {
            std::fs::copy(entry.path(), &to).expect("copy");
        }
    }
}

fn count_files(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir)
        .expect("read_dir")
        .map(|e| {
            let e = e.expect("entry");
            if e.file_type().expect("type").is_dir() {
                count_files(&e.path())
            } else {
                1
            }
        })
        .sum()
}

/// State-only read rates of a dataset: a fresh `Dataset`'s first pass over every episode
/// (every byte hashed, every footer parsed), then repeated passes for about a second.
fn state_read(dir: &std::path::Path) -> (f64, f64, f64) {
    let t = Instant::now();
    let ds = Dataset::open(dir).expect("open");
    let open_s = t.elapsed().as_secs_f64();
    let ids: Vec<u64> = ds.episodes().iter().map(|e| e.episode_id).collect();
    let rows = ds.total_steps() + ids.len() as u64;
    let mut obs = Vec::new();
    let t = Instant::now();
    for &id in &ids {
        obs.clear();
        ds.read_observations(id, &mut obs).expect("observations");
    }
    let first = rows as f64 / t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut rounds = 0u64;
    while t.elapsed().as_secs_f64() < 1.0 {
        for &id in &ids {
            obs.clear();
            ds.read_observations(id, &mut obs).expect("observations");
        }
        rounds += 1;
    }
    let steady = (rows * rounds) as f64 / t.elapsed().as_secs_f64();
    (open_s, first, steady)
}

/// pyarrow's and DuckDB's reads of the observation column of the same shard tables
/// (python/bench/state_read.py, run by the project's `.venv` Python), one line each, or a line
/// saying why they were not measured.
fn state_read_peers(dir: &std::path::Path) -> Vec<String> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = root.join(".venv/bin/python");
    if !python.exists() {
        return vec![format!(
            "peers not measured: {} is missing (scripts/setup.sh installs it)",
            python.display()
        )];
    }
    let out = std::process::Command::new(&python)
        .arg(root.join("python/bench/state_read.py"))
        .arg(dir)
        .output();
    match out {
        Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout)
            .lines()
            .filter_map(|l| l.strip_prefix("peer "))
            .map(|l| match l.rsplit_once(": ") {
                Some((name, rates)) => match rates.split_once(' ') {
                    Some((lo, hi)) => format!("{name} {lo}-{hi} (observation column, no checksum)"),
                    None => format!("{name}: {rates}"),
                },
                None => l.to_string(),
            })
            .collect(),
        Ok(o) => vec![format!(
            "peers not measured: python/bench/state_read.py failed: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        )],
        Err(e) => vec![format!("peers not measured: {}: {e}", python.display())],
    }
}

/// Full step-table reads (every column, decoded and checked) of a fresh `Dataset`, steps/s.
fn columns_read(dir: &std::path::Path) -> f64 {
    let ds = Dataset::open(dir).expect("open");
    let t = Instant::now();
    let mut rows = 0usize;
    for e in ds.episodes() {
        rows += ds.read_step_columns(e.episode_id).expect("columns").rows();
    }
    rows as f64 / t.elapsed().as_secs_f64()
}

fn reshape_rate(dir: &std::path::Path) -> (f64, u64) {
    let plan = hbl::record::reshape::ReshapePlan {
        dir: dir.to_path_buf(),
        version: "v2".into(),
        params: None,
        name: None,
        force: false,
    };
    let t = Instant::now();
    let s = hbl::record::reshape::reshape(&plan, &|_, _| {}).expect("reshape");
    assert_eq!(s.written, s.episodes, "every episode gains v2");
    (s.steps as f64 / t.elapsed().as_secs_f64(), s.steps)
}

fn compaction(policy: &str) {
    let episodes: u64 = std::env::var("HBL_BENCH_EPISODES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2000);
    let tmp = tempfile::tempdir().expect("tempdir");
    let loose = tmp.path().join("loose");
    let plan = hbl::record::RecordPlan {
        env: "needle:two-gates".into(),
        size_px: 64,
        step_size_mm: 1.0,
        sim_latency_ms: 0,
        reset_latency_ms: 0,
        policy: policy.into(),
        episodes,
        workers: 2,
        seed: 1,
        cameras: hbl::record::CameraChoice::default(),
        codec: hbl::store::video::VideoCodec::H264,
        shard: Shard::default(),
        append: false,
        out: loose.clone(),
    };
    let stop = std::sync::atomic::AtomicBool::new(false);
    let t = Instant::now();
    let rec = hbl::record::record(&plan, &stop, &|_, _| {}).expect("record");
    let record_s = t.elapsed().as_secs_f64();
    let packed = tmp.path().join("packed");
    copy_dir(&loose, &packed);
    let t = Instant::now();
    let summary = hbl::store::compact(&packed, &hbl::store::CompactOptions::default(), &|_, _| {})
        .expect("compact");
    let compact_s = t.elapsed().as_secs_f64();
    let (lo_open, lo_first, lo_steady) = state_read(&loose);
    let (pk_open, pk_first, pk_steady) = state_read(&packed);
    // Two more fresh first passes over the compacted copy, for a range beside the peers'.
    let pk_firsts: Vec<f64> = std::iter::once(pk_first)
        .chain((0..2).map(|_| state_read(&packed).1))
        .collect();
    let peers = state_read_peers(&packed);
    let (lo_cols, pk_cols) = (columns_read(&loose), columns_read(&packed));
    // Reshape copies, so both runs start from the same state.
    let (loose_r, packed_r) = (tmp.path().join("loose-r"), tmp.path().join("packed-r"));
    copy_dir(&loose, &loose_r);
    copy_dir(&packed, &packed_r);
    let (lo_reshape, reshaped) = reshape_rate(&loose_r);
    let (pk_reshape, _) = reshape_rate(&packed_r);
    let same = {
        let (a, b) = (
            Dataset::open(&loose_r).expect("open"),
            Dataset::open(&packed_r).expect("open"),
        );
        a.episodes().iter().all(|e| {
            a.read_rewards(e.episode_id, "v2").expect("v2")
                == b.read_rewards(e.episode_id, "v2").expect("v2")
        })
    };
    assert!(same, "reshape stores the same rewards on both copies");
    println!(
        "compaction benchmark: {} state-only episodes, {} steps (needle:two-gates, {policy}; recorded in {record_s:.1} s)",
        rec.episodes, rec.steps
    );
    println!(
        "  compact:            {compact_s:.2} s into {} shards; files {} -> {}, bytes {} -> {}",
        summary.shards_written,
        count_files(&loose),
        count_files(&packed),
        summary.bytes_before,
        summary.bytes_after
    );
    println!(
        "  state-only read:    loose {lo_first:>10.0} steps/s first pass, {lo_steady:>10.0} steps/s repeated (open {:.0} ms)",
        lo_open * 1e3
    );
    println!(
        "                      compacted {pk_first:>6.0} steps/s first pass, {pk_steady:>10.0} steps/s repeated (open {:.0} ms)",
        pk_open * 1e3
    );
    let (lo, hi) = pk_firsts
        .iter()
        .fold((f64::INFINITY, 0f64), |(lo, hi), &r| (lo.min(r), hi.max(r)));
    println!(
        "  compacted state-only read against peers on the same shard tables (steps/s, min-max of 3):"
    );
    println!(
        "                      hbl {lo:.0}-{hi:.0} (fresh Dataset, one episode at a time, SHA-256 of each row group checked)"
    );
    for line in peers {
        println!("                      {line}");
    }
    println!(
        "  full step table:    loose {lo_cols:>10.0} steps/s, compacted {pk_cols:>10.0} steps/s (first pass)"
    );
    println!(
        "  reshape (v2, {reshaped} steps): loose {lo_reshape:>8.0} steps/s, compacted {pk_reshape:>8.0} steps/s"
    );
}

fn video_and_tables() {
    let steps: usize = std::env::var("HBL_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10_000);
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("bench");
    let config = DatasetConfig {
        env: spec(),
        cameras: vec![CameraConfig {
            spec: CameraSpec::rgb("rgb", SIZE, SIZE),
            profile: CodecProfile::h264()
                .with_tune(std::env::var("HBL_BENCH_TUNE").ok().as_deref()),
        }],
        fps: (5, 1),
        shard: Shard::default(),
        live_reward: RewardVersion::new("v1", "bench/v1", serde_json::json!({})),
    };
    let w = DatasetWriter::create(&dir, config).expect("create");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);

    // Rendering cost alone, so the write figure can be read without it.
    let mut pix = Pixmap::new(SIZE, SIZE).expect("pixmap");
    let mut frame = Vec::new();
    let t = Instant::now();
    for i in 0..2000 {
        render(
            &mut pix,
            &[(10.0, 20.0), (12.0 + i as f32 * 0.01, 22.0)],
            0.3,
            &mut frame,
        );
    }
    let render_s = t.elapsed().as_secs_f64() / 2000.0;

    let t = Instant::now();
    let written = write_steps(&w, steps, &mut rng);
    let write_s = t.elapsed().as_secs_f64();
    let write_rate = written as f64 / write_s;
    let write_rate_no_render =
        written as f64 / (write_s - render_s * (written + written / EPISODE_STEPS) as f64);
    let peak_after_write = peak_rss_kib();

    let ds = Dataset::open(&dir).expect("open");
    let bytes: u64 = ds
        .episodes()
        .iter()
        .flat_map(|e| e.files.iter())
        .map(|f| f.size_bytes)
        .sum();
    let video_bytes: u64 = ds
        .episodes()
        .iter()
        .flat_map(|e| e.files.iter())
        .filter(|f| f.name.ends_with(".mp4"))
        .map(|f| f.size_bytes)
        .sum();
    let steps_total = ds.total_steps();

    // Sequential decode (the playback path).
    let mut buf = vec![0u8; (SIZE * SIZE * 3) as usize];
    let t = Instant::now();
    let mut frames = 0u64;
    for e in ds.episodes() {
        let mut fr = ds.frames(e.episode_id, "rgb").expect("frames");
        while fr.next_rgb(&mut buf).expect("decode") {
            frames += 1;
        }
    }
    let decode_rate = frames as f64 / t.elapsed().as_secs_f64();

    // Random access: uniformly random (episode, frame) pairs, a reader per episode kept open.
    let ids: Vec<u64> = ds.episodes().iter().map(|e| e.episode_id).collect();
    // A small cache of open readers (as a playback sampler would keep), so memory stays bounded.
    let mut readers: Vec<(u64, hbl::store::FrameReader)> = Vec::new();
    let mut lat_warm = Vec::new();
    let mut lat_cold = Vec::new();
    for i in 0..300 {
        let id = ids[rng.random_range(0..ids.len())];
        let len = ds.episode(id).expect("episode").length + 1;
        let k = rng.random_range(0..len);
        let t = Instant::now();
        if i % 3 == 0 {
            let mut fr = ds.frames(id, "rgb").expect("frames");
            fr.read_rgb(k, &mut buf).expect("read");
            lat_cold.push(t.elapsed().as_secs_f64());
        } else {
            let pos = match readers.iter().position(|(r, _)| *r == id) {
                Some(p) => p,
                None => {
                    if readers.len() == 4 {
                        readers.remove(0);
                    }
                    readers.push((id, ds.frames(id, "rgb").expect("frames")));
                    readers.len() - 1
                }
            };
            readers[pos].1.read_rgb(k, &mut buf).expect("read");
            lat_warm.push(t.elapsed().as_secs_f64());
        }
    }
    drop(readers);
    let pct = |v: &mut Vec<f64>, p: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * p) as usize] * 1e3
    };

    // State-only read (checksummed), over all episodes.
    let t = Instant::now();
    let mut obs = Vec::new();
    let mut rounds = 0;
    while t.elapsed().as_secs_f64() < 1.0 {
        for &id in &ids {
            obs.clear();
            ds.read_observations(id, &mut obs).expect("observations");
        }
        rounds += 1;
    }
    let state_rate =
        (steps_total + ids.len() as u64) as f64 * rounds as f64 / t.elapsed().as_secs_f64();
    let peak_after_read = peak_rss_kib();
    let t = Instant::now();
    let mut hashed = 0u64;
    for e in ds.episodes() {
        let f = e.file("steps.parquet").expect("steps");
        let bytes =
            std::fs::read(ds.episode_dir(e.episode_id).join("steps.parquet")).expect("read");
        hashed += hbl::store::manifest::sha256_hex(&bytes).len() as u64;
        assert_eq!(bytes.len() as u64, f.size_bytes);
    }
    let read_hash_us = t.elapsed().as_secs_f64() * 1e6 / ids.len() as f64;
    assert!(hashed > 0);

    // Grow the dataset threefold: peak memory should not follow.
    write_steps(&w, 2 * steps, &mut rng);
    let peak_after_3x = peak_rss_kib();

    println!(
        "store benchmark: {steps_total} steps in {} episodes, 224x224 RGB h264 (libx264 veryfast crf 23 gop 10), 6-float state",
        ids.len()
    );
    println!(
        "  write:              {write_rate:>10.0} steps/s ({write_rate_no_render:.0} steps/s without the {:.0} us/frame rendering)",
        render_s * 1e6
    );
    println!(
        "  of which commit (encoder flush, index, tables, fsync): {:.2} s of {write_s:.2} s",
        COMMIT_NS.load(std::sync::atomic::Ordering::Relaxed) as f64 / 1e9
    );
    println!("  sequential decode:  {decode_rate:>10.0} frames/s");
    println!(
        "  random frame (4 open readers): p50 {:.2} ms, p99 {:.2} ms; (fresh reader incl. checksum): p50 {:.2} ms, p99 {:.2} ms",
        pct(&mut lat_warm, 0.5),
        pct(&mut lat_warm, 0.99),
        pct(&mut lat_cold, 0.5),
        pct(&mut lat_cold, 0.99)
    );
    println!(
        "  state-only read:    {state_rate:>10.0} steps/s (SHA-256 checked; reading + hashing alone {read_hash_us:.0} us per episode file)"
    );
    println!(
        "  bytes per step:     {:>10.1} (video {:.1}, tables and records {:.1})",
        bytes as f64 / steps_total as f64,
        video_bytes as f64 / steps_total as f64,
        (bytes - video_bytes) as f64 / steps_total as f64
    );
    println!(
        "  peak memory:        {:>10} KiB after writing, {} KiB after reading, {} KiB after writing 3x the steps",
        peak_after_write, peak_after_read, peak_after_3x
    );
}
