//! Surgery 3D (`surgery:reach`, `surgery:suture`): registry, determinism across thread
//! counts, rewards recomputed from records, drop / penetration / damage / phase regression
//! observed in constructed situations, the experts' success rates, depth and stereo
//! rendering, stereo and mono + depth image observations, bad input, latency, and the
//! non-finite-physics fault path.

use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use hbl::env::{Env, EnvError, ObsMode, Observation, Step, episode_seed, policy_seed};
use hbl::sim::surgery::record::{PHASE_EXITED, PHASE_INSERTED, PHASE_OUTSIDE};
use hbl::sim::surgery::{self, Record, SurgeryEnv, SurgeryOptions, Task};
use hbl::sim::{self, EnvOptions};
use rayon::prelude::*;

fn env(task: Task) -> SurgeryEnv {
    SurgeryEnv::new(task, &SurgeryOptions::default()).expect("env")
}

/// The flat action index of per-dimension values in {−1, 0, +1}.
fn action(task: Task, values: &[f64]) -> u32 {
    let spec = surgery::action_spec(task, 1.0);
    let bins: Vec<u32> = spec
        .dims
        .iter()
        .zip(values)
        .map(|(d, &v)| d.nearest_bin(v))
        .collect();
    spec.flatten(&bins).expect("action")
}

/// Runs the expert for one episode; returns (success, steps, records).
fn expert_episode(task: Task, seed: u64) -> (bool, u32, Vec<Record>) {
    let mut e = env(task);
    let spec = e.spec().clone();
    let mut policy = sim::make_policy("expert", task.env_name(), &spec).expect("expert");
    let mut obs = e.reset(seed);
    let mut records = vec![*e.record()];
    loop {
        let a = policy.act(&obs);
        let step = e.step(a).expect("step");
        records.push(*e.record());
        if step.done() {
            return (step.info.success, step.info.step_index, records);
        }
        obs = step.observation;
    }
}

/// Steps with fixed action values until the episode ends or `limit` steps; returns the steps.
fn drive(e: &mut SurgeryEnv, task: Task, values: &[f64], limit: usize) -> Vec<Step> {
    let mut out = Vec::new();
    for _ in 0..limit {
        let step = e.step(action(task, values)).expect("step");
        let done = step.done();
        out.push(step);
        if done {
            break;
        }
    }
    out
}

/// Drives the suture expert until the needle is inserted.
fn suture_until_inserted(e: &mut SurgeryEnv, seed: u64) {
    let spec = e.spec().clone();
    let mut policy = sim::make_policy("expert", "surgery:suture", &spec).expect("expert");
    let mut obs = e.reset(seed);
    for _ in 0..30 {
        let step = e.step(policy.act(&obs)).expect("step");
        assert!(!step.done(), "{:?}", e.record());
        obs = step.observation;
        if e.record().phase == PHASE_INSERTED {
            return;
        }
    }
    panic!("never inserted: {:?}", e.record());
}

#[test]
fn surgery_envs_are_registered_with_their_spaces_and_cameras() {
    for (name, n_actions) in [("surgery:reach", 27), ("surgery:suture", 81)] {
        let e = sim::make_env(name, ObsMode::State).expect(name);
        assert!(sim::ENVIRONMENTS.iter().any(|x| x.name == name));
        assert_eq!(e.spec().action.n_actions(), n_actions);
        assert_eq!(e.spec().state_dim as usize, surgery::STATE_DIM);
        assert_eq!(e.spec().max_steps, 100);
        e.spec().validate().expect("valid spec");
        let names: Vec<&str> = e.cameras().iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["rgb", "left", "right", "depth"]);
        assert_eq!(e.cameras()[3].frame_bytes(), 224 * 224 * 4);
        assert!(
            e.aux_target()
                .is_some_and(|a| a.len() == surgery::AUX_TARGET_LEN)
        );
        assert!(sim::make_policy("expert", name, e.spec()).is_ok());
        assert!(sim::make_policy("ou:expert", name, e.spec()).is_ok());
        assert!(sim::resolve_reward(name, "v1", None).is_ok());
        match sim::resolve_reward(name, "v9", None) {
            Err(EnvError::UnknownReward { version, .. }) => assert_eq!(version, "v9"),
            Err(other) => panic!("{name} v9: another error {other}"),
            Ok(_) => panic!("{name} resolved reward v9"),
        }
    }
    // The needle registry keeps working, and its env has no auxiliary target.
    assert!(
        sim::make_env("needle:two-gates", ObsMode::State)
            .expect("needle")
            .aux_target()
            .is_none()
    );
}

/// One episode with an OU-noised expert in mixed mode: records, rewards, executed actions
/// and hashes of every camera's frame at every step.
fn trace(task: Task, seed: u64) -> (Vec<Vec<f64>>, Vec<u64>, Vec<Vec<u8>>) {
    let options = SurgeryOptions {
        mode: ObsMode::Mixed,
        image_size_px: 64,
        ..SurgeryOptions::default()
    };
    let mut e = SurgeryEnv::new(task, &options).expect("env");
    let spec = e.spec().clone();
    let mut policy =
        sim::make_policy("ou:expert:sigma=0.4", task.env_name(), &spec).expect("policy");
    policy.reset(policy_seed(seed));
    let mut obs = e.reset(seed);
    let mut records = Vec::new();
    let mut rewards = Vec::new();
    let mut frames = Vec::new();
    let cams = e.cameras().to_vec();
    loop {
        let mut r = Vec::new();
        e.sim_state(&mut r);
        records.push(r);
        let mut all = obs
            .image
            .as_ref()
            .map(|f| f.pixels.clone())
            .unwrap_or_default();
        for c in &cams {
            let mut buf = vec![0u8; c.frame_bytes()];
            e.render(&c.name, &mut buf).expect("render");
            all.extend_from_slice(&buf);
        }
        frames.push(all);
        let step = e.step(policy.act(&obs)).expect("step");
        rewards.push(step.reward.to_bits());
        if step.done() {
            let mut r = Vec::new();
            e.sim_state(&mut r);
            records.push(r);
            return (records, rewards, frames);
        }
        obs = step.observation;
    }
}

#[test]
fn same_seed_same_trajectory_and_frames_bit_for_bit_whatever_the_threads() {
    let seeds: Vec<(Task, u64)> = [Task::Reach, Task::Suture]
        .into_iter()
        .flat_map(|t| (0..3).map(move |k| (t, episode_seed(11, k))))
        .collect();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        pool.install(|| {
            seeds
                .par_iter()
                .map(|&(t, s)| trace(t, s))
                .collect::<Vec<_>>()
        })
    };
    let one = run(1);
    let two = run(2);
    assert_eq!(one.len(), 6);
    for (a, b) in one.iter().zip(&two) {
        assert_eq!(a.0.len(), b.0.len());
        for (x, y) in a.0.iter().zip(&b.0) {
            let xb: Vec<u64> = x.iter().map(|v| v.to_bits()).collect();
            let yb: Vec<u64> = y.iter().map(|v| v.to_bits()).collect();
            assert_eq!(xb, yb);
        }
        assert_eq!(a.1, b.1);
        assert!(a.2 == b.2, "frames differ");
    }
    // Different seeds differ (reach targets are drawn from the seed).
    assert_ne!(one[0].0[0], one[1].0[0]);
}

#[test]
fn live_rewards_equal_rewards_recomputed_from_records() {
    for task in [Task::Reach, Task::Suture] {
        let (records, rewards, _) = trace(task, 5);
        let resolved = sim::resolve_reward(task.env_name(), "v1", None).expect("v1");
        assert_eq!(resolved.params, serde_json::json!({}));
        let mut e = env(task);
        e.reset(5);
        for (k, w) in records.windows(2).enumerate() {
            let r = Record::from_values(&w[1]).expect("decodes");
            assert_eq!(r.step as usize, k + 1);
            // The action does not enter v1; the recomputed reward equals the live one.
            let again = (resolved.reward)(&w[0], &w[1], &[]).expect("reward");
            assert_eq!(again.to_bits(), rewards[k], "{task:?} step {k}");
        }
        let p = serde_json::json!({"eta": 0.5});
        let scaled = sim::resolve_reward(task.env_name(), "v1", Some(&p)).expect("params");
        assert_eq!(scaled.params, p);
        assert!(
            sim::resolve_reward(task.env_name(), "v1", Some(&serde_json::json!({"zeta": 1})))
                .is_err()
        );
    }
}

#[test]
fn experts_succeed_on_20_seeds() {
    for (task, need) in [(Task::Reach, 19), (Task::Suture, 16)] {
        let results: Vec<(bool, u32, Vec<Record>)> = (0..20)
            .into_par_iter()
            .map(|k| expert_episode(task, episode_seed(0, k)))
            .collect();
        let ok = results.iter().filter(|r| r.0).count();
        assert!(ok >= need, "{task:?}: {ok}/20 succeeded");
        for (_, _, records) in &results {
            let last = records.last().expect("records");
            assert!(
                last.grasped && last.in_view && last.damage_mm == 0.0,
                "{last:?}"
            );
        }
        if task == Task::Suture {
            // Phases 1 → 2 → 3 in order, rewarded with φ at each advance.
            let phases: Vec<i32> = results[0].2.iter().map(|r| r.phase).collect();
            assert_eq!(phases.first(), Some(&PHASE_OUTSIDE));
            assert_eq!(phases.last(), Some(&PHASE_EXITED));
            assert!(phases.windows(2).all(|w| w[1] >= w[0]));
        }
    }
}

#[test]
fn pressing_the_needle_flat_into_the_tissue_dents_it_and_drops_the_needle() {
    let mut e = env(Task::Suture);
    e.reset(3);
    // Roll the tip away from pointing down (no pierce), then push down.
    drive(&mut e, Task::Suture, &[0.0, 0.0, 0.0, 1.0], 6);
    let steps = drive(&mut e, Task::Suture, &[0.0, 0.0, -1.0, 0.0], 30);
    let last = steps.last().expect("steps");
    let r = *e.record();
    assert!(!r.grasped && last.terminated && !last.info.success, "{r:?}");
    assert!(
        r.grip_force_mn > 1000.0 || r.grip_torque_mn_mm > 5000.0,
        "{r:?}"
    );
    assert!(r.max_dent_mm > 1.0, "{r:?}");
    assert_eq!(r.phase, PHASE_OUTSIDE);
    // −γ for the drop on top of the other terms.
    let p = surgery::SutureV1Params::PAPER;
    let mut held = r;
    held.grasped = true;
    let prev = Record {
        step: r.step - 1,
        ..r
    };
    let delta =
        surgery::reward::suture_v1(&prev, &r, &[]) - surgery::reward::suture_v1(&prev, &held, &[]);
    assert!((delta + p.gamma).abs() < 1e-12);
    assert!(
        steps
            .iter()
            .rev()
            .nth(1)
            .is_some_and(|s| s.reward > last.reward)
    );
    assert!(
        matches!(e.step(0), Err(EnvError::NeedsReset)),
        "the episode is over"
    );
}

#[test]
fn reach_penetration_ends_the_episode_with_the_gamma_penalty() {
    let mut e = env(Task::Reach);
    e.reset(1);
    let steps = drive(&mut e, Task::Reach, &[0.0, 0.0, -1.0], 40);
    let last = steps.last().expect("steps");
    let r = *e.record();
    assert!(r.penetration && r.inserted && last.terminated, "{r:?}");
    // Moving 1 mm down: progress α·Δd/10 mm, then −γ and −η.
    let prev = Record::from_values(&{
        let mut v = Vec::new();
        Record {
            step: r.step - 1,
            tip_world_mm: [
                r.tip_world_mm[0],
                r.tip_world_mm[1],
                r.tip_world_mm[2] + 1.0,
            ],
            ..r
        }
        .write_values(&mut v);
        v
    })
    .expect("record");
    let want = surgery::reward::reach_v1(
        &prev,
        &Record {
            penetration: false,
            ..r
        },
        &[],
    ) - 5.0;
    assert!((surgery::reward::reach_v1(&prev, &r, &[]) - want).abs() < 1e-12);
    assert!(last.reward < -4.0, "{}", last.reward);
}

#[test]
fn sideways_motion_of_the_inserted_needle_damages_the_tissue() {
    let mut e = env(Task::Suture);
    suture_until_inserted(&mut e, 2);
    assert_eq!(e.record().damage_mm, 0.0);
    let step = e
        .step(action(Task::Suture, &[0.0, 1.0, 0.0, 0.0]))
        .expect("step");
    let r = *e.record();
    assert!(
        r.new_damage_mm > 0.0 && r.damage_mm == r.new_damage_mm,
        "{r:?}"
    );
    assert!(r.grip_force_mn > 50.0, "the channel resists: {r:?}");
    // −β for the damage: the same step without damage would earn β more.
    let prev = Record {
        step: r.step - 1,
        ..r
    };
    let undamaged = Record {
        new_damage_mm: 0.0,
        ..r
    };
    let d = surgery::reward::suture_v1(&prev, &undamaged, &[])
        - surgery::reward::suture_v1(&prev, &r, &[]);
    assert!((d - 10.0).abs() < 1e-12);
    assert!(step.reward < -5.0, "{}", step.reward);
    // Further sideways motion keeps tearing.
    if !step.done() {
        e.step(action(Task::Suture, &[0.0, 1.0, 0.0, 0.0]))
            .expect("step");
        assert!(e.record().damage_mm > r.damage_mm);
    }
}

#[test]
fn withdrawing_the_needle_is_a_phase_regression_that_ends_the_episode() {
    let mut e = env(Task::Suture);
    suture_until_inserted(&mut e, 4);
    let steps = drive(&mut e, Task::Suture, &[0.0, 0.0, 1.0, 0.0], 10);
    let last = steps.last().expect("steps");
    let r = *e.record();
    assert!(
        last.terminated && !last.info.success && r.phase == PHASE_OUTSIDE && r.grasped,
        "{r:?}"
    );
    assert!(last.reward < -9.0, "−ψ: {}", last.reward);
}

#[test]
fn depth_at_the_image_centre_is_the_distance_to_the_tissue_plane() {
    for size in [224u32, 128] {
        let options = SurgeryOptions {
            image_size_px: size,
            ..SurgeryOptions::default()
        };
        let mut e = SurgeryEnv::new(Task::Suture, &options).expect("env");
        e.reset(0);
        let mut depth = vec![0u8; (size * size * 4) as usize];
        e.render("depth", &mut depth).expect("depth");
        let c = (size / 2) as usize;
        let at = (c * size as usize + c) * 4;
        let d = f32::from_le_bytes([depth[at], depth[at + 1], depth[at + 2], depth[at + 3]]);
        let want = e
            .camera()
            .depth_to_plane(c as f64 + 0.5, c as f64 + 0.5, 0.0)
            .expect("hits");
        assert!((f64::from(d) - want).abs() < 0.5, "{d} vs {want}");
        assert!((want - 70f64.hypot(90.0)).abs() < 1.0);
        // Depth is rendered from the pose of `rgb`: the same after an rgb render.
        let mut rgb = vec![0u8; (size * size * 3) as usize];
        e.render("rgb", &mut rgb).expect("rgb");
        let mut again = vec![0u8; depth.len()];
        e.render("depth", &mut again).expect("depth");
        assert_eq!(depth, again);
    }
}

/// Centroid x of the pixels of a colour (within a shading tolerance).
fn centroid_x(rgb: &[u8], width: usize, want: [u8; 3]) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        let close = px
            .iter()
            .zip(want)
            .all(|(&a, b)| (i32::from(a) - i32::from(b)).abs() <= 3);
        if close {
            sum += (i % width) as f64;
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

#[test]
fn stereo_disparity_has_the_right_sign_and_targets_have_their_colours() {
    let size = 224usize;
    let mut e = env(Task::Suture);
    e.reset(0);
    let mut left = vec![0u8; size * size * 3];
    let mut right = left.clone();
    let mut mono = left.clone();
    e.render("left", &mut left).expect("left");
    e.render("right", &mut right).expect("right");
    e.render("rgb", &mut mono).expect("rgb");
    let red = surgery::render::EGRESS_RGB;
    let blue = surgery::render::INGRESS_RGB;
    let (xl, xr, xm) = (
        centroid_x(&left, size, red).expect("egress in left"),
        centroid_x(&right, size, red).expect("egress in right"),
        centroid_x(&mono, size, red).expect("egress in rgb"),
    );
    assert!(
        xl > xm && xm > xr,
        "disparity: left {xl}, centre {xm}, right {xr}"
    );
    assert!(
        centroid_x(&mono, size, blue).is_some(),
        "ingress is blue before entry"
    );
    // Once entered the ingress turns green.
    suture_until_inserted(&mut e, 0);
    e.render("rgb", &mut mono).expect("rgb");
    assert!(centroid_x(&mono, size, blue).is_none());
    assert!(centroid_x(&mono, size, surgery::render::INGRESS_ENTERED_RGB).is_some());
}

#[test]
fn image_observations_and_dents_show_in_the_image() {
    let options = SurgeryOptions {
        mode: ObsMode::Image,
        image_size_px: 96,
        ..SurgeryOptions::default()
    };
    let mut e = SurgeryEnv::new(Task::Suture, &options).expect("env");
    let obs = e.reset(3);
    let frame = obs.image.expect("image");
    assert_eq!(frame.pixels.len(), 96 * 96 * 3);
    let mut rgb = vec![0u8; frame.pixels.len()];
    e.render("rgb", &mut rgb).expect("rgb");
    assert_eq!(rgb, frame.pixels, "the observation is the rgb camera");
    // Press the tissue, then lift the needle far away: the dent is still in the image.
    drive(&mut e, Task::Suture, &[0.0, 0.0, 0.0, 1.0], 6);
    drive(&mut e, Task::Suture, &[0.0, 0.0, -1.0, 0.0], 9);
    assert!(e.record().max_dent_mm > 1.0, "{:?}", e.record());
    let mut dented = vec![0u8; 96 * 96 * 4];
    e.render("depth", &mut dented).expect("depth");
    let mut flat_env = SurgeryEnv::new(Task::Suture, &options).expect("env");
    flat_env.reset(3);
    let mut flat = dented.clone();
    flat_env.render("depth", &mut flat).expect("depth");
    let deeper = dented
        .chunks_exact(4)
        .zip(flat.chunks_exact(4))
        .filter(|(a, b)| {
            let (a, b) = (
                f32::from_le_bytes([a[0], a[1], a[2], a[3]]),
                f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            );
            a > b + 0.3 && a < 500.0
        })
        .count();
    assert!(deeper > 5, "{deeper} pixels see the dent deeper");
}

/// The camera stacks of image observations: stereo interleaves the left and right renders
/// (6 channels), mono + depth appends the depth render quantised by `env::depth_to_u8` over
/// the depth camera's stored range (4 channels); state mode renders nothing.
#[test]
fn stereo_and_depth_observations_stack_the_camera_renders() {
    use hbl::env::ImageInput;
    let size = 32u32;
    let px = (size * size) as usize;
    for input in [ImageInput::Stereo, ImageInput::MonoDepth] {
        let options = SurgeryOptions {
            mode: ObsMode::Image,
            image_size_px: size,
            image_input: input,
            ..SurgeryOptions::default()
        };
        let mut e = SurgeryEnv::new(Task::Reach, &options).expect("env");
        let mut obs = e.reset(5);
        for step in 0..3 {
            let frame = obs.image.clone().expect("image");
            let c = input.channels() as usize;
            assert_eq!(
                (frame.width_px, frame.height_px, frame.channels),
                (size, size, c as u32)
            );
            assert_eq!(frame.pixels.len(), px * c);
            let render = |e: &mut SurgeryEnv, cam: &str, bytes: usize| {
                let mut b = vec![0u8; bytes];
                e.render(cam, &mut b).expect("render");
                b
            };
            match input {
                ImageInput::Stereo => {
                    let l = render(&mut e, "left", px * 3);
                    let r = render(&mut e, "right", px * 3);
                    assert_ne!(l, r, "the eyes see different images");
                    for p in 0..px {
                        assert_eq!(&frame.pixels[p * 6..p * 6 + 3], &l[p * 3..p * 3 + 3]);
                        assert_eq!(&frame.pixels[p * 6 + 3..p * 6 + 6], &r[p * 3..p * 3 + 3]);
                    }
                }
                _ => {
                    let rgb = render(&mut e, "rgb", px * 3);
                    let depth = render(&mut e, "depth", px * 4);
                    let range = e
                        .cameras()
                        .iter()
                        .find(|c| c.name == "depth")
                        .and_then(|c| c.depth_range_mm)
                        .expect("the depth camera names its range");
                    assert_eq!(range, surgery::depth_image_range());
                    let mut seen = std::collections::BTreeSet::new();
                    for p in 0..px {
                        assert_eq!(&frame.pixels[p * 4..p * 4 + 3], &rgb[p * 3..p * 3 + 3]);
                        let d = &depth[p * 4..p * 4 + 4];
                        let mm = f32::from_le_bytes([d[0], d[1], d[2], d[3]]);
                        assert_eq!(frame.pixels[p * 4 + 3], hbl::env::depth_to_u8(mm, range));
                        seen.insert(frame.pixels[p * 4 + 3]);
                    }
                    // The scene spans many codes: the range fits it.
                    assert!(seen.len() > 20, "{} depth codes", seen.len());
                }
            }
            obs = e.step(13 + step).expect("step").observation;
        }
        let state = SurgeryOptions {
            mode: ObsMode::State,
            ..options
        };
        let mut e = SurgeryEnv::new(Task::Reach, &state).expect("env");
        assert!(e.reset(5).image.is_none());
    }
}

#[test]
fn bad_input_is_a_clear_error() {
    let err = |r: Result<Box<dyn Env>, hbl::env::EnvError>| {
        r.err().map(|e| e.to_string()).unwrap_or_default()
    };
    let unknown = err(sim::make_env("surgery:knot", ObsMode::State));
    assert!(
        unknown.contains("surgery:knot") && unknown.contains("surgery:reach"),
        "{unknown}"
    );
    for size in [0u32, 4098, 5000] {
        let m = err(sim::make_env_with(
            "surgery:reach",
            &EnvOptions {
                image_size_px: size,
                ..EnvOptions::default()
            },
        ));
        assert!(m.contains("4096") && m.contains(&size.to_string()), "{m}");
    }
    assert!(
        !err(sim::make_env_with(
            "surgery:reach",
            &EnvOptions {
                image_size_px: 85,
                ..EnvOptions::default()
            }
        ))
        .is_empty()
    );
    for step in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let m = err(sim::make_env_with(
            "surgery:suture",
            &EnvOptions {
                step_size_mm: step,
                ..EnvOptions::default()
            },
        ));
        assert!(m.contains("step size"), "{step}: {m}");
    }
    let m = err(sim::make_env_with(
        "surgery:reach",
        &EnvOptions {
            reward_version: "v7".into(),
            ..EnvOptions::default()
        },
    ));
    assert!(m.contains("v7") && m.contains("v1"), "{m}");
    let mut e = env(Task::Reach);
    assert!(
        matches!(e.step(0), Err(EnvError::NeedsReset)),
        "step before reset"
    );
    e.reset(0);
    let mut buf = vec![0u8; 224 * 224 * 3];
    let m = e
        .render("stereo", &mut buf)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(m.contains("stereo") && m.contains("left"), "{m}");
    assert!(
        matches!(e.render("depth", &mut buf), Err(EnvError::FrameSize { .. })),
        "depth needs 4 bytes per pixel"
    );
    assert!(matches!(
        e.step(27),
        Err(EnvError::ActionOutOfRange { index: 27, .. })
    ));
    // The recorder's camera modes find what they need.
    assert!(hbl::record::CameraChoice::parse("mono,stereo,depth").is_ok());
    assert!(matches!(
        hbl::record::CameraChoice::parse("quad"),
        Err(hbl::record::RecordError::BadCameraChoice { word }) if word == "quad"
    ));
}

#[derive(Clone, Default)]
struct Capture(Arc<Mutex<Vec<u8>>>);

impl Write for Capture {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if let Ok(mut v) = self.0.lock() {
            v.extend_from_slice(buf);
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[test]
fn non_finite_physics_truncates_the_episode_with_a_logged_reason() {
    let log = Capture::default();
    let writer = log.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .finish();
    let mut e = env(Task::Suture);
    e.reset(0);
    e.step(action(Task::Suture, &[0.0, 0.0, -1.0, 0.0]))
        .expect("step");
    let before = *e.record();
    e.inject_physics_fault();
    let step = tracing::subscriber::with_default(subscriber, || e.step(0).expect("step"));
    let r = *e.record();
    assert!(
        step.truncated && !step.terminated && r.physics_fault,
        "{r:?}"
    );
    assert_eq!(
        r.tip_world_mm, before.tip_world_mm,
        "the last finite state is kept"
    );
    let mut values = Vec::new();
    e.sim_state(&mut values);
    assert!(values.iter().all(|v| v.is_finite()));
    assert!(step.reward.is_finite() && step.observation.state.iter().all(|v| v.is_finite()));
    let text =
        String::from_utf8(log.0.lock().map(|v| v.clone()).unwrap_or_default()).unwrap_or_default();
    assert!(
        text.contains("non-finite") && text.contains("surgery:suture"),
        "{text}"
    );
    assert!(
        matches!(e.step(0), Err(EnvError::NeedsReset)),
        "the episode is over"
    );
    let mut obs = Observation::default();
    e.reset_into(1, &mut obs);
    assert!(e.step(0).is_ok(), "a reset recovers");
}

#[test]
fn aux_target_is_the_tip_and_the_current_target_in_the_camera_frame() {
    let mut e = env(Task::Suture);
    let obs = e.reset(0);
    let aux = e.aux_target().expect("aux");
    assert_eq!(&aux[..3], &obs.state[5..8]);
    assert_eq!(&aux[3..], &obs.state[14..17], "phase 1: the ingress");
    suture_until_inserted(&mut e, 0);
    let step = e
        .step(action(Task::Suture, &[0.0, 0.0, 0.0, 1.0]))
        .expect("step");
    assert_eq!(e.record().phase, PHASE_INSERTED);
    let mut aux = [0f32; surgery::AUX_TARGET_LEN];
    e.aux_target_into(&mut aux);
    assert_eq!(&aux[..3], &step.observation.state[5..8]);
    assert_eq!(
        &aux[3..],
        &step.observation.state[17..20],
        "phase 2: the egress"
    );
}

#[test]
fn latency_options_slow_steps_and_resets() {
    let options = EnvOptions {
        sim_latency_ms: 30,
        reset_latency_ms: 50,
        ..EnvOptions::default()
    };
    let mut e = sim::make_env_with("surgery:reach", &options).expect("env");
    let t = Instant::now();
    e.reset(0);
    assert!(t.elapsed().as_millis() >= 50);
    let t = Instant::now();
    e.step(13).expect("step");
    e.step(13).expect("step");
    assert!(t.elapsed().as_millis() >= 60);
    let fast = sim::make_surgery_env(
        "surgery:reach",
        &EnvOptions {
            step_size_mm: 2.0,
            ..EnvOptions::default()
        },
    )
    .expect("env");
    assert_eq!(fast.options().step_mm, 2.0);
}
