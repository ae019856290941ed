//! Playback environments over the store (mono, stereo and mono + depth stacks, refusals),
//! and the α mixer.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use hbl::env::{Env, EnvError, ImageInput, ObsMode, Observation, Step};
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
        image_input: hbl::env::ImageInput::Mono,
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
        assert_eq!(image.pixels, expected, "frame 0 at {size}px");
        let mut step = Step::default();
        env.step_into(0, &mut step).unwrap();
        reader.next_rgb(&mut stored).unwrap();
        hbl::hybrid::playback::resize_rgb(&stored, 64, 64, size, size, &mut expected);
        assert_eq!(
            step.observation.image.as_ref().unwrap().pixels,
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
    assert!(
        matches!(&e, EnvError::MissingRewardVersion { episode: 0, version, .. } if version == "v7"),
        "{e}"
    );
    let e = PlaybackEnv::new(ds, options(ObsMode::Image, 64))
        .err()
        .unwrap();
    assert!(
        matches!(
            &e,
            EnvError::MissingCamera {
                input: ImageInput::Mono,
                ..
            }
        ),
        "{e}"
    );
}

fn record_surgery(out: &Path, episodes: u64, cameras: &str) {
    let plan = RecordPlan {
        env: "surgery:reach".into(),
        size_px: 32,
        step_size_mm: 1.0,
        sim_latency_ms: 0,
        reset_latency_ms: 0,
        policy: "ou:expert".into(),
        episodes,
        workers: 2,
        seed: 11,
        cameras: CameraChoice::parse(cameras).unwrap(),
        codec: VideoCodec::Ffv1,
        shard: Default::default(),
        append: false,
        out: out.to_path_buf(),
    };
    let summary = record(&plan, &AtomicBool::new(false), &|_, _| {}).unwrap();
    assert_eq!(summary.episodes, episodes);
}

/// Playback of a surgery dataset recorded with every camera serves the stereo and the
/// mono + depth stacks as the live environment does: RGB exactly (FFV1 is lossless), and depth
/// quantised by the same function over the range stored with the dataset's depth camera, so a
/// code differs from the live one only where the stored depth (FFV1 gray16, step 0.05 mm)
/// crosses a code boundary — never by more than one.
#[test]
fn playback_stacks_stereo_and_depth_as_the_live_environment_does() {
    use hbl::env::ImageInput;
    use hbl::sim::surgery::{SurgeryEnv, SurgeryOptions, Task};
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("reach");
    record_surgery(&dir, 2, "mono,stereo,depth");
    let ds = Arc::new(Dataset::open(&dir).unwrap());
    let depth_cam = ds
        .manifest()
        .cameras
        .iter()
        .find(|c| c.spec.name == "depth")
        .unwrap();
    let step_mm = depth_cam.profile.depth_step_mm.unwrap() as f32;
    let range = depth_cam
        .spec
        .depth_range_mm
        .expect("the dataset keeps the range");
    for input in [ImageInput::Stereo, ImageInput::MonoDepth] {
        let c = input.channels() as usize;
        let mut play = PlaybackEnv::new(
            ds.clone(),
            PlaybackOptions {
                image_input: input,
                ..options(ObsMode::Image, 32)
            },
        )
        .unwrap();
        let mut obs = Observation::default();
        play.reset_into(3, &mut obs);
        let id = play.episode_id().unwrap();
        let seed = ds.episode(id).unwrap().seed;
        let data = ds.load_episode(id, "v1").unwrap();
        let mut live = SurgeryEnv::new(
            Task::Reach,
            &SurgeryOptions {
                mode: ObsMode::Image,
                image_size_px: 32,
                image_input: input,
                ..SurgeryOptions::default()
            },
        )
        .unwrap();
        let mut live_obs = live.reset(seed);
        let (mut boundary, mut checked) = (0usize, 0usize);
        let mut step = Step::default();
        for (k, t) in data.transitions().enumerate() {
            let (a, b) = (
                obs.image.as_ref().unwrap(),
                live_obs.image.as_ref().unwrap(),
            );
            assert_eq!((a.channels as usize, a.pixels.len()), (c, 32 * 32 * c));
            assert_eq!(obs.state, live_obs.state, "step {k}");
            let mut mm = vec![0u8; 32 * 32 * 4];
            if input == ImageInput::MonoDepth {
                live.render("depth", &mut mm).unwrap();
            }
            for p in 0..32 * 32 {
                let (pa, pb) = (&a.pixels[p * c..(p + 1) * c], &b.pixels[p * c..(p + 1) * c]);
                if input == ImageInput::Stereo {
                    assert_eq!(pa, pb, "step {k}, pixel {p}");
                    continue;
                }
                assert_eq!(pa[..3], pb[..3], "step {k}, pixel {p}: rgb");
                let d =
                    f32::from_le_bytes([mm[p * 4], mm[p * 4 + 1], mm[p * 4 + 2], mm[p * 4 + 3]]);
                assert_eq!(pb[3], hbl::env::depth_to_u8(d, range), "live quantisation");
                let lo = hbl::env::depth_to_u8(d - step_mm / 2.0, range);
                let hi = hbl::env::depth_to_u8(d + step_mm / 2.0, range);
                assert!(
                    (lo..=hi).contains(&pa[3]) && pa[3].abs_diff(pb[3]) <= 1,
                    "step {k}, pixel {p}: stored {} vs live {} ({d} mm)",
                    pa[3],
                    pb[3]
                );
                boundary += usize::from(pa[3] != pb[3]);
                checked += 1;
            }
            play.step_into(0, &mut step).unwrap();
            let live_step = live.step(t.action_index).unwrap();
            assert_eq!(step.reward.to_bits(), live_step.reward.to_bits());
            obs = std::mem::take(&mut step.observation);
            live_obs = live_step.observation;
        }
        // A code can differ only where the stored depth crossed a code boundary: at most the
        // share of a code the storage step spans (≈ 0.05 / 0.47 mm), here of every pixel.
        let code_mm = (range.far_mm - range.near_mm) as f32 / 255.0;
        assert!(
            (boundary as f32) <= checked as f32 * step_mm / code_mm,
            "{boundary} of {checked} depth codes differ"
        );
        // Resized to the training size, each channel alike.
        let mut small = PlaybackEnv::new(
            ds.clone(),
            PlaybackOptions {
                image_input: input,
                ..options(ObsMode::Mixed, 16)
            },
        )
        .unwrap();
        let obs = small.reset(3);
        let f = obs.image.unwrap();
        assert_eq!(
            (f.width_px, f.channels as usize, f.pixels.len()),
            (16, c, 16 * 16 * c)
        );
    }
}

#[test]
fn playback_refuses_a_dataset_without_the_cameras_of_the_stack() {
    use hbl::env::ImageInput;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("mono");
    record_surgery(&dir, 1, "mono");
    let ds = Arc::new(Dataset::open(&dir).unwrap());
    assert!(PlaybackEnv::new(ds.clone(), options(ObsMode::Image, 32)).is_ok());
    for (input, needs) in [
        (ImageInput::Stereo, "has no left and right RGB camera"),
        (ImageInput::MonoDepth, "has no depth camera"),
    ] {
        let e = PlaybackEnv::new(
            ds.clone(),
            PlaybackOptions {
                image_input: input,
                ..options(ObsMode::Image, 32)
            },
        )
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains(needs)
                && e.contains("(it has: rgb)")
                && e.contains(&format!("camera stack {input}")),
            "{e}"
        );
    }
    // State mode reads no frames, whatever the stack.
    assert!(
        PlaybackEnv::new(
            ds,
            PlaybackOptions {
                image_input: ImageInput::Stereo,
                ..options(ObsMode::State, 32)
            },
        )
        .is_ok()
    );
}

/// `hbl replay-train --cameras` reaches playback: a dataset without the stack's cameras is
/// refused before the run directory is made, with the recording hint; a stack without an
/// image mode is refused naming the flag.
#[test]
fn replay_train_passes_cameras_to_playback() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("mono");
    record_surgery(&data, 1, "mono");
    let hbl = env!("CARGO_BIN_EXE_hbl");
    for (mode, want) in [
        ("image", "record the data with hbl record --cameras stereo"),
        ("state", "--cameras stereo needs --mode image or mixed"),
    ] {
        let out_dir = tmp.path().join(format!("run-{mode}"));
        let out = std::process::Command::new(hbl)
            .args([
                "replay-train",
                "--alpha",
                "1",
                "--steps",
                "10",
                "--size",
                "32",
            ])
            .args(["--mode", mode, "--cameras", "stereo", "--eval-workers", "1"])
            .arg("--data")
            .arg(&data)
            .arg("--out")
            .arg(&out_dir)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{stderr}");
        assert!(stderr.contains(want), "{stderr}");
        assert!(!out_dir.exists(), "{mode}: nothing is written");
    }
}
