//! Playback environments over the store, and the α mixer.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use hbl::env::{Env, ObsMode, Observation, Step};
use hbl::hybrid::{PlaybackEnv, PlaybackOptions};
use hbl::record::{CameraChoice, RecordPlan, record};
use hbl::store::Dataset;
use hbl::store::video::VideoCodec;

fn record_needle(out: &Path, episodes: u64, size: u32) {
    let plan = RecordPlan {
        env: "needle:two-gates".into(),
        size_px: size,
        step_size_mm: 1.0,
        sim_latency_ms: 0,
        reset_latency_ms: 0,
        policy: "ou:expert".into(),
        episodes,
        workers: 2,
        seed: 9,
        cameras: CameraChoice {
            mono: true,
            ..CameraChoice::default()
        },
        codec: VideoCodec::Ffv1,
        shard: Default::default(),
        append: false,
        out: out.to_path_buf(),
    };
    let summary = record(&plan, &AtomicBool::new(false), &|_, _| {}).unwrap();
    assert_eq!(summary.episodes, episodes);
}

fn options(mode: ObsMode, size: u32) -> PlaybackOptions {
    PlaybackOptions {
        reward_version: "v1".into(),
        mode,
        image_size_px: size,
        episodes: None,
    }
}

#[test]
fn playback_returns_the_recorded_episode_whatever_the_agent_does() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("nm");
    record_needle(&dir, 4, 64);
    let ds = Arc::new(Dataset::open(&dir).unwrap());
    let mut env = PlaybackEnv::new(ds.clone(), options(ObsMode::State, 64)).unwrap();
    let mut seen = std::collections::BTreeSet::new();
    for seed in 0..12u64 {
        let mut obs = Observation::default();
        env.reset_into(seed, &mut obs);
        let id = env.episode_id().unwrap();
        seen.insert(id);
        let data = ds.load_episode(id, "v1").unwrap();
        assert_eq!(obs.state, data.steps.observation[..6]);
        let mut step = Step::default();
        let mut sim = Vec::new();
        for (k, t) in data.transitions().enumerate() {
            // The agent asks for something else; playback reports what was recorded.
            env.step_into((t.action_index + 7) % 51, &mut step).unwrap();
            assert_eq!(step.action_index, t.action_index);
            assert_eq!(step.executed_action, t.action);
            assert_eq!(step.reward.to_bits(), t.reward.to_bits());
            assert_eq!(step.observation.state, t.next_observation);
            assert_eq!(
                (step.terminated, step.truncated),
                (t.terminated, t.truncated)
            );
            env.sim_state(&mut sim);
            assert_eq!(
                sim, t.next_sim_state,
                "step {k}: the sim-state record follows playback"
            );
        }
        assert!(step.done());
        assert!(
            env.step_into(0, &mut step).is_err(),
            "stepping past the end needs a reset"
        );
    }
    assert_eq!(
        seen.len(),
        4,
        "any env draws from every episode, not only its own recordings"
    );
    assert!(env.divergent_steps() > 0);
}

#[test]
fn image_playback_serves_stored_frames_resized_to_the_training_size() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("nm");
    record_needle(&dir, 2, 64);
    let ds = Arc::new(Dataset::open(&dir).unwrap());
    for size in [64u32, 32] {
        let mut env = PlaybackEnv::new(ds.clone(), options(ObsMode::Image, size)).unwrap();
        let mut obs = Observation::default();
        env.reset_into(1, &mut obs);
        let id = env.episode_id().unwrap();
        let mut reader = ds.frames(id, "rgb").unwrap();
        let mut stored = vec![0u8; 64 * 64 * 3];
        let mut expected = Vec::new();
        reader.next_rgb(&mut stored).unwrap();
        hbl::hybrid::playback::resize_rgb(&stored, 64, 64, size, size, &mut expected);
        let image = obs
            .image
            .as_ref()
            .expect("image mode observations carry a frame");
        assert_eq!((image.width_px, image.height_px), (size, size));
        assert_eq!(image.rgb, expected, "frame 0 at {size}px");
        let mut step = Step::default();
        env.step_into(0, &mut step).unwrap();
        reader.next_rgb(&mut stored).unwrap();
        hbl::hybrid::playback::resize_rgb(&stored, 64, 64, size, size, &mut expected);
        assert_eq!(
            step.observation.image.as_ref().unwrap().rgb,
            expected,
            "frame 1 at {size}px"
        );
    }
}

#[test]
fn playback_refuses_missing_reward_versions_and_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("nm");
    let plan = RecordPlan {
        env: "needle:two-gates".into(),
        size_px: 64,
        step_size_mm: 1.0,
        sim_latency_ms: 0,
        reset_latency_ms: 0,
        policy: "expert".into(),
        episodes: 1,
        workers: 1,
        seed: 0,
        cameras: CameraChoice::default(),
        codec: VideoCodec::H264,
        shard: Default::default(),
        append: false,
        out: dir.clone(),
    };
    record(&plan, &AtomicBool::new(false), &|_, _| {}).unwrap();
    let ds = Arc::new(Dataset::open(&dir).unwrap());
    let e = PlaybackEnv::new(
        ds.clone(),
        PlaybackOptions {
            reward_version: "v7".into(),
            ..options(ObsMode::State, 64)
        },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("hbl reshape --reward v7"), "{e}");
    let e = PlaybackEnv::new(ds, options(ObsMode::Image, 64))
        .err()
        .unwrap();
    assert!(e.to_string().contains("--cameras mono"), "{e}");
}
