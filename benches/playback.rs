//! Playback benchmark: steps/s of `PlaybackEnv` over a recorded Needle Master dataset in state
//! mode, and in image mode at the stored 224×224 and resized to 64×64.
//!
//! `cargo bench --bench playback`

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use hbl::env::{Env, ObsMode, Observation, Step};
use hbl::hybrid::{PlaybackEnv, PlaybackOptions};
use hbl::record::{CameraChoice, RecordPlan, record};
use hbl::store::Dataset;
use hbl::store::video::VideoCodec;

fn run(env: &mut PlaybackEnv, min_steps: u64) -> f64 {
    let mut obs = Observation::default();
    let mut step = Step::default();
    let started = Instant::now();
    let mut steps = 0u64;
    let mut episode = 0u64;
    while steps < min_steps {
        env.reset_into(episode, &mut obs);
        episode += 1;
        loop {
            env.step_into(0, &mut step).expect("playback step");
            steps += 1;
            if step.done() {
                break;
            }
        }
    }
    steps as f64 / started.elapsed().as_secs_f64()
}

fn main() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("nm");
    let plan = RecordPlan {
        env: "needle:random".into(),
        size_px: 224,
        step_size_mm: 1.0,
        sim_latency_ms: 0,
        reset_latency_ms: 0,
        policy: "ou:expert".into(),
        episodes: 40,
        workers: 2,
        seed: 1,
        cameras: CameraChoice {
            mono: true,
            ..CameraChoice::default()
        },
        codec: VideoCodec::H264,
        shard: Default::default(),
        append: false,
        out: dir.clone(),
    };
    let summary = record(&plan, &AtomicBool::new(false), &|_, _| {}).expect("record");
    let ds = Arc::new(Dataset::open(&dir).expect("open"));
    println!(
        "playback benchmark: {} episodes, {} steps of needle:random, 224x224 h264",
        summary.episodes, summary.steps
    );
    for (mode, size, min_steps) in [
        (ObsMode::State, 224, 2_000_000u64),
        (ObsMode::Image, 224, 20_000),
        (ObsMode::Image, 64, 20_000),
    ] {
        let options = PlaybackOptions {
            reward_version: "v1".into(),
            mode,
            image_size_px: size,
            image_input: hbl::env::ImageInput::Mono,
            episodes: None,
        };
        let mut env = PlaybackEnv::new(ds.clone(), options).expect("playback env");
        let rate = run(&mut env, min_steps);
        let what = if mode == ObsMode::State {
            "state mode".to_string()
        } else {
            format!("image mode {size}x{size}")
        };
        println!("  {what:<22} {rate:>12.0} steps/s");
    }
}
