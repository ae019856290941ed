//! Export benchmark: records a Needle Master dataset of 10,000 steps with one 64×64 H.264
//! camera (`needle:two-gates`, `ou:expert`), then prints steps/s of LeRobot export (packets
//! copied), LeRobot export with `--reencode`, LeRobot import (decode, re-encode, commit), MCAP
//! export, and the output sizes relative to the dataset. Recording time is not measured.
//!
//! `cargo bench --bench export` (set `HBL_BENCH_STEPS` to change the 10,000; set
//! `HBL_BENCH_CODEC=av1` to record with libsvtav1 instead).

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use hbl::export::{self, ImportOptions, LeRobotOptions, McapOptions};
use hbl::record::{CameraChoice, RecordPlan, record};
use hbl::store::Dataset;
use hbl::store::video::VideoCodec;

const SIZE: u32 = 64;

fn dir_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                total += dir_bytes(&p);
            } else if let Ok(m) = e.metadata() {
                total += m.len();
            }
        }
    }
    total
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

/// Records into `dir` until it holds at least `steps` steps: batches appended in order, each
/// sized from the mean episode length so far, so the total ends within about one episode.
fn record_steps(dir: &Path, steps: u64, codec: VideoCodec) -> u64 {
    let (mut total, mut episodes_so_far) = (0u64, 0u64);
    while total < steps {
        let episodes = if episodes_so_far == 0 {
            (steps / 40).max(1)
        } else {
            let mean = total as f64 / episodes_so_far as f64;
            ((((steps - total) as f64 / mean) * 0.9) as u64).max(1)
        };
        let plan = RecordPlan {
            env: "needle:two-gates".into(),
            size_px: SIZE,
            step_size_mm: 1.0,
            sim_latency_ms: 0,
            reset_latency_ms: 0,
            policy: "ou:expert".into(),
            episodes,
            workers: 2,
            seed: 1,
            cameras: CameraChoice {
                mono: true,
                ..CameraChoice::default()
            },
            codec,
            shard: Default::default(),
            append: episodes_so_far > 0,
            out: dir.to_path_buf(),
        };
        let s = record(&plan, &AtomicBool::new(false), &|_, _| {}).expect("record");
        total += s.steps;
        episodes_so_far += s.episodes;
    }
    total
}

fn main() {
    let steps: u64 = std::env::var("HBL_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10_000);
    let codec: VideoCodec = std::env::var("HBL_BENCH_CODEC")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(VideoCodec::H264);
    let tmp = tempfile::tempdir().expect("tempdir");
    let src = tmp.path().join("nm");
    record_steps(&src, steps, codec);
    let ds = Dataset::open(&src).expect("open");
    let (episodes, steps) = (ds.episodes().len(), ds.total_steps());
    let frames = steps + episodes as u64;
    let dataset_bytes = dir_bytes(&src);
    let profile = ds.manifest().cameras[0].profile.summary();
    drop(ds);
    println!(
        "export benchmark: {steps} steps ({frames} frames) in {episodes} episodes of needle:two-gates, one {SIZE}x{SIZE} camera, {profile}; dataset {dataset_bytes} bytes ({:.1} bytes/step)",
        dataset_bytes as f64 / steps as f64
    );

    let le = tmp.path().join("le");
    let t = Instant::now();
    let s = export::export_lerobot(&src, &le, &LeRobotOptions::default()).expect("lerobot");
    let le_s = t.elapsed().as_secs_f64();
    let le_bytes = dir_bytes(&le);
    println!(
        "  LeRobot export ({}):  {:>9.0} steps/s ({le_s:.2} s), {le_bytes} bytes = {:.2}x the dataset",
        s.cameras[0].mode,
        steps as f64 / le_s,
        le_bytes as f64 / dataset_bytes as f64
    );

    let le2 = tmp.path().join("le-reencode");
    let t = Instant::now();
    let opts = LeRobotOptions {
        force_reencode: true,
        ..LeRobotOptions::default()
    };
    export::export_lerobot(&src, &le2, &opts).expect("lerobot reencode");
    let le2_s = t.elapsed().as_secs_f64();
    println!(
        "  LeRobot export (reencode): {:>9.0} steps/s ({le2_s:.2} s)",
        steps as f64 / le2_s
    );

    let back = tmp.path().join("back");
    let t = Instant::now();
    let imp = export::import_lerobot(&le, &back, &ImportOptions::default()).expect("import");
    let imp_s = t.elapsed().as_secs_f64();
    assert_eq!(imp.steps, steps);
    println!(
        "  LeRobot import:            {:>9.0} steps/s ({imp_s:.2} s; decode + {profile} encode + commit)",
        steps as f64 / imp_s
    );

    let mcap = tmp.path().join("nm.mcap");
    let t = Instant::now();
    let m = export::export_mcap(&src, &mcap, &McapOptions::default()).expect("mcap");
    let mcap_s = t.elapsed().as_secs_f64();
    println!(
        "  MCAP export ({}):          {:>9.0} steps/s ({mcap_s:.2} s), {} bytes = {:.3}x the dataset directory ({:.3}x its episodes' files)",
        m.cameras[0].mode,
        steps as f64 / mcap_s,
        m.bytes,
        m.bytes as f64 / dataset_bytes as f64,
        m.bytes as f64 / m.dataset_bytes.max(1) as f64
    );
    println!("  peak memory:               {:>9} KiB", peak_rss_kib());
}
