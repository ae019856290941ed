//! Surgery 3D throughput: single-thread state-mode steps/s for `surgery:reach` and
//! `surgery:suture` (expert and uniform-random actions, resets included), 224×224
//! stereo+depth render rate (left, right and depth of one state, after each step), and step
//! cost against the tissue grid resolution (suture expert, which presses and pierces).
//!
//! Run with `cargo bench --bench surgery` (`-- WORD` runs only the groups whose name contains
//! WORD: `steps`, `render`, `grid`).

use std::hint::black_box;
use std::time::{Duration, Instant};

use hbl::env::{Env, Observation, Policy, Step, UniformRandomPolicy};
use hbl::sim::surgery::{
    SurgeryEnv, SurgeryExpert, SurgeryExpertConfig, SurgeryOptions, Task, TissueParams,
};

const MEASURE: Duration = Duration::from_millis(1500);

/// Steps with `policy` for about MEASURE, resetting on episode end; returns (steps/s,
/// mean episode length, seconds spent in `after_step`).
fn run(
    env: &mut SurgeryEnv,
    policy: &mut dyn Policy,
    mut after_step: impl FnMut(&mut SurgeryEnv) -> Duration,
) -> (f64, f64, f64) {
    let mut obs = Observation::default();
    let mut step = Step::default();
    let mut episodes = 1u64;
    env.reset_into(0, &mut obs);
    policy.reset(0);
    let mut steps = 0u64;
    let mut side = Duration::ZERO;
    let start = Instant::now();
    while start.elapsed() < MEASURE {
        for _ in 0..256 {
            let a = policy.act(&obs);
            if env.step_into(a, &mut step).is_err() {
                return (f64::NAN, f64::NAN, f64::NAN);
            }
            std::mem::swap(&mut obs, &mut step.observation);
            side += after_step(env);
            steps += 1;
            if step.terminated || step.truncated {
                env.reset_into(episodes, &mut obs);
                policy.reset(episodes);
                episodes += 1;
            }
        }
    }
    black_box(&step);
    let total = start.elapsed().as_secs_f64() - side.as_secs_f64();
    (
        steps as f64 / total,
        steps as f64 / episodes as f64,
        side.as_secs_f64(),
    )
}

fn main() {
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let wants =
        |group: &str| filter.is_empty() || filter.iter().any(|w| group.contains(w.as_str()));

    if wants("steps") {
        for task in [Task::Reach, Task::Suture] {
            let mut env = SurgeryEnv::new(task, &SurgeryOptions::default()).expect("env");
            let spec = hbl::sim::surgery::action_spec(task, 1.0);
            let mut expert = SurgeryExpert::new(task, &spec, SurgeryExpertConfig::default());
            let (rate, len, _) = run(&mut env, &mut expert, |_| Duration::ZERO);
            println!(
                "steps  {:<15} expert  {rate:>9.0} steps/s (state mode, 1 thread, mean episode {len:.1} steps)",
                task.env_name()
            );
            let mut random = UniformRandomPolicy::new(&spec);
            let (rate, len, _) = run(&mut env, &mut random, |_| Duration::ZERO);
            println!(
                "steps  {:<15} random  {rate:>9.0} steps/s (state mode, 1 thread, mean episode {len:.1} steps)",
                task.env_name()
            );
        }
    }
    if wants("render") {
        let size = 224;
        let mut env = SurgeryEnv::new(
            Task::Suture,
            &SurgeryOptions {
                image_size_px: size,
                ..SurgeryOptions::default()
            },
        )
        .expect("env");
        let spec = hbl::sim::surgery::action_spec(Task::Suture, 1.0);
        let mut expert = SurgeryExpert::new(Task::Suture, &spec, SurgeryExpertConfig::default());
        let mut left = vec![0u8; (size * size * 3) as usize];
        let mut right = left.clone();
        let mut depth = vec![0u8; (size * size * 4) as usize];
        let mut frames = 0u64;
        let (_, _, secs) = run(&mut env, &mut expert, |env| {
            let t = Instant::now();
            let ok = env.render("left", &mut left).is_ok()
                && env.render("right", &mut right).is_ok()
                && env.render("depth", &mut depth).is_ok();
            black_box((&left, &right, &depth, ok));
            frames += 1;
            t.elapsed()
        });
        println!(
            "render 224x224 stereo+depth   {:>9.0} frames/s (each frame: left + right RGB + depth f32, 1 thread; {:.0} images/s)",
            frames as f64 / secs,
            3.0 * frames as f64 / secs
        );
    }
    if wants("grid") {
        for nodes in [9usize, 17, 33, 65, 129] {
            let options = SurgeryOptions {
                tissue: TissueParams {
                    nodes,
                    ..TissueParams::default()
                },
                ..SurgeryOptions::default()
            };
            let mut env = SurgeryEnv::new(Task::Suture, &options).expect("env");
            let spec = hbl::sim::surgery::action_spec(Task::Suture, 1.0);
            let mut expert =
                SurgeryExpert::new(Task::Suture, &spec, SurgeryExpertConfig::default());
            let (rate, _, _) = run(&mut env, &mut expert, |_| Duration::ZERO);
            println!(
                "grid   {nodes:>3}x{nodes:<3} nodes ({:>5.2} mm)  {rate:>9.0} steps/s  {:>7.1} us/step (suture expert, state mode)",
                50.0 / (nodes - 1) as f64,
                1e6 / rate
            );
        }
    }
}
