//! Every hyperparameter of the learner in one burn `Config`, `DdqnConfig`, saved as
//! `config.json` in a run directory and read back from `--config FILE`.
//!
//! A config file may hold any subset of the fields: missing ones take the defaults here
//! (`DdqnConfig::from_json_str` merges the file over `DdqnConfig::default()`), unknown ones are
//! refused. The defaults are tuned for CPU runs of Needle Master; `DdqnConfig::paper()` gives
//! the values of the paper and its reference code (Adam 5e-5, batch 32, τ = 0.001, one
//! minibatch per network every 100 env steps, a CNN widening to 2048).

use burn::config::Config;
use serde::{Deserialize, Serialize};

use super::RlError;

/// Normalisation after each hidden layer (Linear/Conv → ReLU → norm, as the reference).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormKind {
    /// BatchNorm (the paper); batch statistics in training forwards, running statistics in
    /// acting and target forwards.
    Batch,
    /// LayerNorm on fully connected layers, GroupNorm with one group (LayerNorm over C×H×W) on
    /// convolutions.
    Layer,
    /// No normalisation.
    None,
}

/// How the bootstrap value of s′ is formed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetKind {
    /// van Hasselt's double-Q target: `Q̄_i(s′, argmax_a Q_i(s′, a))`, online network `i`
    /// choosing and its own target network valuing (the paper's DDQN).
    VanHasselt,
    /// The reference code's clipped double-Q: `max_a min(Q̄_0(s′, a), Q̄_1(s′, a))`.
    ClippedMin,
}

/// Regression loss on the TD error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossKind {
    Mse,
    /// Huber with threshold `huber_delta`.
    Huber,
}

/// Optimiser of each online network (each has its own state).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    Adam,
    /// Plain SGD, no momentum, no weight decay (the paper's suture runs: SGD 1e-3).
    Sgd,
}

/// Exploration of the training environments (evaluation is always greedy).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExplorationKind {
    /// Quantized Ornstein–Uhlenbeck noise around the greedy action (the paper).
    Ou,
    /// Uniform random action with probability ε, decayed linearly.
    EpsilonGreedy,
    /// No exploration.
    Greedy,
}

/// The network the greedy policy reads: acting, evaluation, `best/` and checkpoint policies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GreedyNet {
    /// Online network 0 (the reference).
    Online,
    /// Target network 0: the online network's Polyak average (`tau`), which moves less from
    /// one update to the next.
    Target,
    /// The mean of the Q-values of both target networks. The two are trained on disjoint
    /// halves of the episodes (`assign_net`), so where one network's greedy path stalls (the
    /// reach image networks' cycles a few millimetres from the target, docs/experiments.md
    /// §2.8) the other's values rarely agree with it, and the mean acts on.
    #[serde(rename = "target_mean")]
    TargetMean,
}

/// Shape of the Q-networks.
#[derive(Config, Debug, PartialEq)]
pub struct NetConfig {
    /// Hidden widths of the fully connected layers before the output layer (the reference's
    /// state net is s → 100 → 50 → |A|: three layers).
    #[config(default = "vec![100, 50]")]
    pub hidden: Vec<usize>,
    /// Channels of the first convolution; each next layer doubles them up to `cnn_max_width`.
    #[config(default = 8)]
    pub cnn_base_width: usize,
    /// Widest convolution (the paper: 2048).
    #[config(default = 32)]
    pub cnn_max_width: usize,
    /// Strides of the convolutions (3×3, padding 1), one per layer: 1 to 8 of them (a shorter
    /// list is a shallower trunk, e.g. `[2, 2, 2]`). The default's eight halve four times early
    /// (64 px → 4, 224 px → 14), which keeps a 64 px update within the CPU budget; the paper's
    /// layout (`DdqnConfig::paper`) halves five times spread out (224 px → 7).
    #[config(default = "vec![2, 2, 2, 1, 2, 1, 1, 1]")]
    pub cnn_strides: Vec<usize>,
    /// Width of the image branch and of the state branch before they are joined (mixed mode).
    #[config(default = 64)]
    pub branch_width: usize,
    /// LayerNorm by default: with BatchNorm (the paper's), the training forward normalises by
    /// batch statistics while targets and acting use running statistics, and the Q-values
    /// diverge (docs/experiments.md §2: 5 of 8 seeds of the corridor test overshoot the
    /// achievable return by 2–100×; LayerNorm holds all 8 within 3 %).
    #[config(default = "NormKind::Layer")]
    pub norm: NormKind,
    /// Weight of the auxiliary L2 state-prediction loss added to the Q loss (image and mixed
    /// modes; 0 removes the head).
    #[config(default = 1.0)]
    pub aux_weight: f64,
    /// Image and mixed modes: the image features are learned from the auxiliary
    /// state-prediction loss alone — the auxiliary head reads the image encoder's output (the
    /// CNN through one layer of `branch_width`) and the Q-loss's gradient stops there (the
    /// reference's `--freeze`). Needs `aux_weight > 0`. On by default: it is what
    /// `pretrain_steps` pre-trains and fixes.
    #[config(default = true)]
    pub freeze_encoder: bool,
}

/// All hyperparameters of DDQN training.
#[derive(Config, Debug, PartialEq)]
pub struct DdqnConfig {
    #[config(default = "NetConfig::new()")]
    pub net: NetConfig,
    /// The reference code's clipped double-Q by default: with ε-greedy exploration it solved
    /// needle:two-gates on both sweep seeds and held it for 26 of 60 evaluations, against one
    /// seed and 11 with van Hasselt's target (docs/experiments.md §2.0).
    #[config(default = "TargetKind::ClippedMin")]
    pub target: TargetKind,
    #[config(default = "LossKind::Huber")]
    pub loss: LossKind,
    #[config(default = 1.0)]
    pub huber_delta: f64,
    /// Weight of the conservative Q-learning term (CQL(H), Kumar et al. 2020) added to the
    /// loss on offline (playback) transitions: `logsumexp_a Q(s, a) − Q(s, a_data)`, averaged
    /// over the minibatch, which pushes down the actions the data does not take — what
    /// near-offline learning (α close to 1) overestimates. Transitions of the learner's own
    /// environments never carry it, so α = 0 (`hbl train`) is plain DDQN. 0: off.
    /// 1 by default: at α = 0.96 over a state learner's recorded episodes it holds the state
    /// learner at 100% greedy success on all 18 evaluations from 15k transitions on (without:
    /// 6 of 14 after its first), and the pre-trained image learner at 100% on 9 of 14 (without:
    /// never a success) (docs/experiments.md §2.2).
    #[config(default = 1.0)]
    pub cql_weight: f64,
    /// Weight of the distillation term `mean over rows and actions (Q(o, a) − Q_T(s, a))²`
    /// when a state-mode teacher is given (`--teacher checkpoint:RUN`): the image network
    /// learns the teacher's Q-values on the teacher's state inputs of every transition
    /// (privileged-teacher distillation, docs/experiments.md §2.3). Unused without a teacher.
    #[config(default = 1.0)]
    pub teacher_weight: f64,
    #[config(default = "OptimizerKind::Adam")]
    pub optimizer: OptimizerKind,
    #[config(default = 5e-4)]
    pub learning_rate: f64,
    /// Clip each network's gradient to this L2 norm (0: no clipping).
    #[config(default = 10.0)]
    pub grad_clip_norm: f64,
    #[config(default = 0.99)]
    pub gamma: f64,
    /// Minibatch size of each network's update.
    #[config(default = 64)]
    pub batch_size: usize,
    /// Environment steps (summed over all training environments) between two training calls.
    #[config(default = 4)]
    pub train_freq: u64,
    /// Minibatch updates of *each* network per training call.
    #[config(default = 1)]
    pub updates_per_train: usize,
    /// Observations the replay ring holds (each frame once).
    #[config(default = 100000)]
    pub replay_capacity: usize,
    /// n of n-step returns (1: one-step TD). 3 carries a gate's reward back three times as
    /// fast per update.
    #[config(default = 3)]
    pub n_step: usize,
    /// Environment steps before the first update.
    #[config(default = 2000)]
    pub learning_starts: u64,
    /// Image and mixed networks with a frozen encoder (`net.freeze_encoder`): minibatch
    /// updates that train the encoder and auxiliary head on the auxiliary state loss alone,
    /// over the observations in the replay ring, once `pretrain_after` environment steps are
    /// made. The encoder is then copied into every network and fixed, each observation's
    /// features are computed once and cached, and Q-learning runs on them at the speed of a
    /// fully connected network. 0: no pre-training (the encoder learns along with Q). 12,000
    /// by default, with `pretrain_halves` and `pretrain_lr_end` 0.1: at 2000 the needle's
    /// heading is off by 0.12 turn (RMS) and the greedy policy does not hold its success; at
    /// 6000, 0.035–0.086 turn, and it holds on some recordings but not on others (on this AMD
    /// machine's demo data, 13 of 24 evaluations at 100% over three seeds); at 12,000 with the
    /// learning rate falling to a tenth, 0.012–0.020 turn, and 21 of 24 on that data
    /// (docs/experiments.md §2.3, §2.9).
    #[config(default = 12000)]
    pub pretrain_steps: u64,
    /// Pre-train each minibatch as two halves at once, one a core, their gradients summed: the
    /// minibatch's gradient up to rounding, 1.8× as fast on two cores (docs/experiments.md
    /// §2.3), and the same for any thread count. On by default, which pays for twice the
    /// updates in the time of 6,000 on one core; the rounding makes a seed another draw than
    /// with it off.
    #[config(default = true)]
    pub pretrain_halves: bool,
    /// The newest share of the ring's observations that pre-training does not train on but
    /// measures its auxiliary error on at the end (`PretrainStats::holdout_rms`): frames of
    /// episodes it never saw, so a fit that only memorises shows. 5% by default (0 trains on
    /// all of them); at most 0.5.
    #[config(default = 0.05)]
    pub pretrain_holdout: f64,
    /// Pre-training's learning rate at its last update, as a share of `learning_rate`: a
    /// cosine from `learning_rate` down to this share over `pretrain_steps` (1 keeps it
    /// constant). A tenth by default: after 12,000 updates a constant rate leaves three times
    /// the auxiliary error, and the two together leave a seventh of that after 6,000 at a
    /// constant rate (at 6,000 the falling rate alone does not help; docs/experiments.md
    /// §2.9).
    #[config(default = 0.1)]
    pub pretrain_lr_end: f64,
    /// Environment steps before pre-training (and so before the first Q update, whatever
    /// `learning_starts` says); the replay ring then holds about as many observations.
    /// 60,000 by default: on the demo's Needle Master data, pre-trained on 20,000, the greedy
    /// image policy ended with the mean of its last three evaluations at 1.00 on 3 of 5 seeds
    /// (0.67 and 0.33 on the others); on 60,000, on 5 of 5 (docs/experiments.md §2.10).
    #[config(default = 60000)]
    pub pretrain_after: u64,
    /// Image and mixed networks with a pre-trained encoder (`pretrain_steps`, or another run's
    /// with `--encoder`): the encoder is not fixed after pre-training but goes on learning,
    /// from the Q loss as well as the auxiliary loss, starting from its pre-trained weights,
    /// so that Q-learning can sharpen what pre-training placed. Every update then runs the
    /// CNN, as an encoder that learns with Q from the start does (about three times the time
    /// a transition, docs/experiments.md §2.12). Off by default: Q-learning runs on the fixed
    /// encoder's cached features. Needs `net.freeze_encoder` (the pre-trained layout).
    #[config(default = false)]
    pub finetune_encoder: bool,
    /// DrQ's random shifts (Kostrikov et al. 2020): every frame a minibatch reads is padded by
    /// this many pixels (edge pixels repeated) and cropped back at a random offset, a fresh
    /// one per observation, in encoder pre-training and, where the encoder learns along with
    /// Q (no pre-trained, fixed encoder), on s and s′ of every Q update. Acting, evaluation and
    /// the fixed encoder's feature cache read the frames as stored. 0 (off) by default
    /// (docs/experiments.md §2.12); at most `augment::MAX_SHIFT_PX`.
    #[config(default = 0)]
    pub augment_shift_px: usize,
    /// Soft target update rate per update: `θ̄ ← (1−τ)θ̄ + τθ` (parameters and BatchNorm
    /// running statistics). Used when `hard_update_period` is 0.
    #[config(default = 0.005)]
    pub tau: f64,
    /// Copy the online networks into the targets every this many updates of each network
    /// (0: soft updates with `tau`).
    #[config(default = 0)]
    pub hard_update_period: u64,
    /// The network the greedy policy reads: the Polyak-averaged target network 0 by default —
    /// on needle:two-gates 10 of 10 seeds reach 90% and 6 of 10 end with the last three
    /// evaluations at ≥ 80%, against 9 and 5 with the online network (docs/experiments.md
    /// §2.0), and 9 and 4 with `target_mean` (§2.14). Image and mixed networks act on the mean
    /// of both targets by default (`image_defaults_for`).
    #[config(default = "GreedyNet::Target")]
    pub greedy_net: GreedyNet,
    /// ε-greedy by default: the paper's OU noise (σ 0.5, stationary spread ≈ 0.95 of the
    /// half-range) swamps the greedy action, so a learner almost never sees its own policy
    /// finish an episode (docs/experiments.md §2).
    #[config(default = "ExplorationKind::EpsilonGreedy")]
    pub exploration: ExplorationKind,
    #[config(default = 0.15)]
    pub ou_theta: f64,
    #[config(default = 0.5)]
    pub ou_sigma: f64,
    #[config(default = 1.0)]
    pub epsilon_start: f64,
    #[config(default = 0.05)]
    pub epsilon_end: f64,
    #[config(default = 50000)]
    pub epsilon_decay_steps: u64,
    /// Evaluate (greedy episodes on live environments) every this many environment steps.
    #[config(default = 5000)]
    pub eval_every: u64,
    /// Greedy episodes per evaluation, spread over the evaluation environments: 20, so that a
    /// success rate on random targets (surgery:reach) moves in steps of 5 %.
    #[config(default = 20)]
    pub eval_episodes: usize,
    /// Write a checkpoint at every this many evaluations (0: only at the end of the run).
    #[config(default = 1)]
    pub checkpoint_every_evals: u64,
    /// Save the replay ring in checkpoints, which an exact `--resume` needs.
    #[config(default = true)]
    pub checkpoint_replay: bool,
    /// Finished training episodes the train return/success columns average over.
    #[config(default = 100)]
    pub train_stats_window: usize,
}

impl Default for DdqnConfig {
    fn default() -> Self {
        Self::new()
    }
}

impl DdqnConfig {
    /// The paper and its reference code (`bluddy/lean_rl`, reach task): Adam 5e-5, MSE, batch
    /// 32, τ = 0.001, one minibatch per network every 100 env steps, capacity 50 000, OU θ 0.15
    /// σ 0.5, state net s → 100 → 50 → |A|, CNN widening to 2048.
    pub fn paper() -> Self {
        let mut c = Self::new();
        c.net.hidden = vec![100, 50];
        c.net.cnn_base_width = 16;
        c.net.cnn_max_width = 2048;
        c.net.cnn_strides = vec![2, 1, 2, 1, 2, 1, 2, 2];
        c.net.branch_width = 50;
        c.net.norm = NormKind::Batch;
        c.target = TargetKind::VanHasselt;
        c.n_step = 1;
        c.exploration = ExplorationKind::Ou;
        c.greedy_net = GreedyNet::Online;
        c.net.freeze_encoder = false;
        c.pretrain_steps = 0;
        c.cql_weight = 0.0;
        c.loss = LossKind::Mse;
        c.learning_rate = 5e-5;
        c.grad_clip_norm = 0.0;
        c.batch_size = 32;
        c.train_freq = 100;
        c.replay_capacity = 50_000;
        c.learning_starts = 0;
        c.tau = 0.001;
        c.eval_every = 2000;
        c.eval_episodes = 4;
        c
    }

    /// The defaults for a learner that reads images of a 3D surgery scene: the encoder is
    /// pre-trained on 80,000 observations for 24,000 updates (two-core halves, the learning
    /// rate falling to a tenth, 5% of the observations held out to report the error on), twice
    /// the updates of `Self::default()` on a third more observations. At 64 px the reach
    /// target is about two pixels wide; with 6,000 updates on 20,000 observations the
    /// curriculum peaks at 45% greedy success on `surgery:reach`, with this one it reaches 90%
    /// on 3 of 3 seeds and holds 0.80–0.97 over the last three evaluations
    /// (docs/experiments.md §2.6). State mode never pre-trains, so these fields change nothing
    /// there.
    pub fn fine_pretraining(mut self) -> Self {
        self.pretrain_after = 80_000;
        self.pretrain_steps = 24_000;
        self.pretrain_halves = true;
        self.pretrain_lr_end = 0.1;
        self
    }

    /// The defaults for a learner that reads environment `env`'s images (image and mixed
    /// modes). The greedy policy acts on the mean of both target networks (`target_mean`):
    /// on four reach image networks it succeeds 92–96% of 400 episodes where target network 0
    /// alone succeeds 81–93%, by breaking the cycles in which one network stalls near the
    /// target (docs/experiments.md §2.14). The surgery scenes' targets are a millimetre or two,
    /// a couple of pixels at 64 px, and their encoder needs more observations and twice the
    /// updates of the default pre-training to place them (`fine_pretraining`); Needle
    /// Master's gates and needle read at the default budget.
    pub fn image_defaults_for(env: &str) -> Self {
        let base = Self {
            greedy_net: GreedyNet::TargetMean,
            ..Self::default()
        };
        if env.starts_with("surgery:") {
            base.fine_pretraining()
        } else {
            base
        }
    }

    /// Reads a (possibly partial) JSON config over the defaults; unknown fields are errors.
    pub fn from_json_str(text: &str) -> Result<Self, RlError> {
        Self::default().with_json(text)
    }

    /// Reads a (possibly partial) JSON config over this one; unknown fields are errors.
    pub fn with_json(&self, text: &str) -> Result<Self, RlError> {
        let overrides: serde_json::Value =
            serde_json::from_str(text).map_err(|e| RlError::Config(format!("not JSON: {e}")))?;
        let mut merged = serde_json::to_value(self).map_err(|e| RlError::Config(e.to_string()))?;
        merge_known(&mut merged, &overrides, "")?;
        let config: Self =
            serde_json::from_value(merged).map_err(|e| RlError::Config(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Reads a config file (see `from_json_str`).
    pub fn from_file(path: &std::path::Path) -> Result<Self, RlError> {
        Self::default().with_file(path)
    }

    /// Reads a config file over this one (see `with_json`).
    pub fn with_file(&self, path: &std::path::Path) -> Result<Self, RlError> {
        let text = std::fs::read_to_string(path).map_err(|e| RlError::io(path, e))?;
        self.with_json(&text).map_err(|e| RlError::Format {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// Reads the `config.json` a run saved: as `from_json_str`, except that a field the run's
    /// hbl did not know yet takes the value that hbl used — `greedy_net` online, so an older
    /// run's checkpoints and evaluations keep acting with online network 0; no
    /// `pretrain_steps`, no `net.freeze_encoder` (so its networks keep their structure) and no
    /// `cql_weight`.
    pub fn from_saved_json_str(text: &str) -> Result<Self, RlError> {
        let mut saved: serde_json::Value =
            serde_json::from_str(text).map_err(|e| RlError::Config(format!("not JSON: {e}")))?;
        if let Some(fields) = saved.as_object_mut() {
            fields
                .entry("greedy_net")
                .or_insert_with(|| serde_json::Value::from("online"));
            fields
                .entry("pretrain_steps")
                .or_insert_with(|| serde_json::Value::from(0));
            fields
                .entry("cql_weight")
                .or_insert_with(|| serde_json::Value::from(0.0));
            let net = fields
                .entry("net")
                .or_insert_with(|| serde_json::Value::Object(Default::default()));
            if let Some(net) = net.as_object_mut() {
                net.entry("freeze_encoder")
                    .or_insert_with(|| serde_json::Value::from(false));
            }
        }
        Self::from_json_str(&saved.to_string())
    }

    /// Reads a run's saved config file (see `from_saved_json_str`).
    pub fn from_saved_file(path: &std::path::Path) -> Result<Self, RlError> {
        let text = std::fs::read_to_string(path).map_err(|e| RlError::io(path, e))?;
        Self::from_saved_json_str(&text).map_err(|e| RlError::Format {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// The config as pretty JSON (what `config.json` holds).
    pub fn to_json(&self) -> String {
        burn::config::config_to_json(self)
    }

    /// Checks ranges; the message names the field.
    pub fn validate(&self) -> Result<(), RlError> {
        let bad = |m: String| Err(RlError::Config(m));
        if !(self.gamma.is_finite() && (0.0..=1.0).contains(&self.gamma)) {
            return bad(format!("gamma {} is outside [0, 1]", self.gamma));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad(format!(
                "learning_rate {} is not positive",
                self.learning_rate
            ));
        }
        if !(self.tau.is_finite() && self.tau > 0.0 && self.tau <= 1.0) {
            return bad(format!("tau {} is outside (0, 1]", self.tau));
        }
        if !(self.cql_weight.is_finite() && self.cql_weight >= 0.0) {
            return bad(format!("cql_weight {} is negative", self.cql_weight));
        }
        if !(self.teacher_weight.is_finite() && self.teacher_weight >= 0.0) {
            return bad(format!(
                "teacher_weight {} is negative",
                self.teacher_weight
            ));
        }
        if !(self.huber_delta.is_finite() && self.huber_delta > 0.0) {
            return bad(format!("huber_delta {} is not positive", self.huber_delta));
        }
        if !(self.grad_clip_norm.is_finite() && self.grad_clip_norm >= 0.0) {
            return bad(format!(
                "grad_clip_norm {} is negative",
                self.grad_clip_norm
            ));
        }
        if self.train_freq == 0 {
            return bad("train_freq is 0".into());
        }
        for (name, value, min, max) in [
            ("batch_size", self.batch_size, 1, MAX_BATCH_SIZE),
            (
                "updates_per_train",
                self.updates_per_train,
                0,
                MAX_UPDATES_PER_TRAIN,
            ),
            ("n_step", self.n_step, 1, MAX_N_STEP),
            (
                "replay_capacity",
                self.replay_capacity,
                2,
                MAX_REPLAY_CAPACITY,
            ),
            ("eval_episodes", self.eval_episodes, 0, MAX_EVAL_EPISODES),
            (
                "augment_shift_px",
                self.augment_shift_px,
                0,
                super::augment::MAX_SHIFT_PX,
            ),
            (
                "train_stats_window",
                self.train_stats_window,
                0,
                MAX_STATS_WINDOW,
            ),
            ("net.branch_width", self.net.branch_width, 1, MAX_WIDTH),
            (
                "net.cnn_max_width",
                self.net.cnn_max_width,
                1,
                MAX_CNN_WIDTH,
            ),
        ] {
            if !(min..=max).contains(&value) {
                return bad(format!("{name} {value} is outside {min}..={max}"));
            }
        }
        if self.eval_every == 0 {
            return bad("eval_every is 0".into());
        }
        if !(self.ou_theta.is_finite() && (0.0..=1.0).contains(&self.ou_theta)) {
            return bad(format!("ou_theta {} is outside [0, 1]", self.ou_theta));
        }
        if !(self.ou_sigma.is_finite() && self.ou_sigma >= 0.0) {
            return bad(format!("ou_sigma {} is negative", self.ou_sigma));
        }
        for (name, v) in [
            ("epsilon_start", self.epsilon_start),
            ("epsilon_end", self.epsilon_end),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return bad(format!("{name} {v} is outside [0, 1]"));
            }
        }
        let net = &self.net;
        if net.hidden.contains(&0) {
            return bad("net.hidden has a zero width".into());
        }
        if net.hidden.len() > MAX_HIDDEN_LAYERS || net.hidden.iter().any(|&w| w > MAX_WIDTH) {
            return bad(format!(
                "net.hidden {:?} must be at most {MAX_HIDDEN_LAYERS} widths of at most {MAX_WIDTH}",
                net.hidden
            ));
        }
        if !(1..=8).contains(&net.cnn_strides.len())
            || net.cnn_strides.iter().any(|&s| s == 0 || s > 4)
        {
            return bad(format!(
                "net.cnn_strides {:?} must be 1 to 8 strides (one per convolution) in 1..=4",
                net.cnn_strides
            ));
        }
        if net.cnn_base_width == 0 || net.cnn_max_width < net.cnn_base_width {
            return bad(format!(
                "net.cnn_base_width {} and net.cnn_max_width {} must satisfy 0 < base <= max",
                net.cnn_base_width, net.cnn_max_width
            ));
        }
        if net.branch_width == 0 {
            return bad("net.branch_width is 0".into());
        }
        if !(net.aux_weight.is_finite() && net.aux_weight >= 0.0) {
            return bad(format!("net.aux_weight {} is negative", net.aux_weight));
        }
        if net.freeze_encoder && net.aux_weight <= 0.0 {
            return bad(
                "net.freeze_encoder needs net.aux_weight > 0 (the encoder learns from it)".into(),
            );
        }
        if self.pretrain_steps > 0 && !net.freeze_encoder {
            return bad(format!(
                "pretrain_steps {} needs net.freeze_encoder (a pre-trained encoder is fixed)",
                self.pretrain_steps
            ));
        }
        if self.finetune_encoder && !net.freeze_encoder {
            return bad(
                "finetune_encoder needs net.freeze_encoder (the layout of a pre-trained encoder)"
                    .into(),
            );
        }
        if !(0.0..=0.5).contains(&self.pretrain_holdout) {
            return bad(format!(
                "pretrain_holdout {} is not a share in [0, 0.5]",
                self.pretrain_holdout
            ));
        }
        if !(self.pretrain_lr_end > 0.0 && self.pretrain_lr_end <= 1.0) {
            return bad(format!(
                "pretrain_lr_end {} is not a share in (0, 1]",
                self.pretrain_lr_end
            ));
        }
        if self.pretrain_steps > 0 && self.pretrain_after == 0 {
            return bad("pretrain_after is 0: pre-training needs observations".into());
        }
        for (field, bytes) in self.memory_floor() {
            check_memory(field, bytes)?;
        }
        Ok(())
    }

    /// What the config needs in memory whatever the environment, by the field that sizes it:
    /// the networks' parameters (two online networks, each with its gradient and Adam's two
    /// moments, and their two targets: 10 `f32` a parameter; the convolutions counted also for
    /// a state learner, which has none), and the replay ring's transition records (two queues
    /// of up to a ring's worth each) with at least one state value per observation.
    fn memory_floor(&self) -> [(&'static str, u128); 3] {
        let net = &self.net;
        let widths: Vec<u128> = net.hidden.iter().map(|&w| w as u128).collect();
        let fc: u128 = widths.windows(2).map(|p| p[0] * p[1]).sum::<u128>()
            + (net.branch_width as u128).pow(2);
        let (mut cnn, mut c) = (0u128, 3u128);
        let mut out = net.cnn_base_width as u128;
        for _ in 0..8 {
            cnn += 9 * c * out;
            c = out;
            out = (out * 2).min(net.cnn_max_width as u128);
        }
        let per_param = (2 * 4 + 2) * 4;
        let transition = 2 * std::mem::size_of::<super::replay::Transition>() as u128 + 4;
        [
            ("net.hidden", fc * per_param),
            ("net.cnn_max_width", cnn * per_param),
            ("replay_capacity", self.replay_capacity as u128 * transition),
        ]
    }
}

/// Upper bounds of the size fields: far above any run, and low enough that no count's
/// arithmetic overflows and `check_memory` is what refuses a config too big for the machine.
pub const MAX_BATCH_SIZE: usize = 1 << 16;
pub const MAX_UPDATES_PER_TRAIN: usize = 1 << 10;
pub const MAX_N_STEP: usize = 64;
pub const MAX_REPLAY_CAPACITY: usize = 1 << 30;
pub const MAX_EVAL_EPISODES: usize = 1 << 20;
pub const MAX_STATS_WINDOW: usize = 1 << 24;
pub const MAX_WIDTH: usize = 1 << 16;
pub const MAX_CNN_WIDTH: usize = 1 << 12;
pub const MAX_HIDDEN_LAYERS: usize = 16;

/// Refuses `bytes` of memory sized by `field` when they exceed this machine's memory (where
/// it can be read: `/proc/meminfo` on Linux; elsewhere nothing is refused).
pub(crate) fn check_memory(field: &str, bytes: u128) -> Result<(), RlError> {
    match machine_memory_bytes() {
        Some(total) if bytes > u128::from(total) => Err(RlError::Config(format!(
            "{field} needs about {:.1} GiB, above this machine's {:.1} GiB of memory",
            bytes as f64 / GIB,
            total as f64 / GIB
        ))),
        _ => Ok(()),
    }
}

const GIB: f64 = (1u64 << 30) as f64;

/// Total memory of this machine (`MemTotal` of `/proc/meminfo`), when it can be read.
fn machine_memory_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// Overwrites `base` with `over`, refusing keys `base` does not have.
fn merge_known(
    base: &mut serde_json::Value,
    over: &serde_json::Value,
    path: &str,
) -> Result<(), RlError> {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                let here = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                match b.get_mut(k) {
                    Some(slot) if slot.is_object() && v.is_object() => merge_known(slot, v, &here)?,
                    Some(slot) => *slot = v.clone(),
                    None => return Err(RlError::Config(format!("unknown field {here:?}"))),
                }
            }
            Ok(())
        }
        (b, o) => {
            *b = o.clone();
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partial_config_merges_over_defaults_and_unknown_fields_fail() {
        let c = DdqnConfig::from_json_str(
            r#"{"gamma": 0.9, "net": {"norm": "batch"}, "target": "clipped_min"}"#,
        )
        .expect("valid");
        assert_eq!(c.gamma, 0.9);
        assert_eq!(c.net.norm, NormKind::Batch);
        assert_eq!(c.target, TargetKind::ClippedMin);
        assert_eq!(c.batch_size, DdqnConfig::default().batch_size);
        assert!(DdqnConfig::from_json_str(r#"{"gama": 0.9}"#).is_err());
        assert!(DdqnConfig::from_json_str(r#"{"net": {"widths": [1]}}"#).is_err());
        assert!(DdqnConfig::from_json_str(r#"{"gamma": 1.5}"#).is_err());
        let shallow = DdqnConfig::from_json_str(r#"{"net": {"cnn_strides": [2, 2, 2]}}"#);
        assert_eq!(
            shallow.expect("three convolutions").net.cnn_strides,
            [2, 2, 2]
        );
        let round = DdqnConfig::from_json_str(&DdqnConfig::paper().to_json()).expect("round trip");
        let frozen_without_loss = r#"{"net": {"freeze_encoder": true, "aux_weight": 0}}"#;
        let e = DdqnConfig::from_json_str(frozen_without_loss).expect_err("refused");
        assert!(
            e.to_string()
                .contains("net.freeze_encoder needs net.aux_weight"),
            "{e}"
        );
        for (bad, field) in [
            (
                r#"{"pretrain_holdout": 0.9}"#,
                "pretrain_holdout 0.9 is not a share in [0, 0.5]",
            ),
            (
                r#"{"pretrain_lr_end": 0}"#,
                "pretrain_lr_end 0 is not a share in (0, 1]",
            ),
            (
                r#"{"pretrain_steps": 10, "net": {"freeze_encoder": false}}"#,
                "pretrain_steps 10 needs net.freeze_encoder",
            ),
            (r#"{"pretrain_after": 0}"#, "pretrain_after is 0"),
            (r#"{"cql_weight": -1}"#, "cql_weight -1 is negative"),
            (r#"{"teacher_weight": -1}"#, "teacher_weight -1 is negative"),
            (
                r#"{"net": {"cnn_strides": []}}"#,
                "net.cnn_strides [] must be 1 to 8 strides",
            ),
            (
                r#"{"net": {"cnn_strides": [1, 1, 1, 1, 1, 1, 1, 1, 1]}}"#,
                "must be 1 to 8 strides",
            ),
            (
                r#"{"net": {"cnn_strides": [2, 5]}}"#,
                "net.cnn_strides [2, 5] must be",
            ),
        ] {
            let e = DdqnConfig::from_json_str(bad).expect_err(bad);
            assert!(e.to_string().contains(field), "{bad}: {e}");
        }
        for (bad, field) in [
            (
                r#"{"replay_capacity": 18446744073709551615}"#,
                "replay_capacity 18446744073709551615 is outside 2..=1073741824",
            ),
            (
                r#"{"batch_size": 1000000000000}"#,
                "batch_size 1000000000000 is outside 1..=65536",
            ),
            (r#"{"n_step": 65}"#, "n_step 65 is outside 1..=64"),
            (
                r#"{"augment_shift_px": 9}"#,
                "augment_shift_px 9 is outside 0..=8",
            ),
            (
                r#"{"updates_per_train": 100000}"#,
                "updates_per_train 100000 is outside 0..=1024",
            ),
            (
                r#"{"net": {"hidden": [100000, 50]}}"#,
                "net.hidden [100000, 50] must be at most 16 widths of at most 65536",
            ),
            (
                r#"{"net": {"cnn_max_width": 100000}}"#,
                "net.cnn_max_width 100000 is outside 1..=4096",
            ),
        ] {
            let e = DdqnConfig::from_json_str(bad).expect_err(bad);
            assert!(matches!(&e, RlError::Config(m) if m == field), "{bad}: {e}");
        }
        // A config whose networks alone need more than any machine has, named by its field.
        if machine_memory_bytes().is_some() {
            let wide = format!(r#"{{"net": {{"hidden": {:?}}}}}"#, [65536; 16]);
            let e = DdqnConfig::from_json_str(&wide).expect_err(&wide);
            assert!(
                e.to_string()
                    .contains("net.hidden needs about 2400.0 GiB, above this machine's"),
                "{e}"
            );
        }
        // A run saved before `greedy_net` existed acted with online network 0.
        let saved = DdqnConfig::from_saved_json_str(r#"{"gamma": 0.9}"#).expect("saved");
        assert_eq!(saved.greedy_net, GreedyNet::Online);
        assert!(!saved.net.freeze_encoder && saved.pretrain_steps == 0 && saved.cql_weight == 0.0);
        let default = DdqnConfig::default();
        let again = DdqnConfig::from_saved_json_str(&default.to_json()).expect("saved");
        assert_eq!(again, default);
        assert_eq!(round, DdqnConfig::paper());
    }
}
