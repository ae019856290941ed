//! Needle Master through the public API: golden kinematics, gates and caps, tissue, episode
//! ends, success, rewards recomputed from records, rendering, the vectorised environment's
//! determinism, the importer on the shared reference levels, the expert, and bad input.

use std::f64::consts::{FRAC_PI_4, PI};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hbl::env::{
    Env, EnvError, ObsMode, Policy, UniformRandomPolicy, VecEnv, episode_seed, policy_seed,
};
use hbl::sim::needle::{GateEvent, Level, LevelSource, NeedleEnv, NeedleOptions, Record};
use hbl::sim::{EnvOptions, make_env, make_env_with, make_needle_env, make_policy, resolve_reward};

const STRAIGHT: u32 = 25;
const FULL_RIGHT: u32 = 50;

fn shared_levels() -> Option<PathBuf> {
    let dir =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/reference/needle_master_levels");
    if dir.is_dir() {
        Some(dir)
    } else {
        println!("skipped: {} is absent", dir.display());
        None
    }
}

/// A vertical gate like those of the reference's level 9, centred at (x, y) screen px.
fn gate(x: f64, y: f64) -> serde_json::Value {
    let (l, r, t, b) = (x - 64.8, x + 64.8, y - 108.0, y + 108.0);
    serde_json::json!({
        "centre_px": [x, y],
        "angle_rad": 0.0,
        "frame_px": [[r, b], [r, t], [l, t], [l, b]],
        "top_cap_px": [[r, b], [r, b - 20.0], [l, b - 20.0], [l, b]],
        "bottom_cap_px": [[r, t], [r, t + 20.0], [l, t + 20.0], [l, t]],
    })
}

fn rect(deep: bool, x0: f64, x1: f64) -> serde_json::Value {
    serde_json::json!({"deep": deep, "outline_px": [[x0, 0.0], [x1, 0.0], [x1, 1080.0], [x0, 1080.0]]})
}

/// A level with the needle starting at (x, y) screen px facing right.
fn level(
    start: (f64, f64),
    gates: Vec<serde_json::Value>,
    tissue: Vec<serde_json::Value>,
) -> Arc<Level> {
    let json = serde_json::json!({
        "format": "hbl-needle-level",
        "version": 1,
        "name": "test",
        "canvas_px": [1920, 1080],
        "needle_start": [start.0, start.1, PI],
        "gates": gates,
        "tissue": tissue,
    });
    Arc::new(Level::from_json(&json.to_string(), "test.json").expect("test level parses"))
}

fn env_on(level: Arc<Level>) -> NeedleEnv {
    NeedleEnv::new(
        "needle:test",
        LevelSource::Fixed(level),
        &NeedleOptions::default(),
    )
    .expect("env builds")
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

#[test]
fn golden_kinematics_and_rewards() {
    let mut env = make_needle_env("needle:two-gates", &EnvOptions::default()).expect("env");
    let obs = env.reset(0);
    assert_eq!(obs.state, vec![0.05f32, 0.9, 0.5, 0.4, 0.5, 0.0]);
    assert!(obs.image.is_none());

    // Straight: 50 px to the right, exactly.
    let s = env.step(STRAIGHT).expect("step");
    let r = *env.record();
    assert_eq!(
        (r.tip_x_px, r.tip_y_up_px, r.heading_rad),
        (146.0, 972.0, PI)
    );
    assert_eq!(s.executed_action, vec![0.0]);
    assert!(close(s.reward, -0.001), "first step: no distance term");

    let s = env.step(STRAIGHT).expect("step");
    let d1 = (622.0f64 * 622.0 + 432.0 * 432.0).sqrt();
    let d2 = (572.0f64 * 572.0 + 432.0 * 432.0).sqrt();
    assert!(close(s.reward, ((d1 - d2) / 1000.0 - 0.01) / 10.0));

    // Full right turn: heading π + π/4, the tip moves 50 px down-right on screen.
    let s = env.step(FULL_RIGHT).expect("step");
    assert_eq!(s.executed_action, vec![1.0]);
    let r = *env.record();
    let diag = 50.0 * std::f64::consts::FRAC_1_SQRT_2;
    assert!(
        close(r.tip_x_px, 196.0 + diag) && close(r.tip_y_up_px, 972.0 - diag),
        "{r:?}"
    );
    assert!(close(r.heading_rad, PI + FRAC_PI_4) && close(r.heading_change_rad, FRAC_PI_4));
    assert_eq!((r.damage, r.in_tissue), (0.0, false));

    // Full left turn back: heading π, moving right again.
    env.step(0).expect("step");
    let r = *env.record();
    assert!(
        close(r.tip_x_px, 246.0 + diag)
            && close(r.tip_y_up_px, 972.0 - diag)
            && close(r.heading_rad, PI)
    );
    assert_eq!(r.step, 4);
    let state = env.step(STRAIGHT).expect("step").observation.state;
    assert!((f64::from(state[0]) - (296.0 + diag) / 1920.0).abs() < 1e-6);
    assert!((f64::from(state[2]) - 0.5).abs() < 1e-6);

    // Steering one bin is π/100.
    let s = env.step(26).expect("step");
    assert!(close(s.executed_action[0], 0.04));
    assert!(close(env.record().heading_change_rad, PI / 100.0));
}

#[test]
fn canvas_edges_clamp_the_tip() {
    let mut env = env_on(level((1900.0, 540.0), vec![gate(300.0, 540.0)], vec![]));
    env.reset(0);
    env.step(STRAIGHT).expect("step");
    assert_eq!(env.record().tip_x_px, 1920.0);
    // Stuck against the edge: the distance does not change, the reward says "no standing still".
    let s = env.step(STRAIGHT).expect("step");
    assert_eq!(env.record().tip_x_px, 1920.0);
    assert!(close(s.reward, (-0.5 - 0.01) / 10.0));
}

#[test]
fn gate_passes_when_the_tip_lands_inside() {
    let mut env = env_on(level((600.0, 540.0), vec![gate(768.0, 540.0)], vec![]));
    env.reset(0);
    env.step(STRAIGHT).expect("step");
    env.step(STRAIGHT).expect("step");
    assert_eq!(
        env.record().gate_event,
        GateEvent::None,
        "x = 700 is still left of the frame"
    );
    let s = env.step(STRAIGHT).expect("step");
    assert_eq!(env.record().gate_event, GateEvent::Passed);
    assert!(close(s.reward, 9.999));
    assert!(
        !s.terminated && s.info.success,
        "all gates passed; the episode ends next step"
    );
    let s = env.step(STRAIGHT).expect("step");
    assert_eq!(env.record().gate_event, GateEvent::Done);
    assert!(s.terminated && !s.truncated && s.info.success);
    assert_eq!(s.reward, 0.0);
    assert!(matches!(env.step(STRAIGHT), Err(EnvError::NeedsReset)));
}

#[test]
fn gate_fails_through_a_cap() {
    // y = 640 runs through the 628–648 cap band at the gate's lower end.
    let mut env = env_on(level((600.0, 640.0), vec![gate(768.0, 540.0)], vec![]));
    env.reset(0);
    env.step(STRAIGHT).expect("step");
    env.step(STRAIGHT).expect("step");
    let s = env.step(STRAIGHT).expect("step");
    assert_eq!(env.record().gate_event, GateEvent::Failed);
    assert!(close(s.reward, 1.999));
    let s = env.step(STRAIGHT).expect("step");
    assert!(
        s.terminated && !s.info.success,
        "a failed gate is no success"
    );
    assert_eq!(env.record().gates_passed, 0);

    // Crossing the upper cap diagonally fails too, even though the tip lands in the frame.
    let mut env = env_on(level((700.0, 400.0), vec![gate(768.0, 540.0)], vec![]));
    env.reset(0);
    env.step(FULL_RIGHT).expect("step");
    assert_eq!(env.record().gate_event, GateEvent::Failed);

    // Passing beside the gate resolves nothing.
    let mut env = env_on(level((600.0, 700.0), vec![gate(768.0, 540.0)], vec![]));
    env.reset(0);
    for _ in 0..6 {
        env.step(STRAIGHT).expect("step");
        assert_eq!(env.record().gate_event, GateEvent::None);
    }
}

#[test]
fn success_needs_every_gate_passed() {
    // The two-gate geometry entered straight at mid-height: both gates pass.
    let mut env = env_on(level(
        (96.0, 540.0),
        vec![gate(768.0, 540.0), gate(1152.0, 540.0)],
        vec![rect(false, 480.0, 1440.0)],
    ));
    env.reset(0);
    let mut events = Vec::new();
    let mut last = None;
    for _ in 0..30 {
        let s = env.step(STRAIGHT).expect("step");
        events.push(env.record().gate_event);
        if s.done() {
            last = Some(s);
            break;
        }
    }
    let last = last.expect("episode ends");
    assert_eq!(
        events.iter().filter(|e| **e == GateEvent::Passed).count(),
        2
    );
    assert_eq!(
        events.len(),
        21,
        "gates pass at steps 13 and 20, done at 21"
    );
    assert!(last.terminated && last.info.success);
    assert_eq!(env.record().damage, 0.0, "no steering, no damage");

    // Second gate raised so the path runs through its cap: one pass, one fail, no success.
    let mut env = env_on(level(
        (96.0, 540.0),
        vec![gate(768.0, 540.0), gate(1152.0, 440.0)],
        vec![],
    ));
    env.reset(0);
    let last = loop {
        let s = env.step(STRAIGHT).expect("step");
        if s.done() {
            break s;
        }
    };
    assert!(last.terminated && !last.info.success);
    assert_eq!(env.record().gates_passed, 1);
}

#[test]
fn tissue_damps_rotation_and_takes_damage() {
    let mut env = env_on(level(
        (600.0, 540.0),
        vec![gate(1700.0, 540.0)],
        vec![rect(false, 500.0, 1400.0)],
    ));
    env.reset(0);
    let s = env.step(FULL_RIGHT).expect("step");
    let r = *env.record();
    assert!(r.in_tissue && r.tissue_index == 0);
    assert_eq!(
        r.heading_change_rad, 0.02,
        "a full turn is damped to 0.02 rad"
    );
    assert!(close(r.heading_rad, PI + 0.02));
    assert!(
        close(r.tip_x_px, 600.0 - 50.0 * (PI + 0.02).cos()),
        "the move follows the damped heading"
    );
    let full_damage = (FRAC_PI_4 / 2.0 - 0.01) * 100.0;
    assert!(close(r.new_damage, full_damage) && close(r.damage, full_damage));
    assert!(close(s.reward, (-0.01 - full_damage / 100.0) / 10.0));

    // One bin: still 0.02 rad, far less damage. Straight: no damage.
    env.step(26).expect("step");
    let r = *env.record();
    assert_eq!(r.heading_change_rad, 0.02);
    assert!(close(r.new_damage, (PI / 200.0 - 0.01) * 100.0));
    env.step(STRAIGHT).expect("step");
    assert_eq!(env.record().new_damage, 0.0);

    // Damage over 100 ends the episode with a penalty.
    env.step(0).expect("step");
    let s = env.step(0).expect("step");
    let r = *env.record();
    assert!(r.damage > 100.0 && s.terminated && !s.truncated);
    assert!(
        s.reward < -2.0,
        "the −20 damage penalty applies: {}",
        s.reward
    );
}

#[test]
fn deep_tissue_is_fatal() {
    let mut env = env_on(level(
        (600.0, 540.0),
        vec![gate(1700.0, 540.0)],
        vec![rect(true, 680.0, 900.0)],
    ));
    env.reset(0);
    let s = env.step(STRAIGHT).expect("step");
    assert!(!s.done());
    let s = env.step(STRAIGHT).expect("step");
    assert!(env.record().in_deep_tissue);
    assert!(s.terminated && !s.truncated && !s.info.success);
    assert!(close(s.reward, (0.05 - 0.01 - 20.0) / 10.0));
}

#[test]
fn time_limit_truncates() {
    let mut env = make_env("needle:two-gates", ObsMode::State).expect("env");
    env.reset(1);
    for t in 1..=150u32 {
        let s = env.step(STRAIGHT).expect("step");
        assert_eq!(s.info.step_index, t);
        if t < 150 {
            assert!(!s.done(), "step {t}");
        } else {
            assert!(s.truncated && !s.terminated && !s.info.success);
        }
    }
    assert!(matches!(env.step(STRAIGHT), Err(EnvError::NeedsReset)));
    env.reset(1);
    assert!(env.step(STRAIGHT).is_ok());
}

#[test]
fn stored_records_reproduce_live_rewards_bit_for_bit() {
    for (name, version) in [
        ("needle:two-gates", "v1"),
        ("needle:random", "v1"),
        ("needle:two-gates", "v2"),
    ] {
        let flat = resolve_reward(name, version, None)
            .expect("registered")
            .reward;
        let options = EnvOptions {
            reward_version: version.into(),
            ..EnvOptions::default()
        };
        let mut env = make_env_with(name, &options).expect("env");
        assert_eq!(env.reward_version(), version);
        let spec = env.spec().clone();
        let mut policy = make_policy("ou:expert", name, &spec).expect("policy");
        let mut checked = 0;
        for episode in 0..6 {
            let seed = episode_seed(3, episode);
            let mut obs = env.reset(seed);
            policy.reset(policy_seed(seed));
            let mut prev = Vec::new();
            env.sim_state(&mut prev);
            assert_eq!(prev.len(), spec.sim_state_len());
            loop {
                let s = env.step(policy.act(&obs)).expect("step");
                let mut rec = Vec::new();
                env.sim_state(&mut rec);
                let mut offset = 0;
                for f in &spec.sim_state_fields {
                    for k in 0..f.len as usize {
                        assert!(
                            f.dtype.holds(rec[offset + k]),
                            "{} holds {}",
                            f.name,
                            rec[offset + k]
                        );
                    }
                    offset += f.len as usize;
                }
                let again = flat(&prev, &rec, &s.executed_action).expect("records decode");
                assert_eq!(again.to_bits(), s.reward.to_bits());
                let decoded = Record::from_values(&rec).expect("decodes");
                assert_eq!(hbl::sim::needle::reward::terminated(&decoded), s.terminated);
                checked += 1;
                prev = rec;
                let done = s.done();
                obs = s.observation;
                if done {
                    break;
                }
            }
        }
        assert!(checked > 50, "{name}: {checked} steps");
    }
}

#[test]
fn expert_passes_both_gates_of_two_gates() {
    let mut env = make_needle_env("needle:two-gates", &EnvOptions::default()).expect("env");
    let spec = env.spec().clone();
    let mut expert = make_policy("expert", "needle:two-gates", &spec).expect("expert");
    let mut obs = env.reset(0);
    expert.reset(0);
    let mut ret = 0.0;
    let last = loop {
        let s = env.step(expert.act(&obs)).expect("step");
        ret += s.reward;
        obs = s.observation.clone();
        if s.done() {
            break s;
        }
    };
    let r = *env.record();
    assert!(last.terminated && last.info.success, "expert: {r:?}");
    assert_eq!(r.gates_passed, 2);
    assert!(r.damage < 100.0);
    assert!(ret > 19.0, "return {ret}");
    println!(
        "expert on needle:two-gates: {} steps, return {ret:.3}, damage {:.2}",
        r.step, r.damage
    );
}

#[test]
fn image_observations_render_the_scene() {
    let options = EnvOptions {
        mode: ObsMode::Mixed,
        ..EnvOptions::default()
    };
    let mut env = make_env_with("needle:two-gates", &options).expect("env");
    assert_eq!(env.cameras()[0].name, "rgb");
    assert_eq!(
        (env.cameras()[0].width_px, env.cameras()[0].height_px),
        (224, 224)
    );
    let obs = env.reset(0);
    assert_eq!(obs.state.len(), 6);
    let image = obs.image.expect("mixed mode has an image");
    assert_eq!(image.pixels.len(), 224 * 224 * 3);
    let px = |x: usize, y: usize| -> [u8; 3] {
        let i = 3 * (y * 224 + x);
        [image.pixels[i], image.pixels[i + 1], image.pixels[i + 2]]
    };
    assert_eq!(px(0, 0), [99, 153, 174], "background");
    assert_eq!(px(151, 186), [232, 146, 124], "light tissue");
    assert_eq!(px(89, 112), [251, 216, 114], "gate frame");
    assert_eq!(px(7, 22), [0, 0, 0], "needle, just behind its tip");

    // Rendering lazily or every step gives the same final frame; a 64 px camera works too.
    let mut every = make_env_with(
        "needle:two-gates",
        &EnvOptions {
            mode: ObsMode::Image,
            ..options.clone()
        },
    )
    .expect("env");
    let mut lazy = make_env("needle:two-gates", ObsMode::State).expect("env");
    every.reset(0);
    lazy.reset(0);
    let spec = lazy.spec().clone();
    let mut policy = make_policy("ou:expert", "needle:two-gates", &spec).expect("policy");
    policy.reset(4);
    let mut obs = lazy.reset(0);
    for _ in 0..40 {
        let a = policy.act(&obs);
        let s = lazy.step(a).expect("step");
        every.step(a).expect("step");
        let done = s.done();
        obs = s.observation;
        if done {
            break;
        }
    }
    let mut a = vec![0u8; 224 * 224 * 3];
    let mut b = vec![0u8; 224 * 224 * 3];
    every.render("rgb", &mut a).expect("render");
    lazy.render("rgb", &mut b).expect("render");
    assert!(
        a == b,
        "frames must not depend on when earlier frames were drawn"
    );
    assert!(matches!(
        lazy.render("left", &mut b),
        Err(EnvError::UnknownCamera { .. })
    ));
    assert!(matches!(
        lazy.render("rgb", &mut b[..10]),
        Err(EnvError::FrameSize { .. })
    ));

    let mut small = make_env_with(
        "needle:random",
        &EnvOptions {
            image_size_px: 64,
            mode: ObsMode::Image,
            ..options
        },
    )
    .expect("env");
    let obs = small.reset(5);
    assert_eq!(obs.image.expect("image").pixels.len(), 64 * 64 * 3);
}

/// Runs slot-wise random policies on a vectorised environment and fingerprints everything.
fn vec_trace(threads: usize) -> Vec<u64> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    pool.install(|| {
        let envs: Vec<Box<dyn Env>> = (0..5)
            .map(|_| make_env("needle:random", ObsMode::State).expect("env"))
            .collect();
        let mut venv = VecEnv::new(envs, 42).expect("venv");
        let spec = venv.spec().clone();
        let mut policies: Vec<UniformRandomPolicy> = (0..venv.len())
            .map(|i| {
                let mut p = UniformRandomPolicy::new(&spec.action);
                p.reset(i as u64);
                p
            })
            .collect();
        let mut trace = Vec::new();
        let mut record = Vec::new();
        let mut resets = 0;
        for _ in 0..400 {
            let actions: Vec<u32> = (0..venv.len())
                .map(|i| policies[i].act(venv.observation(i)))
                .collect();
            let steps = venv.step(&actions).expect("step");
            for s in &steps {
                trace.push(s.step.reward.to_bits());
                trace.push(u64::from(s.step.terminated) | u64::from(s.step.truncated) << 1);
                trace.extend(
                    s.step
                        .observation
                        .state
                        .iter()
                        .map(|v| u64::from(v.to_bits())),
                );
                trace.extend(
                    s.next_observation()
                        .state
                        .iter()
                        .map(|v| u64::from(v.to_bits())),
                );
                trace.push(s.episode_seed);
                resets += usize::from(s.was_reset);
            }
            for i in 0..venv.len() {
                venv.env(i).sim_state(&mut record);
                trace.extend(record.iter().map(|v| v.to_bits()));
            }
        }
        assert!(resets >= 5, "auto-reset must happen ({resets})");
        trace
    })
}

#[test]
fn vec_env_is_identical_for_any_thread_count() {
    let one = vec_trace(1);
    let two = vec_trace(2);
    assert_eq!(one.len(), two.len());
    assert!(one == two, "1 and 2 threads must agree bit for bit");
}

#[test]
fn vec_env_slots_match_single_env_runs() {
    let envs: Vec<Box<dyn Env>> = (0..3)
        .map(|_| make_env("needle:random", ObsMode::State).expect("env"))
        .collect();
    let mut venv = VecEnv::new(envs, 7).expect("venv");
    let mut single = make_env("needle:random", ObsMode::State).expect("env");
    let slot_seed = hbl::env::derive_seed(7, hbl::env::streams::VEC_SLOT + 2);
    let obs = single.reset(episode_seed(slot_seed, 0));
    assert_eq!(&obs, venv.observation(2));
    for _ in 0..200 {
        let steps = venv.step(&[STRAIGHT, 10, 40]).expect("step");
        let s = &steps[2];
        let t = single.step(40).expect("step");
        assert_eq!(s.step.reward.to_bits(), t.reward.to_bits());
        if t.done() {
            let o = single.reset(episode_seed(slot_seed, s.episode_index + 1));
            assert_eq!(&o, s.next_observation());
        }
    }
    match venv.step(&[0, 0]) {
        Err(EnvError::InvalidOption(m)) => assert!(m.contains("2 actions for"), "{m}"),
        Err(other) => panic!("wrong action count: another error {other}"),
        Ok(_) => panic!("wrong action count accepted"),
    }
}

#[test]
fn vec_env_reports_the_lowest_failing_slot_for_any_thread_count() {
    let n_actions = hbl::sim::needle::action_spec().n_actions();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        pool.install(|| {
            let envs: Vec<Box<dyn Env>> = (0..6)
                .map(|_| make_env("needle:random", ObsMode::State).expect("env"))
                .collect();
            let mut venv = VecEnv::new(envs, 3).expect("venv");
            // Slots 2 and 5 fail, with different out-of-range actions, one in each half.
            let actions = [0, 0, n_actions + 2, 0, 0, n_actions + 5];
            match venv.step(&actions) {
                Err(EnvError::ActionOutOfRange { index, .. }) => {
                    assert_eq!(
                        index,
                        n_actions + 2,
                        "{threads} threads: not slot 2's error"
                    )
                }
                Err(other) => panic!("{threads} threads: another error {other}"),
                Ok(_) => panic!("{threads} threads: out-of-range actions accepted"),
            }
            // A step with valid actions goes on after the error.
            let steps = venv.step(&[0; 6]).expect("a valid step after an error");
            assert_eq!(steps.len(), 6);
        });
    }
}

/// Runs a level file as an environment with the expert to the end of an episode, and renders.
fn run_level_with_the_expert(path: &Path) {
    let name = format!("needle:file={}", path.display());
    let options = EnvOptions {
        image_size_px: 64,
        ..EnvOptions::default()
    };
    let mut env = make_env_with(&name, &options).expect("env");
    let spec = env.spec().clone();
    let mut expert = make_policy("expert", &name, &spec).expect("expert");
    let mut obs = env.reset(0);
    loop {
        let s = env.step(expert.act(&obs)).expect("step");
        let done = s.done();
        obs = s.observation;
        if done {
            break;
        }
    }
    let mut frame = vec![0u8; 64 * 64 * 3];
    env.render("rgb", &mut frame).expect("render");
}

/// Level files in the original game's text format, written for these tests
/// (`datasets/levels/original/`), so that a plain clone tests the importer.
#[test]
fn importer_reads_the_committed_original_format_levels() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/levels/original");
    let load = |name: &str| {
        let path = dir.join(name);
        let level = Level::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        run_level_with_the_expert(&path);
        level
    };
    let empty = load("empty.txt");
    assert_eq!((empty.width_px, empty.height_px), (640, 480));
    assert!(empty.gates.is_empty() && empty.surfaces.is_empty());
    assert_eq!(empty.name, "empty", "a text level is named after its file");

    let tilted = load("tilted.txt");
    assert_eq!((tilted.width_px, tilted.height_px), (1280, 720));
    assert_eq!(tilted.gates.len(), 1);
    let g = &tilted.gates[0];
    assert!(close(g.centre_x_px, 640.0) && close(g.centre_y_up_px, 360.0));
    assert!(
        close(g.angle_rad, -FRAC_PI_4),
        "file angle -π/4 is state angle -π/4"
    );
    let mean_y = |p: &hbl::sim::needle::geometry::Polygon| {
        p.vertices().iter().map(|v| v.y).sum::<f64>() / p.vertices().len() as f64
    };
    assert!(
        mean_y(&g.top_cap) > mean_y(&g.bottom_cap),
        "caps ordered by screen y"
    );
    assert_eq!(tilted.surfaces.len(), 2);
    assert!(!tilted.surfaces[0].deep && tilted.surfaces[1].deep);
    // Surface y is from the bottom in the file, screen y in the level.
    assert!(close(
        tilted.surfaces[1].outline.vertices()[2].y,
        720.0 - 300.0
    ));

    let mut two = load("two-gates.txt");
    two.name = "two-gates".into();
    assert_eq!(
        two,
        Level::two_gates().expect("built-in"),
        "needle:two-gates in the text format"
    );

    // A damaged copy names the file and line.
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.txt");
    let text = std::fs::read_to_string(dir.join("tilted.txt")).unwrap();
    std::fs::write(&bad, text.replace("GateY: 473.1371", "GateY: x")).unwrap();
    let e = Level::load(&bad).expect_err("damaged");
    assert!(
        e.to_string()
            .starts_with(&format!("{}:5: GateY value 1", bad.display())),
        "{e}"
    );
}

#[test]
fn importer_reads_every_shared_level() {
    let Some(dir) = shared_levels() else { return };
    let gate_counts = [
        0, 1, 1, 2, 3, 3, 1, 1, 1, 2, 2, 1, 2, 4, 4, 6, 3, 4, 3, 4, 3,
    ];
    let with_surfaces = [6, 7, 8, 9, 11, 12, 13, 14, 16, 17, 18, 19, 20];
    let mut seen = 0;
    for (n, &gates) in gate_counts.iter().enumerate() {
        let path = dir.join(format!("environment_{n}.txt"));
        let level = Level::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!((level.width_px, level.height_px), (1920, 1080));
        assert_eq!(level.gates.len(), gates, "{}", path.display());
        assert_eq!(
            !level.surfaces.is_empty(),
            with_surfaces.contains(&n),
            "{}",
            path.display()
        );
        for g in &level.gates {
            assert!(g.angle_rad > -PI / 2.0 - 1e-9 && g.angle_rad <= PI / 2.0 + 1e-9);
        }
        // Every level runs as an environment, with the expert, and renders.
        run_level_with_the_expert(&path);
        seen += 1;
    }
    assert_eq!(seen, 21);
    let mut nine = Level::load(&dir.join("environment_9.txt")).expect("level 9");
    nine.name = "two-gates".into();
    assert_eq!(
        nine,
        Level::two_gates().expect("built-in"),
        "needle:two-gates is level 9"
    );
}

#[test]
fn bad_input_gives_clear_errors() {
    let mut env = make_env("needle:two-gates", ObsMode::State).expect("env");
    assert!(matches!(env.step(STRAIGHT), Err(EnvError::NeedsReset)));
    env.reset(0);
    let e = env.step(51).expect_err("out of range").to_string();
    assert!(e.contains("51") && e.contains("0..51"), "{e}");

    let e = make_env("needle:nope", ObsMode::State)
        .err()
        .expect("unknown")
        .to_string();
    assert!(
        e.contains("needle:nope") && e.contains("needle:two-gates"),
        "{e}"
    );

    let dir = tempfile::tempdir().expect("tempdir");
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).expect("write");
        p
    };
    let cases = [
        (
            "truncated.txt",
            "Dimensions: 1920,1080\nGates: 1\nGatePos: 0.4,0.5,1.57\nGateX: 1,2,3,4\n",
            ":5:",
        ),
        (
            "three.txt",
            "Dimensions: 1920,1080\nGates: 1\nGatePos: 0.4,0.5,1.57\nGateX: 1,2,3\nGateY: 1,2,3\n",
            ":4:",
        ),
        (
            "nan.txt",
            "Dimensions: 1920,1080\nGates: 1\nGatePos: 0.4,NaN,1.57\n",
            ":3:",
        ),
        ("garbage.txt", "hello\n", ":1:"),
        (
            "bad.json",
            "{\"format\": \"hbl-needle-level\",\n\"version\": 1,\n\"canvas_px\": [1920, 1080],\n\"gates\": [{\"centre_px\": [1, 2]}]}",
            ":4:",
        ),
    ];
    for (name, text, line) in cases {
        let p = write(name, text);
        let e = make_env(&format!("needle:file={}", p.display()), ObsMode::State)
            .err()
            .expect("must fail")
            .to_string();
        assert!(e.contains(&format!("{}{line}", p.display())), "{name}: {e}");
    }
    let e = make_env("needle:file=/no/such/level.txt", ObsMode::State)
        .err()
        .expect("missing")
        .to_string();
    assert!(e.contains("/no/such/level.txt"), "{e}");
}

/// Needle Master has one RGB camera: image observations of a stereo or depth stack are
/// refused at construction, naming the option and the camera there is; state mode ignores
/// the stack.
#[test]
fn needle_refuses_stereo_and_depth_stacks() {
    use hbl::env::ImageInput;
    for input in [ImageInput::Stereo, ImageInput::MonoDepth] {
        for mode in [ObsMode::Image, ObsMode::Mixed] {
            let options = EnvOptions {
                mode,
                image_size_px: 32,
                image_input: input,
                ..EnvOptions::default()
            };
            let e = make_env_with("needle:two-gates", &options)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(
                e.contains(&format!("camera stack {input}")) && e.contains("(it has: rgb)"),
                "{e}"
            );
        }
        let state = EnvOptions {
            image_input: input,
            ..EnvOptions::default()
        };
        assert!(make_env_with("needle:random", &state).is_ok());
    }
}
