//! The learner (`hbl::rl`): per-network data assignment, OU statistics and snapping,
//! BatchNorm isolation of target networks, the replay ring's memory and sampling, resume
//! equivalence, a CI-sized learning test on a tiny deterministic task, the checkpoint policy,
//! `hbl train` / `hbl plot` on Needle Master, and stereo and mono + depth image runs on surgery
//! (6- and 4-channel networks, their checkpoints driving `hbl record`).

use std::path::Path;
use std::sync::atomic::AtomicBool;

use hbl::env::{Env, EnvError, Frame, ObsMode, Observation, OuConfig, Policy, Step};
use hbl::rl::ddqn::module_values;
use hbl::rl::explore::OuNoise;
use hbl::rl::nets::NetKind;
use hbl::rl::replay::{Batch, ReplayBuffer, StepRecord};
use hbl::rl::{CheckpointPolicy, Ddqn, DdqnConfig, NormKind, RunInfo, TrainPlan, metrics};
use hbl::spec::{ActionDim, ActionSpec, CameraSpec, DType, EnvSpec, FieldSpec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const LEN: i32 = 6;
const PX: u32 = 16;

/// A corridor of LEN+1 cells: move left, stay or right (3 bins over [−1, 1]); reaching the
/// right end terminates with +1, every other step costs 0.05; 20 steps truncate. The start
/// cell is `seed % 3`. Images show the agent as a bright column.
struct Corridor {
    spec: EnvSpec,
    cameras: Vec<CameraSpec>,
    mode: ObsMode,
    pos: i32,
    t: u32,
    active: bool,
    /// Frames carry nothing: every pixel black (the mixed-mode control).
    blank: bool,
}

impl Corridor {
    fn new(mode: ObsMode) -> Self {
        Self {
            spec: EnvSpec {
                name: "test:corridor".into(),
                version: 1,
                state_dim: 2,
                state_names: vec![],
                action: ActionSpec {
                    dims: vec![ActionDim {
                        name: "move".into(),
                        bins: 3,
                        low: -1.0,
                        high: 1.0,
                    }],
                },
                control_period_ns: 1,
                max_steps: 20,
                sim_state_fields: vec![FieldSpec::new("pos", DType::I32, 1)],
            },
            cameras: vec![CameraSpec::rgb("rgb", PX, PX)],
            mode,
            pos: 0,
            t: 0,
            active: false,
            blank: false,
        }
    }

    /// The corridor with black frames: an image carries nothing, the state everything.
    fn blank(mode: ObsMode) -> Self {
        Self {
            blank: true,
            ..Self::new(mode)
        }
    }

    fn observe(&self, obs: &mut Observation) {
        obs.state.clear();
        obs.state
            .extend([self.pos as f32 / LEN as f32, self.t as f32 / 20.0]);
        obs.image = self.mode.has_image().then(|| {
            let mut rgb = vec![0u8; (PX * PX * 3) as usize];
            let col = (self.pos * 2) as u32;
            for y in (0..PX).filter(|_| !self.blank) {
                for c in 0..3 {
                    rgb[((y * PX + col) * 3 + c) as usize] = 255;
                }
            }
            Frame {
                width_px: PX,
                height_px: PX,
                channels: 3,
                pixels: rgb,
            }
        });
    }
}

impl Env for Corridor {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn cameras(&self) -> &[CameraSpec] {
        &self.cameras
    }
    fn mode(&self) -> ObsMode {
        self.mode
    }
    fn reward_version(&self) -> &str {
        "v1"
    }
    fn reset_into(&mut self, seed: u64, observation: &mut Observation) {
        self.pos = (seed % 3) as i32;
        self.t = 0;
        self.active = true;
        self.observe(observation);
    }
    fn step_into(&mut self, action_index: u32, out: &mut Step) -> Result<(), EnvError> {
        if action_index >= 3 {
            return Err(EnvError::ActionOutOfRange {
                index: action_index,
                n_actions: 3,
            });
        }
        if !self.active {
            return Err(EnvError::NeedsReset);
        }
        self.pos = (self.pos + action_index as i32 - 1).clamp(0, LEN);
        self.t += 1;
        out.action_index = action_index;
        out.executed_action = vec![f64::from(action_index) - 1.0];
        out.terminated = self.pos == LEN;
        out.truncated = !out.terminated && self.t >= 20;
        out.reward = if out.terminated { 1.0 } else { -0.05 };
        out.info.success = out.terminated;
        out.info.step_index = self.t;
        self.active = !(out.terminated || out.truncated);
        self.observe(&mut out.observation);
        Ok(())
    }
    fn sim_state(&self, out: &mut Vec<f64>) {
        out.clear();
        out.push(f64::from(self.pos));
    }
    fn render(&mut self, _camera: &str, out: &mut [u8]) -> Result<(), EnvError> {
        let mut o = Observation::default();
        let mode = self.mode;
        self.mode = ObsMode::Image;
        self.observe(&mut o);
        self.mode = mode;
        if let Some(f) = o.image {
            out.copy_from_slice(&f.pixels);
        }
        Ok(())
    }
}

fn envs(n: usize, mode: ObsMode) -> Vec<Box<dyn Env>> {
    (0..n)
        .map(|_| Box::new(Corridor::new(mode)) as Box<dyn Env>)
        .collect()
}

fn tiny_config() -> DdqnConfig {
    let mut c = DdqnConfig::default();
    c.net.hidden = vec![32, 32];
    c.batch_size = 32;
    c.train_freq = 2;
    c.learning_starts = 200;
    c.learning_rate = 1e-3;
    c.tau = 0.02;
    c.replay_capacity = 5000;
    c.eval_every = 500;
    c.eval_episodes = 3;
    // Image learners pre-train their encoder (the default) at this scale.
    c.pretrain_steps = 300;
    c.pretrain_after = 400;
    c
}

fn info(mode: ObsMode, seed: u64, workers: usize) -> RunInfo {
    RunInfo {
        format_version: hbl::rl::train::RUN_FORMAT_VERSION,
        env: "test:corridor".into(),
        mode,
        image_size_px: PX,
        image_input: hbl::env::ImageInput::Mono,
        seed,
        workers,
        spec: Corridor::new(mode).spec.clone(),
        teacher: None,
        encoder: None,
    }
}

fn run(
    config: &DdqnConfig,
    mode: ObsMode,
    dir: &Path,
    steps: u64,
    resume: bool,
) -> hbl::rl::TrainSummary {
    let plan = TrainPlan {
        config: config.clone(),
        info: info(mode, 7, 2),
        run_dir: dir.to_path_buf(),
        steps,
        resume,
    };
    hbl::rl::train(
        &plan,
        envs(2, mode),
        envs(3, mode),
        &AtomicBool::new(false),
        &mut |_| {},
    )
    .expect("train")
}

#[test]
fn learns_the_corridor_in_seconds_and_the_checkpoint_acts_greedily() {
    let dir = tempfile::tempdir().expect("tmp");
    let run_dir = dir.path().join("run");
    let summary = run(&tiny_config(), ObsMode::State, &run_dir, 4000, false);
    let rows = metrics::read(&run_dir.join(metrics::FILE_NAME)).expect("metrics");
    assert_eq!(rows.len(), 8);
    let last = rows.last().expect("row");
    assert_eq!(
        last.eval_success_rate, 1.0,
        "greedy policy solves the corridor: {rows:?}"
    );
    assert!(summary.first_success_90.is_some());
    // Optimal return from start cell s: LEN − s − 1 steps at −0.05, then +1.
    assert!(last.eval_return_mean > 0.7, "{last:?}");
    // Q-values stay within the achievable range (no divergence).
    assert!(last.q_max < 1.5, "{last:?}");

    // The checkpoint is a policy that solves the task from every start.
    let spec = Corridor::new(ObsMode::State).spec.clone();
    let mut policy = CheckpointPolicy::load(&run_dir, &spec).expect("policy");
    assert_eq!(policy.mode(), ObsMode::State);
    for start in 0..3u64 {
        let mut env = Corridor::new(ObsMode::State);
        let mut obs = env.reset(start);
        policy.reset(start);
        let mut steps = 0;
        loop {
            let step = env.step(policy.act(&obs)).expect("step");
            steps += 1;
            if step.done() {
                assert!(step.info.success, "start {start}: not solved");
                break;
            }
            obs = step.observation;
        }
        assert_eq!(
            steps,
            LEN as u64 - start,
            "start {start}: the greedy path is the shortest"
        );
    }
    // The best evaluation's network is kept too, and it also solves the task.
    let mut best = CheckpointPolicy::load_best(&run_dir, &spec).expect("best");
    let mut env = Corridor::new(ObsMode::State);
    let mut obs = env.reset(0);
    let solved = loop {
        let step = env.step(best.act(&obs)).expect("step");
        if step.done() {
            break step.info.success;
        }
        obs = step.observation;
    };
    assert!(solved, "best network solves the corridor");
    // With OU noise it still acts in range, and a wrong spec is refused.
    let mut noisy = CheckpointPolicy::load(&run_dir, &spec)
        .expect("policy")
        .with_ou(OuConfig::default())
        .expect("ou");
    noisy.reset(1);
    assert!(
        noisy
            .name()
            .starts_with("ou(theta=0.15,sigma=0.5):checkpoint:")
    );
    assert!(noisy.act(&Corridor::new(ObsMode::State).reset(0)) < 3);
    let mut other = spec.clone();
    other.state_dim = 3;
    let Err(e) = CheckpointPolicy::load(&run_dir, &other) else {
        panic!("a policy acted in an environment of another shape");
    };
    let e = e.to_string();
    assert!(
        e.contains("2 states") && e.contains("cannot act in") && e.contains("3 states"),
        "{e}"
    );
}

/// Two runs' `metrics.csv` rows, timing columns cleared, are the same, and so are their
/// checkpoints' learners `la`, `lb` (networks, targets, update counts, replay rings).
fn assert_same_runs(whole: &Path, parts: &Path, la: &Ddqn, lb: &Ddqn) -> usize {
    let strip = |p: &Path| -> Vec<metrics::MetricsRow> {
        metrics::read(&p.join(metrics::FILE_NAME))
            .expect("metrics")
            .iter()
            .map(metrics::MetricsRow::without_timing)
            .collect()
    };
    let (a, b) = (strip(whole), strip(parts));
    // Compared as text: a state network's aux_loss is NaN, which `==` never equals, and
    // `{:?}` prints every f64 exactly.
    assert_eq!(
        format!("{a:?}"),
        format!("{b:?}"),
        "metrics of the resumed run differ"
    );
    for i in 0..2 {
        assert_eq!(
            module_values(la.online(i)),
            module_values(lb.online(i)),
            "online {i}"
        );
        assert_eq!(
            module_values(la.target(i)),
            module_values(lb.target(i)),
            "target {i}"
        );
    }
    assert_eq!(la.updates(), lb.updates());
    assert!(la.replay().same_contents(lb.replay()));
    a.len()
}

#[test]
fn a_resumed_run_equals_an_uninterrupted_one() {
    let dir = tempfile::tempdir().expect("tmp");
    let mut config = tiny_config();
    config.eval_every = 200;
    config.n_step = 3;
    let whole = dir.path().join("whole");
    let parts = dir.path().join("parts");
    run(&config, ObsMode::State, &whole, 1000, false);
    run(&config, ObsMode::State, &parts, 600, false);
    run(&config, ObsMode::State, &parts, 1000, true);
    let spec = Corridor::new(ObsMode::State).spec.clone();
    let load = |p: &Path| {
        Ddqn::load(&p.join("checkpoint"), &config, &spec, NetKind::State, None).expect("load")
    };
    let rows = assert_same_runs(&whole, &parts, &load(&whole), &load(&parts));
    assert_eq!(rows, 5);
    // Resuming needs the same number of environments.
    let plan = TrainPlan {
        config: config.clone(),
        info: info(ObsMode::State, 7, 2),
        run_dir: parts.clone(),
        steps: 1200,
        resume: true,
    };
    assert!(
        hbl::rl::train(
            &plan,
            envs(3, ObsMode::State),
            envs(1, ObsMode::State),
            &AtomicBool::new(false),
            &mut |_| {}
        )
        .is_err()
    );
    // A fresh run refuses a directory that holds one.
    assert!(
        hbl::rl::train(
            &TrainPlan {
                resume: false,
                ..plan
            },
            envs(2, ObsMode::State),
            envs(1, ObsMode::State),
            &AtomicBool::new(false),
            &mut |_| {}
        )
        .is_err()
    );
}

#[test]
fn each_transition_trains_exactly_the_network_of_its_episode() {
    let spec = Corridor::new(ObsMode::State).spec.clone();
    let mut config = tiny_config();
    config.replay_capacity = 1000;
    // One-step transitions, so that each step is one queued transition at once.
    config.n_step = 1;
    let mut d = Ddqn::new(&config, &spec, NetKind::State, None, 0).expect("learner");
    // Episode e has e + 1 steps; episodes 0, 2, 4 → net 0 (1 + 3 + 5 = 9), 1, 3, 5 → net 1 (2 + 4 + 6 = 12).
    let mut env = Corridor::new(ObsMode::State);
    for e in 0..6u64 {
        let mut obs = env.reset(0);
        for t in 0..=e {
            let step = env.step(1).expect("step");
            d.add_transition(
                (e % 2) as usize,
                e,
                StepRecord {
                    obs: &obs,
                    action: step.action_index,
                    reward: step.reward,
                    next_obs: &step.observation,
                    terminated: false,
                    truncated: t == e,
                },
            )
            .expect("add");
            obs = step.observation;
        }
    }
    assert_eq!((d.replay().len(0), d.replay().len(1)), (9, 12));
    // Training samples each network's own queue only: network 1 trains while 0 has no data.
    let mut d = Ddqn::new(&config, &spec, NetKind::State, None, 0).expect("learner");
    let obs = env.reset(0);
    let step = env.step(2).expect("step");
    d.add_transition(
        0,
        1,
        StepRecord {
            obs: &obs,
            action: 2,
            reward: step.reward,
            next_obs: &step.observation,
            terminated: false,
            truncated: false,
        },
    )
    .expect("add");
    assert!(d.update_net(0).expect("update").is_none());
    assert!(d.update_net(1).expect("update").is_some());
    assert_eq!(d.updates(), [0, 1]);
}

#[test]
fn ou_noise_has_its_stationary_spread_and_snaps_to_the_nearest_bin() {
    let action = ActionSpec {
        dims: vec![ActionDim {
            name: "steer".into(),
            bins: 51,
            low: -1.0,
            high: 1.0,
        }],
    };
    let (theta, sigma) = (0.15, 0.5);
    let mut ou = OuNoise::new(&action, theta, sigma);
    let mut xs = Vec::new();
    for episode in 0..200u64 {
        ou.reset(episode);
        assert_eq!(ou.noise(), &[0.0]);
        for t in 0..500 {
            let k = ou.apply(&action, 25);
            let x = ou.noise()[0];
            assert_eq!(
                k,
                action.dims[0].nearest_bin(x.clamp(-1.0, 1.0)),
                "executed bin is the nearest to clip(greedy + x)"
            );
            if t >= 100 {
                xs.push(x);
            }
        }
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    let stationary = sigma / (1.0 - (1.0 - theta) * (1.0 - theta) as f64).sqrt();
    assert!(mean.abs() < 0.05, "mean {mean}");
    assert!(
        (sd / stationary - 1.0).abs() < 0.05,
        "sd {sd} vs stationary {stationary}"
    );
    // Around an off-centre greedy action the clip keeps the action in range.
    ou.reset(3);
    for _ in 0..1000 {
        assert!(ou.apply(&action, 50) <= 50);
    }
}

#[test]
fn target_networks_keep_their_own_batchnorm_statistics() {
    let spec = Corridor::new(ObsMode::State).spec.clone();
    let mut config = tiny_config();
    config.net.norm = NormKind::Batch;
    config.hard_update_period = 1000;
    // `q_values` reads the online network, so that its move is seen.
    config.greedy_net = hbl::rl::GreedyNet::Online;
    let mut d = Ddqn::new(&config, &spec, NetKind::State, None, 3).expect("learner");
    let mut env = Corridor::new(ObsMode::State);
    add_random_episodes(&mut d, &mut env, 40, 1);
    let probe: Vec<Observation> = (0..3u64)
        .map(|s| Corridor::new(ObsMode::State).reset(s))
        .collect();
    let target_stats = d.target(0).batch_norm_statistics();
    let online_stats = d.online(0).batch_norm_statistics();
    assert!(!target_stats.is_empty());
    let target_out = module_values(d.target(0));
    let q_before = d.q_values(&probe).expect("q");
    for _ in 0..5 {
        d.update_net(0).expect("update");
    }
    assert_ne!(
        d.online(0).batch_norm_statistics(),
        online_stats,
        "training moves the online running statistics"
    );
    assert_eq!(
        d.target(0).batch_norm_statistics(),
        target_stats,
        "the target's running statistics are its own"
    );
    assert_eq!(
        module_values(d.target(0)),
        target_out,
        "the target is untouched until its update"
    );
    assert_ne!(d.q_values(&probe).expect("q"), q_before);
    // Acting is in inference mode: a sample's Q-values do not depend on the rest of the batch.
    let alone = d.q_values(&probe[..1]).expect("q");
    assert_eq!(&d.q_values(&probe).expect("q")[..3], &alone[..]);

    // Soft updates mix the running statistics too: θ̄ ← (1 − τ)θ̄ + τθ.
    config.hard_update_period = 0;
    config.tau = 0.5;
    let mut d2 = Ddqn::new(&config, &spec, NetKind::State, None, 3).expect("learner");
    for e in 0..2u64 {
        let mut obs = env.reset(e);
        for _ in 0..10 {
            let step = env.step(0).expect("step");
            d2.add_transition(
                0,
                0,
                StepRecord {
                    obs: &obs,
                    action: 0,
                    reward: step.reward,
                    next_obs: &step.observation,
                    terminated: false,
                    truncated: false,
                },
            )
            .expect("add");
            obs = step.observation;
        }
    }
    let before = d2.target(0).batch_norm_statistics();
    d2.update_net(0).expect("update");
    let online = d2.online(0).batch_norm_statistics();
    let after = d2.target(0).batch_norm_statistics();
    for ((a, b), o) in after.iter().zip(&before).zip(&online) {
        assert!(
            (a - (0.5 * b + 0.5 * o)).abs() < 1e-6,
            "{a} vs mix of {b} and {o}"
        );
    }
}

/// An image learner on corridor frames whose replay holds 30 episodes (both networks').
fn filled_image_learner(config: &DdqnConfig) -> Ddqn {
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let hw = Some((PX as usize, PX as usize));
    let mut d = Ddqn::new(config, &spec, NetKind::Image, hw, 5).expect("learner");
    add_random_episodes(&mut d, &mut Corridor::new(ObsMode::Image), 30, 2);
    d
}

/// Adds `episodes` whole episodes of `env` under uniformly random actions (episode ids 0, 1,
/// …, so both networks get data), from a stream seeded with `seed`; as playback transitions
/// when `offline`.
fn add_random_episodes(d: &mut Ddqn, env: &mut Corridor, episodes: u64, seed: u64) {
    add_random_steps(d, env, episodes, seed, false);
}

fn add_random_steps(d: &mut Ddqn, env: &mut Corridor, episodes: u64, seed: u64, offline: bool) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for e in 0..episodes {
        let mut obs = env.reset(e);
        loop {
            let step = env.step(rng.random_range(0..3)).expect("step");
            d.add_step(0, e, &obs, &step, offline).expect("add");
            if step.done() {
                break;
            }
            obs = step.observation;
        }
    }
}

#[test]
fn the_two_networks_steps_give_the_same_result_on_one_thread_two_threads_or_in_turn() {
    // `update` runs the two image-network steps at once; they must be independent: the same
    // networks come out of a 1-thread pool, a 2-thread pool, and `update_net(0)` then
    // `update_net(1)` (with van Hasselt targets network 1 never reads network 0).
    let mut config = tiny_config();
    config.target = hbl::rl::TargetKind::VanHasselt;
    config.net.cnn_strides = vec![2, 1, 2, 1, 1, 1, 1, 1];
    config.net.cnn_max_width = 16;
    config.batch_size = 8;
    let run = |threads: usize| {
        in_threads(threads, || {
            let mut d = filled_image_learner(&config);
            let mut stats = Vec::new();
            for _ in 0..3 {
                stats.push(d.update().expect("update"));
            }
            (d, stats)
        })
    };
    let values = |d: &Ddqn| {
        (0..2)
            .flat_map(|i| [module_values(d.online(i)), module_values(d.target(i))])
            .collect::<Vec<_>>()
    };
    let (one, one_stats) = run(1);
    let (two, two_stats) = run(2);
    assert_eq!(one.updates(), [3, 3]);
    assert!(
        one_stats
            .iter()
            .all(|s| s.updates == 2 && s.loss.is_finite())
    );
    assert_eq!(one_stats, two_stats);
    assert!(
        values(&one) == values(&two),
        "1 and 2 threads must agree bit for bit"
    );
    let mut in_turn = filled_image_learner(&config);
    for _ in 0..3 {
        in_turn.update_net(0).expect("update");
        in_turn.update_net(1).expect("update");
    }
    assert!(
        values(&one) == values(&in_turn),
        "update equals the steps in turn"
    );
    let fresh = filled_image_learner(&config);
    assert!(
        values(&one) != values(&fresh),
        "the steps changed the networks"
    );
}

#[test]
fn replay_ring_of_64px_frames_stays_within_its_memory_bound() {
    let px = 64usize;
    let capacity = 3000;
    let mut rb = ReplayBuffer::new(capacity, 2, Some((px, px)), 0.99, 1).expect("rb");
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let frame = |v: u32| Frame {
        width_px: px as u32,
        height_px: px as u32,
        channels: 3,
        pixels: vec![(v % 256) as u8; px * px * 3],
    };
    let mut counter = 0u32;
    for e in 0..200u64 {
        let len = rng.random_range(5..40);
        let stream = (e % 4) as usize;
        let mut obs = Observation {
            state: vec![counter as f32, 0.0],
            image: Some(frame(counter)),
        };
        for t in 0..len {
            counter += 1;
            let next = Observation {
                state: vec![counter as f32, 0.0],
                image: Some(frame(counter)),
            };
            rb.add_transition(
                stream,
                (e % 2) as usize,
                StepRecord {
                    obs: &obs,
                    action: 0,
                    reward: 0.0,
                    next_obs: &next,
                    terminated: t + 1 == len,
                    truncated: false,
                },
            )
            .expect("add");
            obs = next;
        }
        counter += 1;
    }
    assert_eq!(rb.observations(), capacity);
    let raw = rb.frame_bytes_held();
    assert_eq!(raw, capacity * px * px * 3);
    assert!(
        (rb.memory_bytes() as f64) <= 1.1 * raw as f64,
        "{} bytes for {raw} bytes of frames",
        rb.memory_bytes()
    );
    let mut srng = ChaCha8Rng::seed_from_u64(9);
    let picks = rb.sample(1, 128, &mut srng).expect("sample");
    let again = rb
        .sample(1, 128, &mut ChaCha8Rng::seed_from_u64(9))
        .expect("sample");
    assert_eq!(picks.len(), 128);
    let mut b = Batch::default();
    rb.fill_batch(&picks, &mut b);
    for i in 0..b.len {
        let s = b.states[2 * i] as u32;
        assert_eq!(
            b.next_states[2 * i] as u32,
            s + 1,
            "s′ is the next observation"
        );
        assert_eq!(
            b.frames[i * 3 * px * px],
            (s % 256) as f32 / 255.0,
            "frame matches its state"
        );
        assert_eq!(
            b.next_frames[i * 3 * px * px],
            ((s + 1) % 256) as f32 / 255.0
        );
    }
    assert_eq!(picks, again, "sampling is a function of the seed");
}

#[test]
fn mixed_mode_trains_and_its_checkpoint_acts_on_images() {
    let dir = tempfile::tempdir().expect("tmp");
    let run_dir = dir.path().join("mixed");
    let mut config = tiny_config();
    config.learning_starts = 50;
    config.eval_every = 150;
    config.net.cnn_strides = vec![2, 1, 2, 1, 1, 1, 1, 1];
    config.net.cnn_max_width = 16;
    config.net.norm = NormKind::Layer;
    config.pretrain_steps = 20;
    config.pretrain_after = 100;
    let summary = run(&config, ObsMode::Mixed, &run_dir, 300, false);
    assert!(summary.updates > 0);
    let rows = metrics::read(&run_dir.join(metrics::FILE_NAME)).expect("metrics");
    // After pre-training the encoder is fixed: Q losses, no auxiliary loss any more.
    assert!(
        rows.iter().all(|r| r.loss.is_finite() && r.aux_loss == 0.0),
        "{rows:?}"
    );
    let spec = Corridor::new(ObsMode::Mixed).spec.clone();
    let mut policy = CheckpointPolicy::load(&run_dir, &spec).expect("policy");
    assert_eq!(
        (policy.mode(), policy.image_size_px()),
        (ObsMode::Mixed, Some(PX))
    );
    let obs = Corridor::new(ObsMode::Mixed).reset(0);
    assert!(policy.act(&obs) < 3);
}

#[test]
fn hbl_train_and_plot_on_needle() {
    let dir = tempfile::tempdir().expect("tmp");
    let run_dir = dir.path().join("needle");
    let cfg = dir.path().join("cfg.json");
    std::fs::write(
        &cfg,
        r#"{"learning_starts": 100, "train_freq": 8, "eval_every": 200, "eval_episodes": 1}"#,
    )
    .expect("cfg");
    let hbl = env!("CARGO_BIN_EXE_hbl");
    let out = std::process::Command::new(hbl)
        .args([
            "-q",
            "train",
            "--env",
            "needle:two-gates",
            "--mode",
            "image",
            "--size",
            "32",
            "--steps",
            "200",
            "--workers",
            "2",
            "--seed",
            "3",
        ])
        .arg("--out")
        .arg(&run_dir)
        .arg("--config")
        .arg(&cfg)
        .output()
        .expect("run hbl");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("to 200 env steps"), "{stdout}");
    for f in [
        "config.json",
        "run.json",
        "metrics.csv",
        "curves.png",
        "checkpoint/q0.bpk",
        "checkpoint/replay.bin",
        "checkpoint/driver.json",
    ] {
        assert!(run_dir.join(f).exists(), "{f} missing");
    }
    let saved = DdqnConfig::from_file(&run_dir.join("config.json")).expect("config.json");
    assert_eq!((saved.learning_starts, saved.eval_every), (100, 200));
    // Resume to 300 steps, then plot both the run and its metrics file.
    let out = std::process::Command::new(hbl)
        .args(["-q", "train", "--steps", "300", "--resume"])
        .arg(&run_dir)
        .output()
        .expect("resume");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        metrics::read(&run_dir.join(metrics::FILE_NAME))
            .expect("rows")
            .last()
            .map(|r| r.env_steps),
        Some(300)
    );
    let png = dir.path().join("curves.png");
    let out = std::process::Command::new(hbl)
        .arg("plot")
        .arg(&run_dir)
        .arg(run_dir.join("metrics.csv"))
        .arg("--out")
        .arg(&png)
        .output()
        .expect("plot");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Pillow reads the plot: an RGB PNG of the default 1200×900 px, not one colour.
    let read = crate::common::python_with(
        &[],
        "import sys; from PIL import Image; im = Image.open(sys.argv[1]); \
         print(im.format, im.mode, im.size, len(im.getcolors(1 << 24)) > 2)",
        &[&png.display().to_string()],
    );
    assert_eq!(read.trim(), "PNG RGB (1200, 900) True");
    // Refusals: an existing run without --resume, an unknown config field.
    let out = std::process::Command::new(hbl)
        .args([
            "train",
            "--env",
            "needle:two-gates",
            "--steps",
            "10",
            "--out",
        ])
        .arg(&run_dir)
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    std::fs::write(&cfg, r#"{"gama": 0.9}"#).expect("cfg");
    let out = std::process::Command::new(hbl)
        .args([
            "train",
            "--env",
            "needle:two-gates",
            "--steps",
            "10",
            "--out",
        ])
        .arg(dir.path().join("other"))
        .arg("--config")
        .arg(&cfg)
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("gama"));
}

/// `hbl train --cameras stereo` and `--cameras mono,depth` on surgery:reach at 32 px with a
/// tiny CNN: the run trains, run.json names the stack, the checkpoint's first convolution
/// reads 6 / 4 channels, and `hbl record --policy checkpoint:RUN` builds environments that
/// serve that stack. Needle Master refuses a stereo run, naming the flag and its camera.
#[test]
fn stereo_and_depth_surgery_runs_train_6_and_4_channel_networks() {
    let dir = tempfile::tempdir().expect("tmp");
    let cfg = dir.path().join("cfg.json");
    std::fs::write(
        &cfg,
        r#"{"learning_starts": 64, "train_freq": 8, "batch_size": 16, "eval_every": 200,
            "eval_episodes": 1, "replay_capacity": 2000, "pretrain_steps": 10,
            "pretrain_after": 100,
            "net": {"hidden": [16], "cnn_base_width": 4, "cnn_max_width": 8}}"#,
    )
    .expect("cfg");
    let hbl = env!("CARGO_BIN_EXE_hbl");
    let spec = hbl::sim::make_env("surgery:reach", ObsMode::State)
        .expect("env")
        .spec()
        .clone();
    for (cameras, channels, mode) in [
        ("stereo", 6usize, ObsMode::Image),
        ("mono,depth", 4, ObsMode::Mixed),
    ] {
        let run_dir = dir.path().join(cameras.replace(',', "-"));
        let out = std::process::Command::new(hbl)
            .args([
                "-q",
                "train",
                "--env",
                "surgery:reach",
                "--mode",
                mode.as_str(),
                "--cameras",
                cameras,
                "--size",
                "32",
                "--steps",
                "200",
                "--workers",
                "2",
                "--eval-workers",
                "1",
            ])
            .arg("--out")
            .arg(&run_dir)
            .arg("--config")
            .arg(&cfg)
            .output()
            .expect("run hbl");
        assert!(
            out.status.success(),
            "{cameras}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let run_json: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(run_dir.join("run.json")).expect("run.json"),
        )
        .expect("json");
        assert_eq!(run_json["image_input"], cameras, "{run_json}");
        let rows = metrics::read(&run_dir.join(metrics::FILE_NAME)).expect("metrics");
        assert!(rows.last().is_some_and(|r| r.updates > 0), "{rows:?}");

        let mut policy = CheckpointPolicy::load(&run_dir, &spec).expect("policy");
        assert_eq!(policy.net().first_conv_in_channels(), Some(channels));
        assert_eq!(
            policy.net().image_shape().map(|s| s.channels),
            Some(channels)
        );
        assert_eq!(policy.image_input().map(|i| i.as_str()), Some(cameras));
        // The policy acts on the live stack its run names.
        let options = hbl::sim::EnvOptions {
            mode,
            image_size_px: 32,
            image_input: cameras.parse().expect("input"),
            ..hbl::sim::EnvOptions::default()
        };
        let mut env = hbl::sim::make_env_with("surgery:reach", &options).expect("env");
        let obs = env.reset(1);
        assert_eq!(
            obs.image.as_ref().map(|f| f.channels as usize),
            Some(channels)
        );
        assert!(policy.act(&obs) < 27);

        // `hbl record --policy checkpoint:RUN` feeds the network its own stack.
        let data = dir
            .path()
            .join(format!("rec-{}", cameras.replace(',', "-")));
        let plan = hbl::record::RecordPlan {
            env: "surgery:reach".into(),
            size_px: 32,
            step_size_mm: 1.0,
            sim_latency_ms: 0,
            reset_latency_ms: 0,
            policy: format!("checkpoint:{}", run_dir.display()),
            episodes: 1,
            workers: 1,
            seed: 4,
            cameras: hbl::record::CameraChoice::default(),
            codec: hbl::store::video::VideoCodec::Ffv1,
            shard: Default::default(),
            append: false,
            out: data,
        };
        let summary = hbl::record::record(&plan, &AtomicBool::new(false), &|_, _| {})
            .expect("record with the checkpoint");
        assert_eq!(summary.episodes, 1);
    }

    // Needle Master has one RGB camera.
    let out = std::process::Command::new(hbl)
        .args([
            "train",
            "--env",
            "needle:two-gates",
            "--mode",
            "image",
            "--cameras",
            "stereo",
            "--steps",
            "10",
            "--out",
        ])
        .arg(dir.path().join("needle-stereo"))
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--cameras stereo") && stderr.contains("it has: rgb"),
        "{stderr}"
    );
    assert!(!dir.path().join("needle-stereo").exists());
    // A stack without an image mode, and an unknown stack, are refused naming the flag.
    for (mode, cameras) in [("state", "stereo"), ("image", "thermal")] {
        let out = std::process::Command::new(hbl)
            .args([
                "train",
                "--env",
                "surgery:reach",
                "--mode",
                mode,
                "--cameras",
                cameras,
                "--steps",
                "10",
                "--out",
            ])
            .arg(dir.path().join("refused"))
            .output()
            .expect("run");
        assert_eq!(out.status.code(), Some(2), "{mode} {cameras}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains("--cameras"),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// The root cause of the Q-value overshoot on other CPUs: with BatchNorm the corridor's
/// Q-values diverged on 5 of 8 seeds here (q_max 2.6–111 against an achievable return of 1).
/// The default learner must hold them near the return, and solve the task, on every seed.
#[test]
fn the_default_learner_holds_q_to_the_achievable_return_on_every_seed() {
    for seed in 0..4u64 {
        let dir = tempfile::tempdir().expect("tmp");
        let run_dir = dir.path().join("run");
        let plan = TrainPlan {
            config: tiny_config(),
            info: info(ObsMode::State, seed, 2),
            run_dir: run_dir.clone(),
            steps: 4000,
            resume: false,
        };
        hbl::rl::train(
            &plan,
            envs(2, ObsMode::State),
            envs(3, ObsMode::State),
            &AtomicBool::new(false),
            &mut |_| {},
        )
        .expect("train");
        let rows = metrics::read(&run_dir.join(metrics::FILE_NAME)).expect("metrics");
        let last = rows.last().expect("row");
        assert_eq!(last.eval_success_rate, 1.0, "seed {seed}: {rows:?}");
        for r in &rows {
            assert!(r.q_max < 1.7, "seed {seed}: Q overshoots the return: {r:?}");
        }
        assert!(
            last.q_max < 1.25,
            "seed {seed}: Q overshoots the return: {last:?}"
        );
    }
}

/// The learning outcome of the default config, pinned: `hbl train --mode state` with no
/// `--config` solves `needle:two-gates` (every greedy evaluation episode passes both gates) in
/// a short fixed-seed run, and its `best/` network is the solving one. On main before the
/// defaults changed (BatchNorm, van Hasselt, one-step TD, OU σ 0.5) no seed of 10 got there in
/// 200,000 steps; now the first 90% evaluation comes at 25,000–70,000 steps
/// (docs/experiments.md §2), so 100,000 leaves a margin for other CPUs' rounding.
#[test]
fn the_default_state_learner_solves_needle_two_gates() {
    let dir = tempfile::tempdir().expect("tmp");
    let run_dir = dir.path().join("needle-state");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_hbl"))
        .args([
            "-q",
            "train",
            "--env",
            "needle:two-gates",
            "--mode",
            "state",
            "--steps",
            "100000",
            "--seed",
            "2",
        ])
        .arg("--out")
        .arg(&run_dir)
        .output()
        .expect("run hbl");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows = metrics::read(&run_dir.join(metrics::FILE_NAME)).expect("metrics");
    let best = rows.iter().map(|r| r.eval_success_rate).fold(0.0, f64::max);
    assert!(best >= 0.9, "no evaluation reached 90%: {rows:?}");
    let best_row: metrics::MetricsRow = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("best/metrics_row.json")).expect("best row"),
    )
    .expect("best row json");
    assert!(best_row.eval_success_rate >= 0.9, "{best_row:?}");
}

/// Pixels that learn, pinned on a task small enough for CI: an image network (16 px, no state
/// input) on the default path — encoder pre-trained on the state loss, then fixed, Q learned
/// on its cached features — learns the corridor from its frames alone (the agent is a bright
/// column), and its best evaluation is a greedy policy that solves it from every start.
#[test]
fn an_image_network_learns_the_corridor_from_frames() {
    let dir = tempfile::tempdir().expect("tmp");
    let run_dir = dir.path().join("image");
    let mut config = tiny_config();
    config.net.cnn_strides = vec![2, 1, 2, 1, 1, 1, 1, 1];
    config.net.cnn_max_width = 16;
    // The image learners' greedy policy (`DdqnConfig::image_defaults_for`).
    config.greedy_net = hbl::rl::GreedyNet::TargetMean;
    let summary = run(&config, ObsMode::Image, &run_dir, 2000, false);
    let rows = metrics::read(&run_dir.join(metrics::FILE_NAME)).expect("metrics");
    assert!(summary.first_success_90.is_some(), "{rows:?}");
    // The default path: no Q update before the encoder is pre-trained at step 400 (training
    // calls every 2 steps from 400 to 500: 51, not the 151 from `learning_starts` 200, 2
    // networks each), then a fixed encoder.
    assert_eq!(rows[0].env_steps, 500);
    assert!(
        rows[0].updates <= 102,
        "Q updates before pre-training: {rows:?}"
    );
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let mut best = CheckpointPolicy::load_best(&run_dir, &spec).expect("best");
    assert_solves_every_start(&mut best, ObsMode::Image, "the best image network");
    let last = CheckpointPolicy::load(&run_dir, &spec).expect("last");
    assert_eq!(
        best.net().encoder_values(),
        last.net().encoder_values(),
        "the encoder is fixed"
    );
}

/// `--encoder checkpoint:RUN`: a run that starts from another run's pre-trained encoder
/// never pre-trains, Q-learns from `learning_starts`, keeps that encoder bit for bit and
/// learns the corridor. A state run, a run with another encoder layout and a run whose encoder
/// was never pre-trained are refused, naming the run, before any run directory is made.
#[test]
fn a_run_starts_from_another_runs_pretrained_encoder() {
    let dir = tempfile::tempdir().expect("tmp");
    let config = pretraining_config(300, 400);
    let source = dir.path().join("source");
    run(&config, ObsMode::Image, &source, 600, false);
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let encoder = CheckpointPolicy::load(&source, &spec)
        .expect("source")
        .net()
        .encoder_values();
    let start = |config: &DdqnConfig, from: &Path, out: &Path, steps: u64| {
        let mut info = info(ObsMode::Image, 8, 2);
        info.encoder = Some(from.to_path_buf());
        let plan = TrainPlan {
            config: config.clone(),
            info,
            run_dir: out.to_path_buf(),
            steps,
            resume: false,
        };
        hbl::rl::train(
            &plan,
            envs(2, ObsMode::Image),
            envs(3, ObsMode::Image),
            &AtomicBool::new(false),
            &mut |_| {},
        )
    };
    let reuse = dir.path().join("reuse");
    let summary = start(&config, &source, &reuse, 2000).expect("train on the encoder");
    let rows = metrics::read(&reuse.join(metrics::FILE_NAME)).expect("metrics");
    assert!(summary.first_success_90.is_some(), "{rows:?}");
    // Training calls every 2 steps from `learning_starts` 200 to 500 (151, 2 networks
    // each), where a run that pre-trains at 400 makes at most 102 updates by then.
    assert!(rows[0].updates > 102, "Q updates from the start: {rows:?}");
    let last = CheckpointPolicy::load(&reuse, &spec).expect("last");
    assert_eq!(
        last.net().encoder_values(),
        encoder,
        "the source's encoder, fixed"
    );
    // `Ddqn::use_encoder` itself refuses a learner with a pre-trained encoder already and one
    // without a frozen encoder; with `finetune_encoder` it installs the encoder unfixed.
    let hw = Some((PX as usize, PX as usize));
    let mut learner = Ddqn::new(&config, &spec, NetKind::Image, hw, 3).expect("learner");
    let source_net = CheckpointPolicy::load(&source, &spec).expect("source");
    learner
        .use_encoder(source_net.net())
        .expect("use the encoder");
    assert!(learner.encoder_fixed() && !learner.needs_pretraining());
    let err = learner
        .use_encoder(source_net.net())
        .unwrap_err()
        .to_string();
    assert!(err.contains("the encoder is pre-trained already"), "{err}");
    let mut finetuned = config.clone();
    finetuned.finetune_encoder = true;
    let mut learner = Ddqn::new(&finetuned, &spec, NetKind::Image, hw, 3).expect("learner");
    learner
        .use_encoder(source_net.net())
        .expect("use the encoder");
    assert!(learner.encoder_pretrained() && !learner.encoder_fixed());
    assert_eq!(
        learner.online(0).encoder_values(),
        source_net.net().encoder_values()
    );
    let state_spec = Corridor::new(ObsMode::State).spec.clone();
    let mut state = Ddqn::new(&tiny_config(), &state_spec, NetKind::State, None, 3).expect("state");
    let err = state.use_encoder(source_net.net()).unwrap_err().to_string();
    assert!(
        err.contains("needs an image or mixed network with a frozen encoder"),
        "{err}"
    );

    let refused = |config: &DdqnConfig, from: &Path, what: &str| {
        let out = dir.path().join("refused");
        let err = match start(config, from, &out, 100) {
            Ok(_) => panic!("{} accepted as an encoder", from.display()),
            Err(e) => e.to_string(),
        };
        assert!(
            err.contains(&from.display().to_string()) && err.contains(what),
            "{err}"
        );
        assert!(!out.exists(), "a refused run leaves no directory");
    };
    let state = dir.path().join("state");
    run(&tiny_config(), ObsMode::State, &state, 300, false);
    refused(&config, &state, "is a state run: it has no image encoder");
    let mut narrow = config.clone();
    narrow.net.cnn_max_width = 8;
    refused(&narrow, &source, "cnn_max_width 16");
    let early = dir.path().join("early");
    run(&config, ObsMode::Image, &early, 300, false);
    refused(&config, &early, "never pre-trained");
}

/// Asserts that `policy` finishes the corridor successfully from each of the three starts.
fn assert_solves_every_start(policy: &mut CheckpointPolicy, mode: ObsMode, what: &str) {
    for start in 0..3u64 {
        let mut env = Corridor::new(mode);
        let mut obs = env.reset(start);
        let solved = loop {
            let step = env.step(policy.act(&obs)).expect("step");
            if step.done() {
                break step.info.success;
            }
            obs = step.observation;
        };
        assert!(solved, "start {start}: {what} does not solve it");
    }
}

/// The mixed-mode control: a mixed network whose frames carry nothing (every pixel black) has
/// the state in its input, so it must learn the corridor as the state network does — if it
/// did not, the image branch or the auxiliary loss would be drowning the state.
#[test]
fn a_mixed_network_with_blank_frames_learns_like_the_state_network() {
    let dir = tempfile::tempdir().expect("tmp");
    let run_dir = dir.path().join("mixed-blank");
    let mut config = tiny_config();
    config.net.cnn_strides = vec![2, 1, 2, 1, 1, 1, 1, 1];
    config.net.cnn_max_width = 16;
    let blank = |n: usize| {
        (0..n)
            .map(|_| Box::new(Corridor::blank(ObsMode::Mixed)) as Box<dyn Env>)
            .collect::<Vec<_>>()
    };
    let plan = TrainPlan {
        config,
        info: info(ObsMode::Mixed, 7, 2),
        run_dir: run_dir.clone(),
        steps: 2000,
        resume: false,
    };
    let summary = hbl::rl::train(
        &plan,
        blank(2),
        blank(3),
        &AtomicBool::new(false),
        &mut |_| {},
    )
    .expect("train");
    let rows = metrics::read(&run_dir.join(metrics::FILE_NAME)).expect("metrics");
    assert!(summary.first_success_90.is_some(), "{rows:?}");
    let last = rows.last().expect("row");
    assert_eq!(last.eval_success_rate, 1.0, "{rows:?}");
    assert!(last.q_max < 1.25, "{last:?}");
}

/// `net.freeze_encoder`: the image encoder learns from the auxiliary state loss alone. Two
/// learners on the same frames and states but different rewards take the same encoder steps
/// (the Q-loss, which the rewards change, does not reach it) and different Q-head steps.
#[test]
fn a_frozen_encoder_learns_from_the_state_loss_alone() {
    let mut config = tiny_config();
    config.net.cnn_strides = vec![2, 1, 2, 1, 1, 1, 1, 1];
    config.net.cnn_max_width = 16;
    config.net.freeze_encoder = true;
    config.batch_size = 8;
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let hw = Some((PX as usize, PX as usize));
    let learner = |reward_scale: f64| {
        let mut d = Ddqn::new(&config, &spec, NetKind::Image, hw, 5).expect("learner");
        let mut env = Corridor::new(ObsMode::Image);
        for e in 0..6u64 {
            let mut obs = env.reset(e);
            loop {
                let mut step = env.step((e % 3) as u32).expect("step");
                step.reward *= reward_scale;
                d.add_step(0, e, &obs, &step, false).expect("add");
                if step.done() {
                    break;
                }
                obs = step.observation;
            }
        }
        for _ in 0..3 {
            d.update().expect("update");
        }
        d
    };
    let (a, b) = (learner(1.0), learner(-3.0));
    let fresh = Ddqn::new(&config, &spec, NetKind::Image, hw, 5).expect("learner");
    for net in 0..2 {
        let encoder = a.online(net).encoder_values();
        assert!(!encoder.is_empty());
        assert_ne!(
            encoder,
            fresh.online(net).encoder_values(),
            "the encoder learned"
        );
        assert_eq!(
            encoder,
            b.online(net).encoder_values(),
            "rewards reached the encoder"
        );
        assert_ne!(
            module_values(a.online(net)),
            module_values(b.online(net)),
            "the Q path learned from the rewards"
        );
    }
}

/// `greedy_net: target_mean` (image and mixed networks' default): the greedy policy acts on
/// the mean Q-values of both Polyak-averaged target networks — in evaluation, in `best/`
/// (which keeps both) and in the checkpoint policy (which loads `target0.bpk` and
/// `target1.bpk`); `target` (state networks' default) reads target network 0 alone.
#[test]
fn the_mean_of_the_target_networks_is_the_greedy_policy() {
    use hbl::rl::GreedyNet;
    assert_eq!(DdqnConfig::default().greedy_net, GreedyNet::Target);
    for env in ["needle:two-gates", "surgery:reach"] {
        assert_eq!(
            DdqnConfig::image_defaults_for(env).greedy_net,
            GreedyNet::TargetMean,
            "{env}"
        );
    }
    let dir = tempfile::tempdir().expect("tmp");
    let spec = Corridor::new(ObsMode::State).spec.clone();
    let mut config = tiny_config();
    config.greedy_net = GreedyNet::TargetMean;
    let mean_dir = dir.path().join("mean");
    let summary = run(&config, ObsMode::State, &mean_dir, 4000, false);
    assert!(summary.first_success_90.is_some());
    for mut policy in [
        CheckpointPolicy::load(&mean_dir, &spec).expect("policy"),
        CheckpointPolicy::load_best(&mean_dir, &spec).expect("best"),
    ] {
        assert_solves_every_start(&mut policy, ObsMode::State, "the targets' mean");
    }
    assert!(mean_dir.join("best/q0.bpk").is_file() && mean_dir.join("best/q1.bpk").is_file());
    // The checkpoint policy's actions are the argmax of the two targets' mean Q-values, and
    // the learner acts so too.
    let mut learner = Ddqn::load(
        &mean_dir.join("checkpoint"),
        &config,
        &spec,
        NetKind::State,
        None,
    )
    .expect("load");
    let mut policy = CheckpointPolicy::load(&mean_dir, &spec).expect("policy");
    let mut env = Corridor::new(ObsMode::State);
    let mut observations = vec![env.reset(0)];
    for a in [2, 2, 0, 1, 2, 2] {
        observations.push(env.step(a).expect("step").observation);
    }
    let refs: Vec<&Observation> = observations.iter().collect();
    let actions = policy.act_greedy(&refs).expect("act");
    let inputs: Vec<_> = observations
        .iter()
        .map(|o| {
            learner
                .observation_input(std::slice::from_ref(o))
                .expect("input")
        })
        .collect();
    let mut mean = Vec::new();
    let mut mean_values = Vec::new();
    let mut disagree = 0;
    for input in inputs {
        let q = |net: &hbl::rl::QNet| -> Vec<f32> {
            let q = net.forward(input.clone()).expect("forward").0;
            q.into_data().try_into_vec::<f32>().expect("q")
        };
        let (q0, q1) = (q(learner.target(0)), q(learner.target(1)));
        let m: Vec<f32> = q0.iter().zip(&q1).map(|(a, b)| (a + b) / 2.0).collect();
        let argmax = |v: &[f32]| {
            (0..v.len())
                .max_by(|&i, &j| v[i].total_cmp(&v[j]))
                .expect("actions") as u32
        };
        disagree += usize::from(argmax(&q0) != argmax(&q1));
        mean.push(argmax(&m));
        mean_values.extend(m);
    }
    // The learner's Q-values are the mean itself, not one network's (whether or not the two
    // networks' greedy actions differ on these cells).
    let values = learner.q_values(&observations).expect("q");
    assert_eq!(values.len(), mean_values.len());
    for (v, m) in values.iter().zip(&mean_values) {
        assert!(
            (v - m).abs() <= 1e-6 * m.abs().max(1.0),
            "{values:?} against {mean_values:?}"
        );
    }
    assert_eq!(
        actions, mean,
        "the policy argmaxes the mean (targets disagree on {disagree})"
    );
    assert_eq!(learner.act(&observations).expect("act"), mean);

    // `target`: target network 0 alone, not online network 0.
    config.greedy_net = GreedyNet::Target;
    let one_dir = dir.path().join("target");
    run(&config, ObsMode::State, &one_dir, 4000, false);
    for mut policy in [
        CheckpointPolicy::load(&one_dir, &spec).expect("policy"),
        CheckpointPolicy::load_best(&one_dir, &spec).expect("best"),
    ] {
        assert_solves_every_start(&mut policy, ObsMode::State, "the target network");
    }
    assert!(!one_dir.join("best/q1.bpk").exists());
    let ckpt = one_dir.join("checkpoint");
    let (q0, t0) = (
        std::fs::read(ckpt.join("q0.bpk")).expect("q0"),
        std::fs::read(ckpt.join("target0.bpk")).expect("target0"),
    );
    assert_ne!(q0, t0);
}

/// With a fixed, pre-trained encoder the two targets' mean is computed from one pass of the
/// encoder (`mean_q` with a shared encoder): the same Q-values as two whole passes.
#[test]
fn the_targets_mean_reads_a_fixed_encoder_once_with_the_same_values() {
    let mut config = pretraining_config(50, 1);
    config.net.norm = NormKind::Layer;
    let mut d = filled_image_learner(&config);
    d.pretrain(&AtomicBool::new(false))
        .expect("pretrain")
        .expect("not stopped");
    for _ in 0..5 {
        d.update().expect("update");
    }
    assert!(d.encoder_fixed());
    let mut env = Corridor::new(ObsMode::Image);
    let observations = vec![env.reset(0), env.reset(1), env.reset(2)];
    let input = d.observation_input(&observations).expect("input");
    let nets = d.acting_nets();
    assert_eq!(nets.len(), 2);
    let values = |shared: bool| -> Vec<f32> {
        hbl::rl::ddqn::mean_q(&nets, input.clone(), shared)
            .expect("q")
            .into_data()
            .try_into_vec::<f32>()
            .expect("values")
    };
    let (once, twice) = (values(true), values(false));
    let e = hbl::rl::ddqn::mean_q(&[], input.clone(), false).expect_err("no networks");
    assert!(e.to_string().contains("no acting network"), "{e}");
    assert_eq!(once.len(), 9);
    for (a, b) in once.iter().zip(&twice) {
        assert!(
            (a - b).abs() <= 1e-5 * b.abs().max(1.0),
            "{once:?} against {twice:?}"
        );
    }
}

/// `f` run in a rayon pool of `threads` threads.
fn in_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool")
        .install(f)
}

/// A config whose image learner pre-trains its encoder on the auxiliary loss alone once
/// `after` environment steps are in the ring, then fixes it.
fn pretraining_config(steps: u64, after: u64) -> DdqnConfig {
    let mut config = tiny_config();
    config.net.cnn_strides = vec![2, 1, 2, 1, 1, 1, 1, 1];
    config.net.cnn_max_width = 16;
    config.net.freeze_encoder = true;
    config.pretrain_steps = steps;
    config.pretrain_after = after;
    // The image learners' greedy policy (`DdqnConfig::image_defaults_for`).
    config.greedy_net = hbl::rl::GreedyNet::TargetMean;
    config
}

/// Pre-training (`pretrain_steps`): the auxiliary head of the pre-trained encoder predicts the
/// agent's position in episodes it did not train on (the corridor's frames show only the
/// cell, so these are cells it saw, reached otherwise); the encoder is then the same in all
/// four networks and stays so through Q updates, which change the rest; and the whole is
/// identical on one thread and two.
#[test]
fn a_pretrained_encoder_predicts_the_state_of_new_episodes_and_stays_fixed() {
    // One minibatch at a time first (the halves, the default, are compared with it below).
    let mut config = pretraining_config(300, 1);
    config.pretrain_halves = false;
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let hw = Some((PX as usize, PX as usize));
    let learn_with = |config: &DdqnConfig| {
        let mut d = Ddqn::new(config, &spec, NetKind::Image, hw, 5).expect("learner");
        // Trained on starts 0 and 1 only: the episode below starts at cell 2.
        let mut env = Corridor::new(ObsMode::Image);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for e in 0..40u64 {
            let mut obs = env.reset(e % 2);
            loop {
                let step = env.step(rng.random_range(0..3)).expect("step");
                d.add_step(0, e, &obs, &step, false).expect("add");
                if step.done() {
                    break;
                }
                obs = step.observation;
            }
        }
        assert!(d.needs_pretraining() && !d.encoder_fixed());
        let stats = d
            .pretrain(&AtomicBool::new(false))
            .expect("pretrain")
            .expect("not stopped");
        assert!(d.encoder_fixed() && !d.needs_pretraining());
        (d, stats)
    };
    let learn = || learn_with(&config);
    let (mut d, stats) = learn();
    assert_eq!(stats.steps, 300);
    assert!(
        stats.aux_loss_last < stats.aux_loss_first,
        "pre-training lowers the auxiliary loss: {stats:?}"
    );
    // A new episode: every cell reached from start 2, position error of the prediction.
    let mut env = Corridor::new(ObsMode::Image);
    let mut held_out = vec![env.reset(2)];
    for a in [2, 2, 0, 2, 2, 2] {
        held_out.push(env.step(a).expect("step").observation);
    }
    let input = d.observation_input(&held_out).expect("input");
    let (_, aux) = d.target(0).forward(input).expect("forward");
    let pred: Vec<f32> = aux
        .expect("aux head")
        .into_data()
        .try_into_vec()
        .expect("f32");
    let pos_l2 = held_out
        .iter()
        .enumerate()
        .map(|(i, o)| (pred[i * 2] - o.state[0]).powi(2))
        .sum::<f32>()
        / held_out.len() as f32;
    // Cells are 1/6 = 0.167 apart: an L2 below 0.005 (RMS 0.07) names the cell.
    assert!(pos_l2 < 0.005, "position L2 on a new episode {pos_l2}");
    let encoder = d.online(0).encoder_values();
    for net in 0..2 {
        assert_eq!(d.online(net).encoder_values(), encoder, "online {net}");
        assert_eq!(d.target(net).encoder_values(), encoder, "target {net}");
    }
    let before = module_values(d.online(0));
    for _ in 0..20 {
        let s = d.update().expect("update");
        assert!(s.loss.is_finite() && s.aux_loss == 0.0, "{s:?}");
    }
    for net in 0..2 {
        assert_eq!(
            d.online(net).encoder_values(),
            encoder,
            "online {net} after Q updates"
        );
        assert_eq!(
            d.target(net).encoder_values(),
            encoder,
            "target {net} after Q updates"
        );
    }
    assert_ne!(module_values(d.online(0)), before, "the Q layers learned");
    let in_pool = |threads: usize| {
        in_threads(threads, || {
            let (mut d, stats) = learn();
            d.update().expect("update");
            (module_values(d.target(0)), stats.aux_loss_last)
        })
    };
    assert!(
        in_pool(1) == in_pool(2),
        "1 and 2 threads must agree bit for bit"
    );
    // Each minibatch as two halves at once (`pretrain_halves`): as good a pre-training, the
    // same for 1 and 2 threads, and not the sequential one's rounding.
    let mut halves = config.clone();
    halves.pretrain_halves = true;
    let halves_in_pool = |threads: usize| {
        in_threads(threads, || {
            let (d, stats) = learn_with(&halves);
            (d.online(0).encoder_values(), stats)
        })
    };
    let (one, stats_one) = halves_in_pool(1);
    let (two, stats_two) = halves_in_pool(2);
    assert!(one == two && stats_one.aux_loss_last == stats_two.aux_loss_last);
    assert!(
        stats_one.aux_loss_last < stats_one.aux_loss_first * 0.5,
        "{stats_one:?}"
    );
    assert!(
        (stats_one.aux_loss_last - stats.aux_loss_last).abs() < stats.aux_loss_last,
        "halves {stats_one:?} against one batch {stats:?}"
    );
    assert_ne!(one, encoder, "another rounding than one batch's");
}

/// `pretrain_holdout`: the newest share of the ring is measured, not trained on. The last
/// episodes start at cell 2 (the earlier ones at 0 and 1), so what is held out is frames of
/// new episodes; their position error stays below the cell spacing, and with no hold-out
/// nothing is measured. A shallow trunk (`net.cnn_strides` of two convolutions instead of
/// eight) pre-trains as well.
#[test]
fn pretraining_measures_its_error_on_the_held_out_newest_observations() {
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let hw = Some((PX as usize, PX as usize));
    let deep = pretraining_config(1, 1).net.cnn_strides;
    let pretrain_with = |holdout: f64, strides: &[usize]| {
        let mut config = pretraining_config(300, 1);
        config.pretrain_holdout = holdout;
        config.net.cnn_strides = strides.to_vec();
        let mut d = Ddqn::new(&config, &spec, NetKind::Image, hw, 5).expect("learner");
        let mut env = Corridor::new(ObsMode::Image);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for e in 0..50u64 {
            let mut obs = env.reset(if e < 40 { e % 2 } else { 2 });
            loop {
                let step = env.step(rng.random_range(0..3)).expect("step");
                d.add_step(0, e, &obs, &step, false).expect("add");
                if step.done() {
                    break;
                }
                obs = step.observation;
            }
        }
        d.pretrain(&AtomicBool::new(false))
            .expect("pretrain")
            .expect("not stopped")
    };
    let pretrain = |holdout: f64| pretrain_with(holdout, &deep);
    let stats = pretrain(0.0);
    assert!(
        stats.holdout_observations == 0 && stats.holdout_rms.is_empty(),
        "{stats:?}"
    );
    let stats = pretrain(0.2);
    let held = stats.observations + stats.holdout_observations;
    assert_eq!(
        stats.holdout_observations,
        (held as f64 * 0.2).floor() as usize
    );
    assert_eq!(stats.holdout_rms.len(), spec.state_dim as usize);
    // Cells are 1/6 = 0.167 apart: an RMS error below 0.07 names the cell.
    assert!(stats.holdout_rms[0] < 0.07, "{stats:?}");
    let shallow = pretrain_with(0.2, &[2, 2]);
    assert!(
        shallow.holdout_rms[0] < 0.07,
        "two convolutions: {shallow:?}"
    );
}

/// The other image path: no pre-training, the encoder learning along with Q
/// (`{"pretrain_steps": 0, "net": {"freeze_encoder": false}}`), also learns the corridor.
#[test]
fn an_image_network_without_pretraining_learns_the_corridor_from_frames() {
    let dir = tempfile::tempdir().expect("tmp");
    let run_dir = dir.path().join("joint");
    let mut config = pretraining_config(0, 400);
    config.net.freeze_encoder = false;
    let summary = run(&config, ObsMode::Image, &run_dir, 2000, false);
    let rows = metrics::read(&run_dir.join(metrics::FILE_NAME)).expect("metrics");
    assert!(summary.first_success_90.is_some(), "{rows:?}");
    // Training calls every 2 steps from `learning_starts` 200 to 500: 151, 2 networks each.
    assert!(rows[0].updates > 102, "{rows:?}");
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let mut best = CheckpointPolicy::load_best(&run_dir, &spec).expect("best");
    assert_solves_every_start(
        &mut best,
        ObsMode::Image,
        "the best jointly trained network",
    );
}

/// `cql_weight` acts on playback (offline) transitions only: a learner fed only its own
/// environments' steps learns exactly as without the term, one fed the same steps as playback
/// does not — and a saved replay ring keeps which were which.
#[test]
fn the_conservative_term_touches_only_offline_transitions() {
    let mut plain = tiny_config();
    plain.batch_size = 8;
    plain.cql_weight = 0.0;
    let mut cql = plain.clone();
    cql.cql_weight = 1.0;
    let spec = Corridor::new(ObsMode::State).spec.clone();
    let learner = |config: &DdqnConfig, offline: bool| {
        let mut d = Ddqn::new(config, &spec, NetKind::State, None, 5).expect("learner");
        add_random_steps(&mut d, &mut Corridor::new(ObsMode::State), 10, 3, offline);
        for _ in 0..5 {
            d.update().expect("update");
        }
        d
    };
    let values = |d: &Ddqn| module_values(d.online(0));
    assert_eq!(
        values(&learner(&plain, false)),
        values(&learner(&cql, false))
    );
    assert_eq!(
        values(&learner(&plain, true)),
        values(&learner(&plain, false))
    );
    assert_ne!(values(&learner(&cql, true)), values(&learner(&plain, true)));
    let d = learner(&cql, true);
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("replay.bin");
    d.replay().save(&path).expect("save");
    let back = ReplayBuffer::load(&path).expect("load");
    assert!(back.same_contents(d.replay()));
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut back = back;
    let ts = back.sample(0, 16, &mut rng).expect("transitions");
    assert!(ts.iter().all(|t| t.offline && t.action < 3), "{ts:?}");
}

/// With `--mix batch` playback lives in a ring of its own, and pre-training draws from it too:
/// a learner whose every observation is offline pre-trains and fixes its encoder.
#[test]
fn pretraining_draws_from_the_offline_ring_of_batch_mixing() {
    let config = pretraining_config(50, 1);
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let hw = Some((PX as usize, PX as usize));
    let mut d = Ddqn::new(&config, &spec, NetKind::Image, hw, 5).expect("learner");
    d.enable_offline_buffer(0.5).expect("offline ring");
    add_random_steps(&mut d, &mut Corridor::new(ObsMode::Image), 10, 3, true);
    assert_eq!(d.replay().observations(), 0);
    let held = d.offline_replay().expect("offline ring").observations();
    let stats = d
        .pretrain(&AtomicBool::new(false))
        .expect("pre-training from the offline ring")
        .expect("not stopped");
    // The default holds the newest 5% out, so both counts come from the offline ring.
    assert!(stats.holdout_observations > 0, "{stats:?}");
    assert_eq!(stats.observations + stats.holdout_observations, held);
    assert!(d.encoder_fixed());
    let s = d.update().expect("update");
    assert!(s.updates == 2 && s.loss.is_finite(), "{s:?}");
}

/// `finetune_encoder`: a pre-trained encoder is not fixed but learns on with Q — the learner
/// neither pre-trains again nor caches features, its updates change the encoder and report an
/// auxiliary loss, and a checkpoint keeps it so. And the Q loss itself reaches the encoder:
/// from the same weights and minibatches, fine-tuned updates move the encoder otherwise than
/// updates whose Q path reads it detached (which train it on the auxiliary loss alone).
#[test]
fn a_finetuned_encoder_learns_on_with_q_and_a_checkpoint_keeps_it_so() {
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let hw = Some((PX as usize, PX as usize));
    let mut config = pretraining_config(50, 1);
    config.finetune_encoder = true;
    let mut d = Ddqn::new(&config, &spec, NetKind::Image, hw, 5).expect("learner");
    add_random_steps(&mut d, &mut Corridor::new(ObsMode::Image), 10, 3, false);
    d.pretrain(&AtomicBool::new(false))
        .expect("pre-training")
        .expect("not stopped");
    assert!(d.encoder_pretrained() && !d.encoder_fixed() && !d.needs_pretraining());
    let pretrained = d.online(0).encoder_values();
    for net in 0..2 {
        assert_eq!(d.online(net).encoder_values(), pretrained, "online {net}");
        assert_eq!(d.target(net).encoder_values(), pretrained, "target {net}");
    }
    for _ in 0..5 {
        let s = d.update().expect("update");
        assert!(s.loss.is_finite() && s.aux_loss > 0.0, "{s:?}");
    }
    assert_ne!(
        d.online(0).encoder_values(),
        pretrained,
        "the encoder learns on"
    );
    let dir = tempfile::tempdir().expect("tmp");
    d.save(dir.path()).expect("save");
    let shape = hbl::rl::nets::ImageShape {
        channels: 3,
        height_px: PX as usize,
        width_px: PX as usize,
    };
    let back = Ddqn::load(dir.path(), &config, &spec, NetKind::Image, Some(shape)).expect("load");
    assert!(back.encoder_pretrained() && !back.encoder_fixed() && !back.needs_pretraining());
    assert_eq!(
        back.online(0).encoder_values(),
        d.online(0).encoder_values()
    );

    let encoder_after_updates = |finetune: bool| {
        let mut config = pretraining_config(0, 1);
        config.finetune_encoder = finetune;
        let mut d = Ddqn::new(&config, &spec, NetKind::Image, hw, 5).expect("learner");
        add_random_steps(&mut d, &mut Corridor::new(ObsMode::Image), 10, 3, false);
        for _ in 0..5 {
            d.update().expect("update");
        }
        d.online(0).encoder_values()
    };
    let untouched = Ddqn::new(&pretraining_config(0, 1), &spec, NetKind::Image, hw, 5)
        .expect("learner")
        .online(0)
        .encoder_values();
    let (aux_only, with_q) = (encoder_after_updates(false), encoder_after_updates(true));
    assert_ne!(
        aux_only, untouched,
        "the auxiliary loss trains a frozen encoder"
    );
    assert_ne!(with_q, aux_only, "the Q loss trains a fine-tuned one too");
    let refused = DdqnConfig::from_json_str(
        r#"{"finetune_encoder": true, "pretrain_steps": 0, "net": {"freeze_encoder": false}}"#,
    )
    .expect_err("fine-tuning without the pre-trained layout");
    assert!(
        refused
            .to_string()
            .contains("finetune_encoder needs net.freeze_encoder"),
        "{refused}"
    );
}

/// `--teacher`: the distillation term pulls the online Q-values to a state-mode teacher's on
/// the states of the ring's transitions (here a teacher with random weights, whose Q-values no
/// TD target would give), and a teacher that reads images is refused.
#[test]
fn distillation_pulls_the_q_values_to_the_teachers() {
    let spec = Corridor::new(ObsMode::State).spec.clone();
    // A teacher is one network (`load_teacher` takes a run's first acting network): its
    // Q-values are that network's.
    let mut teacher_config = tiny_config();
    teacher_config.greedy_net = hbl::rl::GreedyNet::Target;
    let mut teacher = Ddqn::new(&teacher_config, &spec, NetKind::State, None, 9).expect("teacher");
    let cells: Vec<Observation> = (0..3)
        .map(|s| Corridor::new(ObsMode::State).reset(s))
        .collect();
    let wanted = teacher.q_values(&cells).expect("teacher q");
    let distance_after = |weight: f64| {
        let mut config = tiny_config();
        config.teacher_weight = weight;
        config.cql_weight = 0.0;
        let mut d = Ddqn::new(&config, &spec, NetKind::State, None, 5).expect("learner");
        d.set_teacher(teacher.acting_net().clone())
            .expect("teacher");
        add_random_steps(&mut d, &mut Corridor::new(ObsMode::State), 20, 3, false);
        for _ in 0..1000 {
            d.update().expect("update");
        }
        let q = d.q_values(&cells).expect("q");
        q.iter()
            .zip(&wanted)
            .map(|(a, b)| (a - b).abs())
            .sum::<f32>()
            / q.len() as f32
    };
    let (without, with) = (distance_after(0.0), distance_after(10.0));
    assert!(
        with < 0.2 * without,
        "mean |Q − Q_teacher| {with} with the term, {without} without"
    );
    let image_spec = Corridor::new(ObsMode::Image).spec.clone();
    let hw = Some((PX as usize, PX as usize));
    let image_net = Ddqn::new(&tiny_config(), &image_spec, NetKind::Image, hw, 1).expect("image");
    let mut d = Ddqn::new(&tiny_config(), &spec, NetKind::State, None, 5).expect("learner");
    let e = d
        .set_teacher(image_net.acting_net().clone())
        .expect_err("an image teacher");
    assert!(e.to_string().contains("must be a state-mode one"), "{e}");
}

/// DrQ's random shifts (`augment_shift_px`): encoder pre-training and end-to-end Q updates
/// read the frames moved (the networks come out other than with the same seed unshifted), and
/// a seed fixes the shifts bit for bit on one thread and two.
#[test]
fn random_shifts_reach_pretraining_and_joint_updates_and_a_seed_fixes_them() {
    let pretrained = |shift_px: usize| {
        let mut config = pretraining_config(40, 1);
        config.augment_shift_px = shift_px;
        let mut d = filled_image_learner(&config);
        let stats = d
            .pretrain(&AtomicBool::new(false))
            .expect("pretrain")
            .expect("not stopped");
        assert!(stats.aux_loss_last.is_finite(), "{stats:?}");
        (d.online(0).encoder_values(), stats.aux_loss_last)
    };
    assert_shifts_seeded_and_applied("pre-training", pretrained);
    let joint = |shift_px: usize| {
        let mut config = pretraining_config(0, 1);
        config.net.freeze_encoder = false;
        config.batch_size = 8;
        config.augment_shift_px = shift_px;
        let mut d = filled_image_learner(&config);
        for _ in 0..3 {
            let s = d.update().expect("update");
            assert!(s.loss.is_finite() && s.aux_loss.is_finite(), "{s:?}");
        }
        (0..2)
            .flat_map(|i| [module_values(d.online(i)), module_values(d.target(i))])
            .collect::<Vec<_>>()
    };
    assert_shifts_seeded_and_applied("joint updates", |px| (joint(px), ()));
}

/// With 2 px shifts, `learn(shift_px)` gives the same on 1 and 2 threads, and its networks
/// (the first part) are not those of the same seed without shifts.
fn assert_shifts_seeded_and_applied<A: PartialEq + Send, B: PartialEq + Send>(
    what: &str,
    learn: impl Fn(usize) -> (A, B) + Sync,
) {
    let plain = in_threads(2, || learn(0));
    let one = in_threads(1, || learn(2));
    let two = in_threads(2, || learn(2));
    assert!(one == two, "{what}: 1 and 2 threads must agree bit for bit");
    assert!(one.0 != plain.0, "{what} read shifted frames");
}

/// Every file of `dir` (relative path, bytes), sorted.
fn files_of(dir: &Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let mut files = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for entry in std::fs::read_dir(&d).expect("read dir") {
            let path = entry.expect("entry").path();
            if path.is_dir() {
                todo.push(path);
            } else {
                let bytes = std::fs::read(&path).expect("read");
                files.push((path.strip_prefix(dir).expect("under").to_path_buf(), bytes));
            }
        }
    }
    files.sort();
    files
}

/// Ctrl-C during pre-training (`pretrain_steps` can be many minutes of work): `pretrain`
/// stops between two updates and leaves the learner exactly as it was before — networks,
/// replay ring and random stream (its saved checkpoint is the same byte for byte) — still
/// to be pre-trained, so that pre-training can be made again from the start.
#[test]
fn pretraining_stops_when_asked_and_leaves_the_learner_as_it_was() {
    // More updates than run in the time before the stop below: it lands part-way.
    let config = pretraining_config(100_000_000, 1);
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let hw = Some((PX as usize, PX as usize));
    let mut d = Ddqn::new(&config, &spec, NetKind::Image, hw, 5).expect("learner");
    add_random_steps(&mut d, &mut Corridor::new(ObsMode::Image), 10, 3, false);
    let dir = tempfile::tempdir().expect("tmp");
    d.save(&dir.path().join("before")).expect("save");
    let stop = AtomicBool::new(false);
    let started = std::time::Instant::now();
    let stats = std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(std::time::Duration::from_millis(300));
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
        });
        d.pretrain(&stop).expect("pretrain")
    });
    assert!(stats.is_none(), "pre-training stopped: {stats:?}");
    assert!(started.elapsed().as_secs() < 60, "it stopped promptly");
    assert!(d.needs_pretraining() && !d.encoder_fixed());
    d.save(&dir.path().join("after")).expect("save");
    let (before, after) = (
        files_of(&dir.path().join("before")),
        files_of(&dir.path().join("after")),
    );
    assert!(before.len() >= 4, "{:?}", before.iter().map(|f| &f.0));
    assert!(
        before == after,
        "a stopped pre-training changed the learner's checkpoint"
    );
}

/// An environment that sets `stop` as the run makes its `at`-th step (counted over all the
/// environments that share `made`): a Ctrl-C that lands at a chosen step.
struct StopAt {
    inner: Corridor,
    made: std::sync::Arc<std::sync::atomic::AtomicU64>,
    at: u64,
    stop: std::sync::Arc<AtomicBool>,
}

impl Env for StopAt {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }
    fn cameras(&self) -> &[CameraSpec] {
        self.inner.cameras()
    }
    fn mode(&self) -> ObsMode {
        self.inner.mode()
    }
    fn reward_version(&self) -> &str {
        self.inner.reward_version()
    }
    fn reset_into(&mut self, seed: u64, observation: &mut Observation) {
        self.inner.reset_into(seed, observation);
    }
    fn step_into(&mut self, action_index: u32, out: &mut Step) -> Result<(), EnvError> {
        self.inner.step_into(action_index, out)?;
        let made = self.made.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
        if made == self.at {
            self.stop.store(true, std::sync::atomic::Ordering::SeqCst);
        }
        Ok(())
    }
    fn sim_state(&self, out: &mut Vec<f64>) {
        self.inner.sim_state(out);
    }
    fn render(&mut self, camera: &str, out: &mut [u8]) -> Result<(), EnvError> {
        self.inner.render(camera, out)
    }
}

/// `hbl train` stopped during pre-training (the step that starts it sets the stop flag) writes
/// a checkpoint at once, its learner still to be pre-trained and that step's training calls
/// still due; resumed, it pre-trains, makes them and evaluates before its next step, so it ends
/// exactly as the uninterrupted run: the same metrics and the same networks.
#[test]
fn a_run_stopped_during_pretraining_resumes_exactly() {
    let dir = tempfile::tempdir().expect("tmp");
    let mut config = pretraining_config(200, 100);
    config.learning_starts = 50;
    config.eval_every = 100;
    config.eval_episodes = 2;
    let whole = dir.path().join("whole");
    let parts = dir.path().join("parts");
    run(&config, ObsMode::Image, &whole, 300, false);
    let made = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let stopping: Vec<Box<dyn Env>> = (0..2)
        .map(|_| {
            Box::new(StopAt {
                inner: Corridor::new(ObsMode::Image),
                made: made.clone(),
                at: 100,
                stop: stop.clone(),
            }) as Box<dyn Env>
        })
        .collect();
    let plan = TrainPlan {
        config: config.clone(),
        info: info(ObsMode::Image, 7, 2),
        run_dir: parts.clone(),
        steps: 300,
        resume: false,
    };
    let summary = hbl::rl::train(&plan, stopping, envs(3, ObsMode::Image), &stop, &mut |_| {})
        .expect("train");
    assert!(
        summary.interrupted && summary.env_steps == 100,
        "{summary:?}"
    );
    assert_eq!(summary.updates, 0, "nothing was trained before the stop");
    let spec = Corridor::new(ObsMode::Image).spec.clone();
    let shape = hbl::rl::nets::ImageShape {
        channels: 3,
        height_px: PX as usize,
        width_px: PX as usize,
    };
    let load = |p: &Path| {
        Ddqn::load(
            &p.join("checkpoint"),
            &config,
            &spec,
            NetKind::Image,
            Some(shape),
        )
        .expect("load")
    };
    assert!(load(&parts).needs_pretraining());
    run(&config, ObsMode::Image, &parts, 300, true);
    let (la, lb) = (load(&whole), load(&parts));
    assert!(la.encoder_fixed() && lb.encoder_fixed());
    assert_eq!(assert_same_runs(&whole, &parts, &la, &lb), 3);
    // The first evaluation is the one due at the stopped step, made after pre-training.
    let first = &metrics::read(&parts.join(metrics::FILE_NAME)).expect("metrics")[0];
    assert_eq!(first.env_steps, 100);
}
