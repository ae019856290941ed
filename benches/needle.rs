//! Needle Master throughput: single-thread state-mode steps/s (no rendering), rendered
//! frames/s at 224×224 and 64×64, and vectorised steps/s on 2 threads.
//!
//! Run with `cargo bench --bench needle`. Actions are drawn up front from a seeded uniform
//! policy, so the figures measure the environment, not the policy.

use std::hint::black_box;
use std::time::{Duration, Instant};

use hbl::env::{Env, ObsMode, Observation, Policy, Step, UniformRandomPolicy, VecEnv};
use hbl::sim::{EnvOptions, make_env, make_env_with};

const MEASURE: Duration = Duration::from_millis(1500);

fn actions(n: usize, seed: u64) -> Vec<u32> {
    let spec = hbl::sim::needle::action_spec();
    let mut policy = UniformRandomPolicy::new(&spec);
    policy.reset(seed);
    let obs = Observation::default();
    (0..n).map(|_| policy.act(&obs)).collect()
}

/// Steps `env` with the action list (cycling), resetting on episode end, for about MEASURE;
/// calls `after_step` after each step. Returns steps per second and the mean episode length.
fn run_single(
    env: &mut dyn Env,
    actions: &[u32],
    mut after_step: impl FnMut(&mut dyn Env),
) -> (f64, f64) {
    let mut obs = Observation::default();
    let mut step = Step::default();
    let mut seed = 0u64;
    env.reset_into(seed, &mut obs);
    let mut steps = 0u64;
    let start = Instant::now();
    loop {
        for &a in actions.iter().take(4096) {
            if env.step_into(a, &mut step).is_err() {
                return (f64::NAN, f64::NAN);
            }
            after_step(env);
            if step.terminated || step.truncated {
                seed += 1;
                env.reset_into(seed, &mut obs);
            }
        }
        steps += 4096;
        black_box(&step);
        if start.elapsed() >= MEASURE {
            break;
        }
    }
    (
        steps as f64 / start.elapsed().as_secs_f64(),
        steps as f64 / (seed.max(1) as f64),
    )
}

fn main() {
    // `cargo bench --bench needle -- WORD` runs only the groups whose name contains WORD
    // (state, render, vec); cargo's own `--bench` flag is ignored.
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let wanted =
        |group: &str| filter.is_empty() || filter.iter().any(|f| group.contains(f.as_str()));
    let acts = actions(4096, 1);

    for name in ["needle:two-gates", "needle:random"]
        .into_iter()
        .filter(|_| wanted("state"))
    {
        let Ok(mut env) = make_env(name, ObsMode::State) else {
            return;
        };
        let (rate, length) = run_single(env.as_mut(), &acts, |_| {});
        println!(
            "{name:<18} state mode, 1 thread, no rendering: {rate:>12.0} steps/s  (random actions, mean episode {length:.0} steps)"
        );
    }

    for size in [224u32, 64].into_iter().filter(|_| wanted("render")) {
        let options = EnvOptions {
            image_size_px: size,
            ..EnvOptions::default()
        };
        let Ok(mut env) = make_env_with("needle:two-gates", &options) else {
            return;
        };
        let mut frame = vec![0u8; (size * size * 3) as usize];
        let (rate, _) = run_single(env.as_mut(), &acts, |env| {
            let _ = env.render("rgb", &mut frame);
            black_box(&frame);
        });
        println!(
            "needle:two-gates   step + render {size}x{size}, 1 thread:  {rate:>12.0} frames/s"
        );
    }

    let vec_runs = [
        (false, 1, 256),
        (false, 2, 256),
        (false, 1, 2048),
        (false, 2, 2048),
        (true, 1, 16),
        (true, 2, 16),
    ];
    for (image_mode, threads, n_envs) in vec_runs.into_iter().filter(|_| wanted("vec")) {
        let Ok(pool) = rayon::ThreadPoolBuilder::new().num_threads(threads).build() else {
            return;
        };
        let mode = if image_mode {
            ObsMode::Image
        } else {
            ObsMode::State
        };
        let rate = pool.install(|| {
            let envs: Vec<Box<dyn Env>> = (0..n_envs)
                .filter_map(|_| make_env("needle:two-gates", mode).ok())
                .collect();
            let Ok(mut venv) = VecEnv::new(envs, 0) else {
                return f64::NAN;
            };
            // One shared table read at a different offset per slot keeps the harness's own
            // memory traffic small; its length is a power of two so that the offset is a
            // mask, not a division (the harness runs on one thread between the steps, so its
            // cost would count against the scaling).
            const TABLE_LEN: usize = 4096;
            let table = actions(TABLE_LEN, 7);
            let mut row = vec![0u32; n_envs];
            let mut steps = 0u64;
            let start = Instant::now();
            let mut t = 0usize;
            while start.elapsed() < MEASURE {
                for _ in 0..64 {
                    for (i, slot) in row.iter_mut().enumerate() {
                        *slot = table[(t + 97 * i) & (TABLE_LEN - 1)];
                    }
                    t += 1;
                    if venv.step(&row).is_err() {
                        return f64::NAN;
                    }
                    steps += n_envs as u64;
                }
            }
            steps as f64 / start.elapsed().as_secs_f64()
        });
        let what = if image_mode {
            "image mode 224x224"
        } else {
            "state mode"
        };
        println!(
            "needle:two-gates   vectorised, {n_envs} envs, {threads} threads, {what}: {rate:>12.0} steps/s"
        );
    }
}
