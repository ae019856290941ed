//! A trained checkpoint as a behaviour policy (`env::Policy`), for `hbl record --policy
//! checkpoint:RUN` and anything else that drives environments with a `Policy`.
//!
//! `CheckpointPolicy::load(run_dir, &spec)` reads the run's `config.json` and `run.json` and
//! the networks of its checkpoint the learner acts with (`greedy_net`: target network 0, both
//! targets, whose mean Q-values it acts on, or online network 0), and refuses a spec
//! with other states or actions. It acts greedily (BatchNorm in inference mode), with the
//! paper's quantized OU noise around the greedy action (`with_ou`), or ε-greedily
//! (`with_epsilon`: a uniformly random action with probability ε, from a stream each
//! episode's seed fixes; both through the training loop's `Explorer`). The observations it is
//! given must be of the run's mode, image size and camera stack (`mode()`, `image_size_px()`,
//! `image_input()` say which). `load_teacher` reads a state-mode run's network as the teacher
//! of distillation (`Ddqn::set_teacher`), and `load_encoder` an image run's pre-trained encoder
//! for another run to start from (`Ddqn::use_encoder`).

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::RlError;
use super::backend;
use super::config::{DdqnConfig, GreedyNet, NetConfig};
use super::ddqn::{Ddqn, argmax_rows, checkpoint_encoder_fixed, load_acting_net, mean_q};
use super::explore::{Explorer, OuNoise};
use super::nets::{ImageShape, NetKind, QNet, observation_input};
use super::train::{RunInfo, checkpoint_dir, load_run};
use crate::env::{ImageInput, ObsMode, Observation, OuConfig, Policy};
use crate::spec::{ActionSpec, EnvSpec};

/// The acting network of the state-mode run in `run_dir` (its last checkpoint; the first of the
/// two with `greedy_net: target_mean`), as the teacher
/// of a learner for environments of `spec` (`Ddqn::set_teacher`); refuses a run of another
/// mode or spec, naming the run.
pub fn load_teacher(run_dir: &Path, spec: &EnvSpec) -> Result<QNet, RlError> {
    let mut policy = CheckpointPolicy::load(run_dir, spec)?;
    if policy.mode() != ObsMode::State {
        return Err(RlError::Run {
            path: run_dir.to_path_buf(),
            message: format!(
                "is a {} run; a teacher must be a state-mode run",
                policy.mode()
            ),
        });
    }
    Ok(policy.nets.swap_remove(0))
}

/// Gives `learner` the teacher its run names (`RunInfo::teacher`), if any.
pub fn attach_teacher(learner: &mut Ddqn, info: &RunInfo) -> Result<(), RlError> {
    match &info.teacher {
        Some(dir) => learner.set_teacher(load_teacher(dir, &info.spec)?),
        None => Ok(()),
    }
}

/// The pre-trained, fixed encoder of the image or mixed run in `run_dir` (the acting network
/// of its last checkpoint, whose encoder and auxiliary head `Ddqn::use_encoder` takes), for a
/// run described by `info` with network layout `net`. Refuses, naming the run, one of another
/// spec, mode, image size or camera stack, one whose encoder is laid out otherwise, and one
/// whose encoder was never pre-trained.
pub fn load_encoder(run_dir: &Path, info: &RunInfo, net: &NetConfig) -> Result<QNet, RlError> {
    let refuse = |message: String| RlError::Run {
        path: run_dir.to_path_buf(),
        message,
    };
    let (source, config) = load_run(run_dir)?;
    if !source.mode.has_image() {
        return Err(refuse(format!(
            "is a {} run: it has no image encoder; this run is {} on {} px {}",
            source.mode, info.mode, info.image_size_px, info.image_input
        )));
    }
    if (source.mode, source.image_size_px, source.image_input)
        != (info.mode, info.image_size_px, info.image_input)
    {
        return Err(refuse(format!(
            "is a {} run on {} px {} frames; this run is {} on {} px {}",
            source.mode,
            source.image_size_px,
            source.image_input,
            info.mode,
            info.image_size_px,
            info.image_input
        )));
    }
    let layout = |n: &NetConfig| {
        format!(
            "cnn_base_width {}, cnn_max_width {}, cnn_strides {:?}, branch_width {}, norm {:?}",
            n.cnn_base_width, n.cnn_max_width, n.cnn_strides, n.branch_width, n.norm
        )
    };
    if layout(&config.net) != layout(net) {
        return Err(refuse(format!(
            "its encoder ({}) is laid out otherwise than this run's ({})",
            layout(&config.net),
            layout(net)
        )));
    }
    if !checkpoint_encoder_fixed(&checkpoint_dir(run_dir))? {
        return Err(refuse(
            "its encoder was never pre-trained and fixed (pretrain_steps, net.freeze_encoder)"
                .into(),
        ));
    }
    let checkpoint = checkpoint_dir(run_dir);
    let mut policy =
        CheckpointPolicy::from_run(run_dir, &checkpoint, &info.spec, false, source, config)?;
    Ok(policy.nets.swap_remove(0))
}

/// Gives `learner` the pre-trained encoder its run names (`RunInfo::encoder`), unless it has
/// a pre-trained encoder already (a resumed run's, fixed or fine-tuned).
pub fn attach_encoder(learner: &mut Ddqn, info: &RunInfo) -> Result<(), RlError> {
    match &info.encoder {
        Some(dir) if !learner.encoder_pretrained() => {
            let encoder = load_encoder(dir, info, &learner.config().net)?;
            learner.use_encoder(&encoder)?;
            let how = if learner.config().finetune_encoder {
                "fine-tuned with Q"
            } else {
                "fixed"
            };
            tracing::info!(
                "Q-learning on the pre-trained encoder of {} ({how}; no pre-training)",
                dir.display()
            );
            Ok(())
        }
        _ => Ok(()),
    }
}

/// Greedy (OU-noised, or ε-greedy) actions of a trained Q-network.
pub struct CheckpointPolicy {
    /// The networks whose mean Q-values it acts on (`DdqnConfig::greedy_net`): one, or two.
    nets: Vec<QNet>,
    /// The encoder is fixed, the same in every network (`mean_q`).
    shared_encoder: bool,
    info: RunInfo,
    run_dir: PathBuf,
    action: ActionSpec,
    image: Option<ImageShape>,
    device: Device,
    /// What acting adds to the greedy action (the training loop's `Explorer`: none, OU
    /// noise, or ε-greedy at a constant ε), and its prefix of `Policy::name`.
    noise: Explorer,
    noise_name: Option<String>,
    scratch: Vec<f32>,
    warned: bool,
}

impl CheckpointPolicy {
    /// Loads the policy of the run in `run_dir` (its last checkpoint) for environments of
    /// `spec`.
    pub fn load(run_dir: &Path, spec: &EnvSpec) -> Result<Self, RlError> {
        Self::load_from(run_dir, &checkpoint_dir(run_dir), spec, false)
    }

    /// Loads the acting network as it was at the run's best evaluation (`RUN/best/`).
    pub fn load_best(run_dir: &Path, spec: &EnvSpec) -> Result<Self, RlError> {
        Self::load_from(run_dir, &run_dir.join("best"), spec, true)
    }

    /// `acting_only`: `net_dir` holds the acting network alone (`best/`), not a checkpoint.
    fn load_from(
        run_dir: &Path,
        net_dir: &Path,
        spec: &EnvSpec,
        acting_only: bool,
    ) -> Result<Self, RlError> {
        let (info, config) = load_run(run_dir)?;
        Self::from_run(run_dir, net_dir, spec, acting_only, info, config)
    }

    /// `load_from` with the run's `run.json` and `config.json` read already (`load_run`).
    fn from_run(
        run_dir: &Path,
        net_dir: &Path,
        spec: &EnvSpec,
        acting_only: bool,
        info: RunInfo,
        config: DdqnConfig,
    ) -> Result<Self, RlError> {
        if info.spec.state_dim != spec.state_dim || info.spec.action != spec.action {
            return Err(RlError::Run {
                path: run_dir.to_path_buf(),
                message: format!(
                    "trained on {} ({} states, {} actions), cannot act in {} ({} states, {} actions)",
                    info.spec.name,
                    info.spec.state_dim,
                    info.spec.action.n_actions(),
                    spec.name,
                    spec.state_dim,
                    spec.action.n_actions()
                ),
            });
        }
        let kind = NetKind::from_mode(info.mode);
        let image = info.image_shape();
        // A checkpoint keeps online and target networks; `best/` the acting ones alone.
        let files: &[&str] = match (config.greedy_net, acting_only) {
            (GreedyNet::Online, _) | (GreedyNet::Target, true) => &["q0.bpk"],
            (GreedyNet::Target, false) => &["target0.bpk"],
            (GreedyNet::TargetMean, true) => &["q0.bpk", "q1.bpk"],
            (GreedyNet::TargetMean, false) => &["target0.bpk", "target1.bpk"],
        };
        let nets = files
            .iter()
            .map(|file| load_acting_net(net_dir, file, &config, spec, kind, image))
            .collect::<Result<Vec<_>, _>>()?;
        // A fixed encoder is bit for bit the same in every network; compared here, as `best/`
        // may hold networks from before pre-training fixed it.
        let shared_encoder = nets.len() > 1 && nets[0].encoded_width().is_some() && {
            let first = nets[0].encoder_values();
            nets[1..].iter().all(|n| n.encoder_values() == first)
        };
        Ok(Self {
            nets,
            shared_encoder,
            image,
            info,
            run_dir: run_dir.to_path_buf(),
            action: spec.action.clone(),
            device: backend::inference_device(),
            noise: Explorer::Greedy,
            noise_name: None,
            scratch: Vec::new(),
            warned: false,
        })
    }

    /// Adds quantized OU noise (θ, σ) around the greedy action, reset at each episode.
    pub fn with_ou(mut self, config: OuConfig) -> Result<Self, RlError> {
        config.validate()?;
        self.noise = Explorer::Ou(OuNoise::new(&self.action, config.theta, config.sigma));
        self.noise_name = Some(format!("ou(theta={},sigma={})", config.theta, config.sigma));
        Ok(self)
    }

    /// Acts ε-greedily: a uniformly random action with probability `epsilon` (in [0, 1]), the
    /// greedy one otherwise — how DQN is evaluated (ε = 0.05, Mnih et al. 2015).
    pub fn with_epsilon(mut self, epsilon: f64) -> Result<Self, RlError> {
        if !(epsilon.is_finite() && (0.0..=1.0).contains(&epsilon)) {
            return Err(RlError::Config(format!(
                "epsilon {epsilon} is outside [0, 1]"
            )));
        }
        self.noise = Explorer::EpsilonGreedy {
            n_actions: self.action.n_actions(),
            start: epsilon,
            end: epsilon,
            decay_steps: 0,
            rng: ChaCha8Rng::seed_from_u64(0),
        };
        self.noise_name = Some(format!("epsilon={epsilon}"));
        Ok(self)
    }

    /// The observation mode the network reads.
    pub fn mode(&self) -> ObsMode {
        self.info.mode
    }

    /// Side of the square images the network reads (image and mixed modes).
    pub fn image_size_px(&self) -> Option<u32> {
        self.info
            .mode
            .has_image()
            .then_some(self.info.image_size_px)
    }

    /// The cameras stacked into the images the network reads (image and mixed modes).
    pub fn image_input(&self) -> Option<ImageInput> {
        self.info.mode.has_image().then_some(self.info.image_input)
    }

    /// How the run was made.
    pub fn run_info(&self) -> &RunInfo {
        &self.info
    }

    /// The network the policy acts with (the first of two with `target_mean`).
    pub fn net(&self) -> &QNet {
        &self.nets[0]
    }

    /// Greedy actions for a batch of observations (one forward pass a network, no noise).
    pub fn act_greedy(&mut self, obs: &[&Observation]) -> Result<Vec<u32>, RlError> {
        let input = observation_input(
            self.nets[0].kind(),
            self.info.spec.state_dim as usize,
            self.image,
            self.nets[0].first_stride(),
            obs,
            &self.device,
            &mut self.scratch,
        )?;
        let nets: Vec<&QNet> = self.nets.iter().collect();
        let q = mean_q(&nets, input, self.shared_encoder)?;
        let q = q
            .into_data()
            .try_into_vec::<f32>()
            .map_err(|e| RlError::Observation(format!("{e:?}")))?;
        Ok(argmax_rows(&q, self.action.n_actions() as usize))
    }
}

impl Policy for CheckpointPolicy {
    fn name(&self) -> String {
        let base = format!("checkpoint:{}", self.run_dir.display());
        match &self.noise_name {
            Some(noise) => format!("{noise}:{base}"),
            None => base,
        }
    }

    fn reset(&mut self, seed: u64) {
        self.noise.reset(seed);
    }

    fn act(&mut self, observation: &Observation) -> u32 {
        let greedy = match self.act_greedy(&[observation]) {
            Ok(a) => a.first().copied().unwrap_or(0),
            Err(e) => {
                if !self.warned {
                    tracing::warn!(
                        "checkpoint policy {}: {e}; acting with action 0",
                        self.run_dir.display()
                    );
                    self.warned = true;
                }
                0
            }
        };
        // A constant ε: the step count is not read.
        self.noise.explore(&self.action, greedy, 0)
    }
}
