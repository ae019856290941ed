//! The paper's DDQN: two online Q-networks, each with its own target network and optimiser,
//! each trained only on the transitions assigned to it.
//!
//! - Assignment rule (`assign_net`): every transition of episode `id` goes to network
//!   `id mod 2`, where `id` counts episodes in the order they start (the driver's counter), so
//!   each network sees whole episodes and half of them whatever the number of environments.
//! - Targets: `y = R + bootstrap · V(s′)` with `bootstrap = γ^k` (0 at termination), `V` the
//!   van Hasselt double-Q value `Q̄_i(s′, argmax Q_i(s′, ·))` by default or the reference's
//!   clipped `max_a min(Q̄_0, Q̄_1)(s′, a)`; both computed by `double_q_targets`.
//! - Loss MSE or Huber on `Q_i(s, a) − y`, plus `aux_weight ·` mean squared error of the
//!   auxiliary state head, summed into one backward pass (the paper, not the reference's two
//!   steps), plus `cql_weight ·` the CQL(H) term on playback transitions.
//! - Image and mixed learners with `pretrain_steps` pre-train the encoder (`pretrain`, called
//!   by the driver) and then fix it: minibatches carry its cached features
//!   (`rl::encoder::FeatureCache`) and the steps train the layers after it.
//! - Target update after each update of network `i`: soft (`θ̄ ← (1−τ)θ̄ + τθ`, on parameters
//!   *and* BatchNorm running statistics) or hard every `hard_update_period` updates.
//! - A training call (`update`) samples both networks' minibatches, takes both steps against
//!   the targets as they stand at its start, then updates the targets: the two steps are
//!   independent, and image-network steps run at once on two threads (same result).
//!
//! BatchNorm: online networks live on the autodiff device and normalise with batch statistics
//! only in their training forward. Acting (`act`, network 0 as the reference) and target
//! forwards run on `.valid()` copies on the inference device, which use running statistics; a
//! target network is built by `.valid()`, which gives it running statistics of its own, so
//! training an online network never moves them (tested).

use std::borrow::Borrow;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use burn::grad_clipping::GradientClippingConfig;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer, SgdConfig};
use burn::store::ModuleRecord;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::RlError;
use super::augment;
use super::backend;
use super::config::{DdqnConfig, GreedyNet, LossKind, OptimizerKind, TargetKind};
use super::encoder::{self, FeatureCache, PretrainShape, PretrainStats};
use super::explore::RngState;
use super::nets::{ImageShape, NetInput, NetKind, QNet, observation_input};
use super::replay::{Batch, ReplayBuffer, StepRecord};
use crate::env::{Observation, Step, derive_seed};
use crate::spec::EnvSpec;

/// The network (0 or 1) that trains on the transitions of episode `episode_id`.
pub fn assign_net(episode_id: u64) -> usize {
    (episode_id % 2) as usize
}

/// Means over the updates of one `update` call (both networks).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Gradient steps taken (0 when no network had data).
    pub updates: u64,
    /// TD loss (MSE or Huber), without the conservative and auxiliary terms.
    pub loss: f64,
    /// Auxiliary state loss (0 without the head).
    pub aux_loss: f64,
    /// Mean and max of Q(s, a) over the sampled batches.
    pub q_mean: f64,
    pub q_max: f64,
}

/// Bootstrap targets `y_b = r_b + bootstrap_b · V_b` from Q-values of s′ (`[B × A]`, row-major).
///
/// `VanHasselt`: `V_b = target_i[b, argmax online_i[b, ·]]` (first maximum on ties), with
/// `q_online` the online network's and `q_target0` its own target's values.
/// `ClippedMin`: `V_b = max_a min(q_target0[b, a], q_target1[b, a])`.
pub fn double_q_targets(
    kind: TargetKind,
    rewards: &[f32],
    bootstraps: &[f32],
    q_online: &[f32],
    q_target0: &[f32],
    q_target1: &[f32],
    n_actions: usize,
) -> Vec<f32> {
    rewards
        .iter()
        .zip(bootstraps)
        .enumerate()
        .map(|(b, (&r, &g))| {
            let row = b * n_actions..(b + 1) * n_actions;
            let v = match kind {
                TargetKind::VanHasselt => {
                    let on = &q_online[row.clone()];
                    let best = on
                        .iter()
                        .enumerate()
                        .fold(0, |best, (a, &q)| if q > on[best] { a } else { best });
                    q_target0[row.start + best]
                }
                TargetKind::ClippedMin => q_target0[row.clone()]
                    .iter()
                    .zip(&q_target1[row])
                    .map(|(&a, &b)| a.min(b))
                    .fold(f32::NEG_INFINITY, f32::max),
            };
            r + g * v
        })
        .collect()
}

/// Mean Huber loss of the TD errors `td` with threshold `delta`: ½·td² inside ±δ,
/// δ·|td| − ½·δ² outside.
pub fn huber_loss(td: Tensor<1>, delta: f64) -> Tensor<1> {
    let a = td.abs();
    let c = a.clone().clamp_max(delta);
    c.clone()
        .square()
        .mul_scalar(0.5)
        .add(a.sub(c).mul_scalar(delta))
        .mean()
}

/// Index of the largest value of each row of `q` (`[B × A]`), first on ties.
pub fn argmax_rows(q: &[f32], n_actions: usize) -> Vec<u32> {
    q.chunks_exact(n_actions.max(1))
        .map(|row| {
            row.iter()
                .enumerate()
                .fold(0usize, |best, (a, &v)| if v > row[best] { a } else { best })
                as u32
        })
        .collect()
}

/// All float tensors of a module (parameters and running statistics), flattened, in visit order.
pub fn module_values<M: Module>(module: &M) -> Vec<f32> {
    struct Collect(Vec<f32>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Ok(v) = param.val().into_data().try_into_vec::<f32>() {
                self.0.extend(v);
            }
        }
    }
    let mut c = Collect(Vec::new());
    module.visit(&mut c);
    c.0
}

/// `target ← (1 − tau)·target + tau·source` on every float tensor, running statistics included;
/// `tau` 1 copies `source` exactly. Both modules must have the same structure; `source` is
/// read in visit order. (`(1 − τ)·θ + τ·θ` is not always `θ` in floats: the learner puts a
/// fixed encoder back after each update. The exact form `θ̄ + τ(θ − θ̄)` was tried: it changes
/// every run's rounding, and the demo's image run, like a new seed, then missed 90% —
/// docs/experiments.md §2.2.)
pub fn polyak_update<M: Module>(target: M, source: &M, tau: f64) -> M {
    struct Collect(Vec<Tensor<1>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let t = param.val();
            let n = t.shape().num_elements();
            self.0.push(t.reshape([n]));
        }
    }
    struct Mix {
        source: std::vec::IntoIter<Tensor<1>>,
        tau: f64,
    }
    impl ModuleMapper for Mix {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let Some(src) = self.source.next() else {
                return param;
            };
            let tau = self.tau;
            param.map(|t| {
                let dims = t.dims();
                let src = src.to_device(&t.device()).reshape(dims);
                if tau >= 1.0 {
                    // A copy, exactly.
                    return src;
                }
                t.mul_scalar(1.0 - tau).add(src.mul_scalar(tau))
            })
        }
    }
    let mut c = Collect(Vec::new());
    source.visit(&mut c);
    target.map(&mut Mix {
        source: c.0.into_iter(),
        tau,
    })
}

#[derive(Debug, Serialize, Deserialize)]
struct LearnerState {
    updates: [u64; 2],
    rng: RngState,
    kind: NetKind,
    state_dim: usize,
    n_actions: usize,
    image: Option<ImageShape>,
    /// The encoder was pre-trained and fixed (`Ddqn::pretrain`); absent in older checkpoints.
    #[serde(default)]
    encoder_fixed: bool,
    /// The encoder was pre-trained (or another run's installed) and goes on learning
    /// (`DdqnConfig::finetune_encoder`); absent in older checkpoints.
    #[serde(default)]
    encoder_finetuned: bool,
}

/// Two online Q-networks, two targets, two optimisers and the replay ring.
pub struct Ddqn {
    config: DdqnConfig,
    kind: NetKind,
    n_actions: usize,
    state_dim: usize,
    image: Option<ImageShape>,
    train_device: Device,
    infer_device: Device,
    online: Vec<QNet>,
    /// `online[i].valid()` as of the last change of `online[i]`.
    online_valid: Vec<QNet>,
    target: Vec<QNet>,
    optim: Vec<ModuleOptimizer>,
    replay: ReplayBuffer,
    /// The second ring of `--mix batch` (RLPD-style): offline (playback) transitions, and the
    /// share of every minibatch drawn from it.
    offline: Option<(ReplayBuffer, f64)>,
    rng: ChaCha8Rng,
    updates: [u64; 2],
    /// The minibatch each network's next step trains on.
    batches: [Batch; 2],
    scratch: Vec<f32>,
    /// State fields that are angles in turns, whose auxiliary error wraps.
    periodic: Vec<bool>,
    /// After `pretrain`: the fixed encoder (inference device) and the features it gave the
    /// observations of the main ring and of the offline ring.
    fixed: Option<FixedEncoder>,
    /// After `pretrain` (or `use_encoder`) with `finetune_encoder`: the encoder is pre-trained
    /// and learns on with Q, so it is neither pre-trained again nor fixed.
    finetuned: bool,
    /// A state-mode network whose Q-values of each transition's state the online networks
    /// also learn (`set_teacher`, weight `teacher_weight`); inference device.
    teacher: Option<QNet>,
}

/// A pre-trained encoder that no longer changes, and its feature caches.
struct FixedEncoder {
    encoder: QNet,
    caches: [FeatureCache; 2],
}

impl FixedEncoder {
    /// The encoder and the cache of ring `which` (0 main, 1 offline).
    fn cache(&mut self, which: usize) -> (&QNet, &mut FeatureCache) {
        (&self.encoder, &mut self.caches[which])
    }
}

/// Fills `out` with the transitions `ts` of `ring`: states, scalars and either the frames
/// (moved by DrQ's random shifts of `shift_px` pixels from `rng`, s and s′ each their own;
/// none drawn at 0) or, with a fixed encoder, the cached features of s and s′.
fn fill(
    ring: &ReplayBuffer,
    fixed: Option<(&QNet, &mut FeatureCache)>,
    ts: &[super::replay::Transition],
    (shift_px, rng): (usize, &mut ChaCha8Rng),
    out: &mut Batch,
    device: &Device,
) -> Result<(), RlError> {
    let Some((encoder, cache)) = fixed else {
        ring.fill_batch_shifted(ts, &mut |n| augment::draw(n, shift_px, rng), out);
        return Ok(());
    };
    ring.fill_scalars(ts, out);
    let s: Vec<u64> = ts.iter().map(|t| t.obs).collect();
    let n: Vec<u64> = ts.iter().map(|t| t.next_obs).collect();
    cache.fill(ring, encoder, &s, &mut out.encoded, device)?;
    cache.fill(ring, encoder, &n, &mut out.next_encoded, device)
}

fn optimizer(config: &DdqnConfig) -> ModuleOptimizer {
    let clip = (config.grad_clip_norm > 0.0)
        .then(|| GradientClippingConfig::Norm(config.grad_clip_norm as f32));
    match config.optimizer {
        OptimizerKind::Adam => AdamConfig::new().with_grad_clipping(clip).init(),
        OptimizerKind::Sgd => SgdConfig::new().with_gradient_clipping(clip).init(),
    }
}

/// Values of a tensor as `f32`s (empty when it holds another type).
fn tensor_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap_or_default()
}

/// What one network's gradient step reads of the learner: its configuration and shapes, the
/// devices, and the `.valid()` copies and targets of both networks (read-only, so the steps of
/// the two networks can run at once).
struct StepContext<'a> {
    config: &'a DdqnConfig,
    kind: NetKind,
    state_dim: usize,
    n_actions: usize,
    image: Option<ImageShape>,
    train_device: &'a Device,
    infer_device: &'a Device,
    online_valid: &'a [QNet],
    target: &'a [QNet],
    /// Batches carry the fixed encoder's features (`Batch::encoded`) instead of frames.
    encoded: bool,
    /// State fields that are angles in turns (`encoder::periodic_fields`).
    periodic: &'a [bool],
    /// The state-mode teacher whose Q-values the step also regresses on (`Ddqn::set_teacher`).
    teacher: Option<&'a QNet>,
}

impl StepContext<'_> {
    /// Network input of `b` batch rows (states `[b × state_dim]`, first-layer patches).
    fn input(&self, states: &[f32], frames: &[f32], b: usize, device: &Device) -> NetInput {
        NetInput {
            state: self.kind.has_state_input().then(|| {
                Tensor::from_data(
                    TensorData::new(states.to_vec(), [b, self.state_dim]),
                    device,
                )
            }),
            image: None,
            patches: self.image.map(|shape| {
                let cols = 9 * shape.channels.max(1);
                let rows = frames.len() / cols;
                Tensor::from_data(TensorData::new(frames.to_vec(), [rows, cols]), device)
            }),
        }
    }

    /// Q-values of `net` for `b` batch rows: from the fixed encoder's features when batches
    /// carry them, else from states and frames.
    fn q(
        &self,
        net: &QNet,
        (states, frames, encoded): (&[f32], &[f32], &[f32]),
        b: usize,
        device: &Device,
    ) -> Result<(Tensor<2>, Option<Tensor<2>>), RlError> {
        if !self.encoded {
            return net.forward(self.input(states, frames, b, device));
        }
        let width = encoded.len() / b.max(1);
        let features = Tensor::from_data(TensorData::new(encoded.to_vec(), [b, width]), device);
        let state = self.kind.has_state_input().then(|| {
            Tensor::from_data(
                TensorData::new(states.to_vec(), [b, self.state_dim]),
                device,
            )
        });
        Ok((net.q_from_encoded(features, state)?, None))
    }

    /// The distillation term: the mean over rows and actions of `(q − Q_T(s))²`, with the
    /// teacher's Q-values of the batch's states (its `.valid()` network, no gradient).
    fn distillation(
        &self,
        teacher: &QNet,
        q: Tensor<2>,
        batch: &Batch,
    ) -> Result<Tensor<1>, RlError> {
        let b = batch.len;
        let states = Tensor::from_data(
            TensorData::new(batch.states.clone(), [b, self.state_dim]),
            self.infer_device,
        );
        let input = NetInput {
            state: Some(states),
            image: None,
            patches: None,
        };
        let (teacher_q, _) = teacher.forward(input)?;
        let teacher_q = Tensor::<2>::from_data(
            TensorData::new(tensor_values(teacher_q), [b, self.n_actions]),
            self.train_device,
        );
        Ok(q.sub(teacher_q).square().mean())
    }

    /// Targets of `batch` for network `net`.
    fn targets(&self, net: usize, batch: &Batch) -> Result<Vec<f32>, RlError> {
        let b = batch.len;
        let next = (
            batch.next_states.as_slice(),
            batch.next_frames.as_slice(),
            batch.next_encoded.as_slice(),
        );
        let device = self.infer_device;
        let (q_online, q_t0, q_t1) = match self.config.target {
            TargetKind::VanHasselt => {
                let (on, _) = self.q(&self.online_valid[net], next, b, device)?;
                let (tg, _) = self.q(&self.target[net], next, b, device)?;
                (tensor_values(on), tensor_values(tg), Vec::new())
            }
            TargetKind::ClippedMin => {
                let (t0, _) = self.q(&self.target[0], next, b, device)?;
                let (t1, _) = self.q(&self.target[1], next, b, device)?;
                (Vec::new(), tensor_values(t0), tensor_values(t1))
            }
        };
        Ok(double_q_targets(
            self.config.target,
            &batch.rewards,
            &batch.bootstraps,
            &q_online,
            &q_t0,
            &q_t1,
            self.n_actions,
        ))
    }

    /// One gradient step of online network `model` (network `net`) on `batch`: targets,
    /// loss, backward and the optimiser step; returns the stepped network.
    fn step(
        &self,
        net: usize,
        batch: &Batch,
        model: QNet,
        optim: &mut ModuleOptimizer,
    ) -> Result<(QNet, UpdateStats), RlError> {
        let y = self.targets(net, batch)?;
        let b = batch.len;
        let device = self.train_device;
        let now = (
            batch.states.as_slice(),
            batch.frames.as_slice(),
            batch.encoded.as_slice(),
        );
        let (q, aux) = self.q(&model, now, b, device)?;
        let actions: Vec<i64> = batch.actions.iter().map(|&a| i64::from(a)).collect();
        let actions = Tensor::<2, Int>::from_data(TensorData::new(actions, [b, 1]), device);
        let q_sa = q.clone().gather(1, actions).reshape([b]);
        let y = Tensor::<1>::from_data(TensorData::new(y, [b]), device);
        let td = q_sa.clone().sub(y);
        let td_loss = match self.config.loss {
            LossKind::Mse => td.square().mean(),
            LossKind::Huber => huber_loss(td, self.config.huber_delta),
        };
        let mut q_loss = td_loss.clone();
        if let Some(teacher) = self.teacher
            && self.config.teacher_weight > 0.0
        {
            let distill = self.distillation(teacher, q.clone(), batch)?;
            q_loss = q_loss.add(distill.mul_scalar(self.config.teacher_weight));
        }
        if self.config.cql_weight > 0.0 && batch.offline.iter().any(|&o| o > 0.0) {
            // logsumexp over actions, shifted by the (constant) row maximum for stability;
            // only offline rows count, averaged over the whole batch.
            let max = q.clone().max_dim(1).detach();
            let lse = q.sub(max.clone()).exp().sum_dim(1).log().add(max);
            let offline =
                Tensor::<1>::from_data(TensorData::new(batch.offline.clone(), [b]), device);
            let conservative = lse.reshape([b]).sub(q_sa.clone()).mul(offline).mean();
            q_loss = q_loss.add(conservative.mul_scalar(self.config.cql_weight));
        }
        let (loss, aux_loss) = match aux {
            Some(pred) => {
                let truth = Tensor::<2>::from_data(
                    TensorData::new(batch.states.clone(), [b, self.state_dim]),
                    device,
                );
                let l = encoder::aux_l2(pred, truth, self.periodic);
                (
                    q_loss
                        .clone()
                        .add(l.clone().mul_scalar(self.config.net.aux_weight)),
                    Some(l),
                )
            }
            None => (q_loss.clone(), None),
        };
        let first = |t: Tensor<1>| {
            f64::from(
                tensor_values(t.inner())
                    .first()
                    .copied()
                    .unwrap_or(f32::NAN),
            )
        };
        let q_values = tensor_values(q_sa.inner());
        let stats = UpdateStats {
            updates: 1,
            loss: first(td_loss),
            aux_loss: aux_loss.map_or(0.0, first),
            q_mean: q_values.iter().map(|&v| f64::from(v)).sum::<f64>() / b.max(1) as f64,
            q_max: q_values
                .iter()
                .copied()
                .fold(f32::NEG_INFINITY, f32::max)
                .into(),
        };
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let model = optim.step(self.config.learning_rate, model, grads);
        Ok((model, stats))
    }
}

impl Ddqn {
    /// A learner for environments of `spec` observed in `kind`; `image_hw` is the (height,
    /// width) of image observations (RGB), needed by image kinds. `seed` fixes the initial
    /// weights and the minibatch sampling. `with_image_shape` takes other channel counts.
    pub fn new(
        config: &DdqnConfig,
        spec: &EnvSpec,
        kind: NetKind,
        image_hw: Option<(usize, usize)>,
        seed: u64,
    ) -> Result<Self, RlError> {
        let image = image_hw.map(|(h, w)| ImageShape {
            channels: 3,
            height_px: h,
            width_px: w,
        });
        Self::with_image_shape(config, spec, kind, image, seed)
    }

    /// `new` for images of any shape (channels × height × width: 3 mono, 6 stereo, 4 mono +
    /// depth; `RunInfo::image_shape` gives a run's).
    pub fn with_image_shape(
        config: &DdqnConfig,
        spec: &EnvSpec,
        kind: NetKind,
        image: Option<ImageShape>,
        seed: u64,
    ) -> Result<Self, RlError> {
        config.validate()?;
        let n_actions = spec.action.n_actions() as usize;
        let state_dim = spec.state_dim as usize;
        let image = match (kind.has_image(), image) {
            (false, _) => None,
            (true, Some(shape)) => Some(shape),
            (true, None) => {
                return Err(RlError::Config(format!(
                    "a {kind:?} learner needs the image size"
                )));
            }
        };
        let train_device = backend::train_device();
        let infer_device = backend::inference_device();
        let mut init = ChaCha8Rng::seed_from_u64(derive_seed(seed, 0x11));
        let mut online = Vec::new();
        for _ in 0..2 {
            online.push(
                QNet::new(
                    kind,
                    &config.net,
                    state_dim,
                    n_actions,
                    image,
                    &mut init,
                    &train_device,
                )?
                .with_q_training_encoder(config.finetune_encoder),
            );
        }
        let online_valid: Vec<QNet> = online.iter().map(Module::valid).collect();
        let target: Vec<QNet> = online.iter().map(Module::valid).collect();
        let mut replay = ReplayBuffer::with_frames(
            config.replay_capacity,
            state_dim,
            image,
            config.gamma,
            config.n_step,
        )?;
        if kind.has_image() {
            replay.set_patch_stride(config.net.cnn_strides.first().copied());
        }
        Ok(Self {
            config: config.clone(),
            kind,
            n_actions,
            state_dim,
            image,
            train_device,
            infer_device,
            online,
            online_valid,
            target,
            optim: vec![optimizer(config), optimizer(config)],
            replay,
            offline: None,
            rng: ChaCha8Rng::seed_from_u64(derive_seed(seed, 0x12)),
            updates: [0, 0],
            batches: [Batch::default(), Batch::default()],
            scratch: Vec::new(),
            periodic: encoder::periodic_fields(&spec.state_names, state_dim),
            fixed: None,
            finetuned: false,
            teacher: None,
        })
    }

    pub fn config(&self) -> &DdqnConfig {
        &self.config
    }

    pub fn kind(&self) -> NetKind {
        self.kind
    }

    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    pub fn replay(&self) -> &ReplayBuffer {
        &self.replay
    }

    pub fn replay_mut(&mut self) -> &mut ReplayBuffer {
        &mut self.replay
    }

    /// Gradient steps taken by each network.
    pub fn updates(&self) -> [u64; 2] {
        self.updates
    }

    /// Online network `i` (autodiff device).
    pub fn online(&self, i: usize) -> &QNet {
        &self.online[i]
    }

    /// Target network `i` (inference device).
    pub fn target(&self, i: usize) -> &QNet {
        &self.target[i]
    }

    /// Network input of observations, on the inference device.
    pub fn observation_input<O: Borrow<Observation>>(
        &mut self,
        obs: &[O],
    ) -> Result<NetInput, RlError> {
        observation_input(
            self.kind,
            self.state_dim,
            self.image,
            self.config.net.cnn_strides.first().copied().unwrap_or(1),
            obs,
            &self.infer_device,
            &mut self.scratch,
        )
    }

    /// Q-values of the greedy policy (`acting_nets`, inference mode: one network's, or the
    /// mean of two), `[B × A]` row-major.
    pub fn q_values<O: Borrow<Observation>>(&mut self, obs: &[O]) -> Result<Vec<f32>, RlError> {
        if obs.is_empty() {
            return Ok(Vec::new());
        }
        let input = self.observation_input(obs)?;
        // A fixed encoder is the same in every network: its features are computed once.
        let q = mean_q(&self.acting_nets(), input, self.encoder_fixed())?;
        q.into_data()
            .try_into_vec::<f32>()
            .map_err(|e| RlError::Observation(format!("{e:?}")))
    }

    /// The network the greedy policy reads (`DdqnConfig::greedy_net`), in inference mode; the
    /// first of the two with `target_mean`.
    pub fn acting_net(&self) -> &QNet {
        self.acting_nets()[0]
    }

    /// The networks whose mean Q-values the greedy policy acts on (`DdqnConfig::greedy_net`),
    /// in inference mode: one, or both targets.
    pub fn acting_nets(&self) -> Vec<&QNet> {
        match self.config.greedy_net {
            GreedyNet::Online => vec![&self.online_valid[0]],
            GreedyNet::Target => vec![&self.target[0]],
            GreedyNet::TargetMean => vec![&self.target[0], &self.target[1]],
        }
    }

    /// Greedy actions of the acting network for a batch of observations, in one forward pass.
    pub fn act<O: Borrow<Observation>>(&mut self, obs: &[O]) -> Result<Vec<u32>, RlError> {
        let q = self.q_values(obs)?;
        Ok(argmax_rows(&q, self.n_actions))
    }

    /// Stores a transition of `stream` (one per environment) from episode `episode_id`, for the
    /// network `assign_net(episode_id)`. `step.action` must be the executed action the
    /// environment reported (`Step::action_index`).
    pub fn add_transition(
        &mut self,
        stream: usize,
        episode_id: u64,
        step: StepRecord<'_>,
    ) -> Result<(), RlError> {
        self.check_action(step.action)?;
        self.replay
            .add_transition(stream, assign_net(episode_id), step)
    }

    /// Refuses an action index outside the action space.
    fn check_action(&self, action: u32) -> Result<(), RlError> {
        if action as usize >= self.n_actions {
            return Err(RlError::Observation(format!(
                "action {action} is outside 0..{}",
                self.n_actions
            )));
        }
        Ok(())
    }

    /// Switches to fixed-ratio minibatches (`--mix batch`, as RLPD): a second replay ring of
    /// the same capacity takes the transitions given to `add_offline_transition`, and every
    /// minibatch draws `round(share · batch_size)` of its transitions from it and the rest
    /// from the main ring (all from whichever ring is the only one holding transitions of the
    /// network). The offline ring is not part of checkpoints.
    pub fn enable_offline_buffer(&mut self, share: f64) -> Result<(), RlError> {
        if !(0.0..=1.0).contains(&share) {
            return Err(RlError::Config(format!(
                "offline batch share {share} is not in [0, 1]"
            )));
        }
        let mut ring = ReplayBuffer::with_frames(
            self.config.replay_capacity,
            self.state_dim,
            self.image,
            self.config.gamma,
            self.config.n_step,
        )?;
        if self.kind.has_image() {
            ring.set_patch_stride(self.config.net.cnn_strides.first().copied());
        }
        self.offline = Some((ring, share));
        Ok(())
    }

    /// The offline ring of `--mix batch`, if enabled.
    pub fn offline_replay(&self) -> Option<&ReplayBuffer> {
        self.offline.as_ref().map(|(r, _)| r)
    }

    /// `add_transition` of the step `obs → step` an environment reported (its executed action,
    /// reward, next observation and end flags). `offline`: a step the learner did not act in
    /// (playback), which goes to the offline ring when there is one
    /// (`add_offline_transition`) and carries the conservative term (`cql_weight`).
    pub fn add_step(
        &mut self,
        stream: usize,
        episode_id: u64,
        obs: &Observation,
        step: &Step,
        offline: bool,
    ) -> Result<(), RlError> {
        let record = StepRecord::of(obs, step);
        if offline {
            self.add_offline_transition(stream, episode_id, record)
        } else {
            self.add_transition(stream, episode_id, record)
        }
    }

    /// `add_transition` of an offline (playback) transition: into the offline ring
    /// (`enable_offline_buffer`), or else into the main ring; either way marked
    /// `Transition::offline`.
    pub fn add_offline_transition(
        &mut self,
        stream: usize,
        episode_id: u64,
        step: StepRecord<'_>,
    ) -> Result<(), RlError> {
        self.check_action(step.action)?;
        let ring = match self.offline.as_mut() {
            Some((ring, _)) => ring,
            None => &mut self.replay,
        };
        ring.set_stream_offline(stream, true);
        ring.add_transition(stream, assign_net(episode_id), step)
    }

    /// Samples network `net`'s minibatch into `self.batches[net]`; `false` when it has no
    /// data.
    fn sample_batch(&mut self, net: usize) -> Result<bool, RlError> {
        let size = self.config.batch_size;
        let mut batch = std::mem::take(&mut self.batches[net]);
        let device = &self.infer_device;
        let mut fixed = self.fixed.as_mut();
        let shift_px = self.config.augment_shift_px;
        let filled = match self.offline.as_mut() {
            None => match self.replay.sample(net, size, &mut self.rng) {
                Some(ts) => {
                    fill(
                        &self.replay,
                        fixed.map(|f| f.cache(0)),
                        &ts,
                        (shift_px, &mut self.rng),
                        &mut batch,
                        device,
                    )?;
                    true
                }
                None => false,
            },
            Some((offline, share)) => {
                let off_n = ((*share * size as f64).round() as usize).min(size);
                let has_off = offline.len(net) > 0;
                let has_on = self.replay.len(net) > 0;
                let (off_n, on_n) = match (has_off, has_on) {
                    (false, false) => (0, 0),
                    (true, false) => (size, 0),
                    (false, true) => (0, size),
                    (true, true) => (off_n, size - off_n),
                };
                let off = (off_n > 0)
                    .then(|| offline.sample(net, off_n, &mut self.rng))
                    .flatten();
                let on = (on_n > 0)
                    .then(|| self.replay.sample(net, on_n, &mut self.rng))
                    .flatten();
                let any = off.is_some() || on.is_some();
                let mut first = true;
                for (ring, ts, which) in [(&*offline, off, 1), (&self.replay, on, 0)] {
                    let Some(ts) = ts else { continue };
                    let cache = fixed.as_mut().map(|f| f.cache(which));
                    let shifts = (shift_px, &mut self.rng);
                    if first {
                        fill(ring, cache, &ts, shifts, &mut batch, device)?;
                        first = false;
                    } else {
                        let mut second = Batch::default();
                        fill(ring, cache, &ts, shifts, &mut second, device)?;
                        batch.append(&second);
                    }
                }
                any
            }
        };
        self.batches[net] = batch;
        Ok(filled)
    }

    /// Whether the encoder is still to be pre-trained: an image or mixed learner with
    /// `pretrain_steps > 0` that has no pre-trained encoder yet.
    pub fn needs_pretraining(&self) -> bool {
        self.kind.has_image() && self.config.pretrain_steps > 0 && !self.encoder_pretrained()
    }

    /// Whether the encoder is pre-trained and fixed (Q-learning runs on cached features).
    pub fn encoder_fixed(&self) -> bool {
        self.fixed.is_some()
    }

    /// Whether the encoder is pre-trained (or another run's), fixed or fine-tuned.
    pub fn encoder_pretrained(&self) -> bool {
        self.fixed.is_some() || self.finetuned
    }

    /// Pre-trains online network 0's encoder and auxiliary head on the auxiliary loss alone
    /// (`pretrain_steps` minibatches of the observations of the ring and of the offline ring),
    /// copies them into the other online network and both targets, and fixes the encoder: from
    /// now on minibatches carry cached features and the updates train the layers after the
    /// encoder only. With `finetune_encoder` the encoder is not fixed: the updates go on
    /// training it, from the Q loss too. `None` when `stop` was set before it finished: the
    /// learner is then as it was before (its random stream included), so pre-training can be
    /// made again from the start, as if it had never begun.
    pub fn pretrain(&mut self, stop: &AtomicBool) -> Result<Option<PretrainStats>, RlError> {
        let (Some(image), Some(width)) = (self.image, self.online[0].encoded_width()) else {
            return Err(RlError::Config(
                "pre-training needs an image network with a frozen encoder".into(),
            ));
        };
        let shape = PretrainShape {
            state_dim: self.state_dim,
            image,
            periodic: self.periodic.clone(),
        };
        let settings = encoder::PretrainSettings {
            steps: self.config.pretrain_steps,
            batch_size: self.config.batch_size,
            learning_rate: self.config.learning_rate,
            halves: self.config.pretrain_halves,
            holdout: self.config.pretrain_holdout,
            lr_end: self.config.pretrain_lr_end,
            shift_px: self.config.augment_shift_px,
        };
        let mut rings = vec![&self.replay];
        rings.extend(self.offline.as_ref().map(|(ring, _)| ring));
        let rng_before = self.rng.clone();
        let Some((model, stats)) = encoder::pretrain(
            self.online[0].clone(),
            &rings,
            &shape,
            settings,
            &mut self.rng,
            &self.train_device,
            stop,
        )?
        else {
            self.rng = rng_before;
            return Ok(None);
        };
        self.online[0] = model;
        self.online_valid[0] = self.online[0].valid();
        let source = self.online_valid[0].clone();
        self.install_encoder(&source, 1, width);
        Ok(Some(stats))
    }

    /// Installs the encoder and auxiliary head of `source` — another run's pre-trained, fixed
    /// encoder (`policy::load_encoder`) — in all four networks and fixes it, in place of
    /// `pretrain`: Q-learning then runs on its features from the first update. Refuses a
    /// learner without a frozen encoder, one whose encoder is fixed already, and a source of
    /// another encoder width.
    pub fn use_encoder(&mut self, source: &QNet) -> Result<(), RlError> {
        let Some(width) = self.online[0].encoded_width() else {
            return Err(RlError::Config(
                "a pre-trained encoder needs an image or mixed network with a frozen encoder \
                 (net.freeze_encoder)"
                    .into(),
            ));
        };
        if self.encoder_pretrained() {
            return Err(RlError::Config("the encoder is pre-trained already".into()));
        }
        if source.kind() != self.kind || source.encoded_width() != Some(width) {
            return Err(RlError::Config(format!(
                "the pre-trained encoder is a {:?} network's of width {:?}; this learner is a \
                 {:?} network with an encoder of width {width}",
                source.kind(),
                source.encoded_width(),
                self.kind
            )));
        }
        self.install_encoder(source, 0, width);
        Ok(())
    }

    /// Copies the encoder and auxiliary head of `source` into the online networks from
    /// `first_online` on and into both targets, then fixes it, or with `finetune_encoder` leaves
    /// it to learn on (`pretrain` trained online network 0's in place; `use_encoder` brings
    /// another run's).
    fn install_encoder(&mut self, source: &QNet, first_online: usize, width: usize) {
        for i in first_online..self.online.len() {
            self.online[i] = self.online[i].clone().with_encoder_of(source);
            self.online_valid[i] = self.online[i].valid();
        }
        for t in &mut self.target {
            *t = t.clone().with_encoder_of(source);
        }
        if self.config.finetune_encoder {
            self.finetuned = true;
        } else {
            self.fix_encoder(width);
        }
    }

    /// Fixes the encoder of online network 0 (the same in all four networks) with empty caches.
    fn fix_encoder(&mut self, width: usize) {
        self.fixed = Some(FixedEncoder {
            encoder: self.online_valid[0].clone(),
            caches: [FeatureCache::new(width), FeatureCache::new(width)],
        });
    }

    /// What a gradient step reads, borrowed from `self`, and the parts it changes: the
    /// optimisers, the sampled batches and the online networks, apart so that the steps of
    /// the two networks can run at once.
    fn split(
        &mut self,
    ) -> (
        StepContext<'_>,
        &mut [ModuleOptimizer],
        &[Batch; 2],
        &[QNet],
    ) {
        (
            StepContext {
                config: &self.config,
                kind: self.kind,
                state_dim: self.state_dim,
                n_actions: self.n_actions,
                image: self.image,
                train_device: &self.train_device,
                infer_device: &self.infer_device,
                online_valid: &self.online_valid,
                target: &self.target,
                encoded: self.fixed.is_some(),
                periodic: &self.periodic,
                teacher: self.teacher.as_ref(),
            },
            &mut self.optim,
            &self.batches,
            &self.online,
        )
    }

    /// Installs `model` as online network `net` after one of its gradient steps: its
    /// `.valid()` copy, the update counter and the target update.
    fn finish_step(&mut self, net: usize, model: QNet) {
        self.online_valid[net] = model.valid();
        self.online[net] = model;
        self.updates[net] += 1;
        if self.config.hard_update_period > 0 {
            if self.updates[net] % self.config.hard_update_period == 0 {
                self.target[net] = self.online[net].valid();
            }
        } else {
            let target = self.target[net].clone();
            self.target[net] = polyak_update(target, &self.online_valid[net], self.config.tau);
            if let Some(fixed) = &self.fixed {
                self.target[net] = self.target[net].clone().with_encoder_of(&fixed.encoder);
            }
        }
    }

    /// Gives the learner a state-mode teacher (a network on the inference device for this
    /// learner's spec, as `policy::load_teacher` returns it): every gradient step then adds
    /// `teacher_weight` times the squared distance of the online Q-values to the teacher's
    /// Q-values of the same transitions' states. Refuses a teacher that does not read states
    /// alone.
    pub fn set_teacher(&mut self, teacher: QNet) -> Result<(), RlError> {
        if teacher.kind() != NetKind::State {
            return Err(RlError::Config(format!(
                "the teacher is a {:?} network; it must be a state-mode one",
                teacher.kind()
            )));
        }
        self.teacher = Some(teacher);
        Ok(())
    }

    /// One gradient step of network `net` on a fresh minibatch of its own transitions; `None`
    /// when it has none yet.
    pub fn update_net(&mut self, net: usize) -> Result<Option<UpdateStats>, RlError> {
        if !self.sample_batch(net)? {
            return Ok(None);
        }
        let (ctx, optim, batches, online) = self.split();
        let (model, stats) = ctx.step(net, &batches[net], online[net].clone(), &mut optim[net])?;
        self.finish_step(net, model);
        Ok(Some(stats))
    }

    /// `updates_per_train` gradient steps of each network (those with data), averaged.
    ///
    /// Each round samples both minibatches (network 0's first, from the one sampling stream),
    /// then takes both steps against the target networks as they were at the round's start,
    /// and only then updates the targets. The steps are independent, so for image networks
    /// they run at once on two threads (Flex keeps about one core busy per step; see
    /// `benches/conv.rs`, group `pair`); a state-network step (~0.5 ms) is too short for the
    /// hand-off to pay, so those run in turn. Either way the result is the same.
    pub fn update(&mut self) -> Result<UpdateStats, RlError> {
        let mut sum = UpdateStats {
            q_max: f64::NEG_INFINITY,
            ..UpdateStats::default()
        };
        // A fixed encoder leaves fully connected steps, too short for the hand-off to pay.
        let parallel = self.kind.has_image() && self.fixed.is_none();
        for _ in 0..self.config.updates_per_train {
            let has = [self.sample_batch(0)?, self.sample_batch(1)?];
            let (ctx, optim, batches, online) = self.split();
            let (optim0, optim1) = optim.split_at_mut(1);
            let step = |net: usize, optim: &mut ModuleOptimizer| {
                has[net].then(|| ctx.step(net, &batches[net], online[net].clone(), optim))
            };
            let (first, second) = if parallel {
                rayon::join(|| step(0, &mut optim0[0]), || step(1, &mut optim1[0]))
            } else {
                (step(0, &mut optim0[0]), step(1, &mut optim1[0]))
            };
            for (net, result) in [(0, first), (1, second)] {
                let Some(result) = result else { continue };
                let (model, s) = result?;
                self.finish_step(net, model);
                sum.updates += 1;
                sum.loss += s.loss;
                sum.aux_loss += s.aux_loss;
                sum.q_mean += s.q_mean;
                sum.q_max = sum.q_max.max(s.q_max);
            }
        }
        if sum.updates == 0 {
            return Ok(UpdateStats::default());
        }
        let n = sum.updates as f64;
        Ok(UpdateStats {
            loss: sum.loss / n,
            aux_loss: sum.aux_loss / n,
            q_mean: sum.q_mean / n,
            ..sum
        })
    }

    /// Writes the acting networks (`acting_nets`) alone into `dir`, as `q0.bpk` (and `q1.bpk`
    /// with `target_mean`), burnpack files.
    pub fn save_acting_nets(&self, dir: &Path) -> Result<(), RlError> {
        for (i, net) in self.acting_nets().into_iter().enumerate() {
            let path = dir.join(format!("q{i}.bpk"));
            net.clone()
                .into_record()
                .save(&path)
                .map_err(|e| RlError::Record {
                    path: path.clone(),
                    message: e.to_string(),
                })?;
        }
        Ok(())
    }

    /// Writes networks, targets, optimiser states, the sampling stream and (when the config
    /// says so) the replay ring into `dir`.
    pub fn save(&self, dir: &Path) -> Result<(), RlError> {
        std::fs::create_dir_all(dir).map_err(|e| RlError::io(dir, e))?;
        let rec = |path: &Path, e: burn::store::RecordError| RlError::Record {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        for i in 0..2 {
            let p = dir.join(format!("q{i}.bpk"));
            self.online[i]
                .valid()
                .into_record()
                .save(&p)
                .map_err(|e| rec(&p, e))?;
            let p = dir.join(format!("target{i}.bpk"));
            self.target[i]
                .clone()
                .into_record()
                .save(&p)
                .map_err(|e| rec(&p, e))?;
            let p = dir.join(format!("optim{i}.bpk"));
            self.optim[i].save(&p).map_err(|e| rec(&p, e))?;
        }
        if self.config.checkpoint_replay {
            self.replay.save(&dir.join("replay.bin"))?;
        }
        let state = LearnerState {
            updates: self.updates,
            rng: RngState::of(&self.rng),
            kind: self.kind,
            state_dim: self.state_dim,
            n_actions: self.n_actions,
            image: self.image,
            encoder_fixed: self.fixed.is_some(),
            encoder_finetuned: self.finetuned,
        };
        let p = dir.join("learner.json");
        let json = serde_json::to_string_pretty(&state).map_err(|e| RlError::Format {
            path: p.clone(),
            message: e.to_string(),
        })?;
        std::fs::write(&p, json).map_err(|e| RlError::io(&p, e))
    }

    /// A learner restored from `dir` (written by `save`) with the same config and spec.
    pub fn load(
        dir: &Path,
        config: &DdqnConfig,
        spec: &EnvSpec,
        kind: NetKind,
        image: Option<ImageShape>,
    ) -> Result<Self, RlError> {
        let (p, state) = read_learner_state(dir)?;
        let mut me = Self::with_image_shape(config, spec, kind, image, 0)?;
        if state.kind != kind
            || state.state_dim != me.state_dim
            || state.n_actions != me.n_actions
            || state.image != me.image
        {
            return Err(RlError::Format {
                path: p,
                message: format!(
                    "checkpoint is a {:?} network for {} states, {} actions, images {:?}; asked for {kind:?}, {}, {}, {:?}",
                    state.kind,
                    state.state_dim,
                    state.n_actions,
                    state.image,
                    me.state_dim,
                    me.n_actions,
                    me.image
                ),
            });
        }
        let rec = |path: &Path, e: burn::store::RecordError| RlError::Record {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        for i in 0..2 {
            let p = dir.join(format!("q{i}.bpk"));
            let record = ModuleRecord::load(&p).map_err(|e| rec(&p, e))?;
            me.online[i] = me.online[i]
                .clone()
                .try_load_record(record)
                .map_err(|e| rec(&p, e))?;
            me.online_valid[i] = me.online[i].valid();
            let p = dir.join(format!("target{i}.bpk"));
            let record = ModuleRecord::load(&p).map_err(|e| rec(&p, e))?;
            me.target[i] = me.target[i]
                .clone()
                .try_load_record(record)
                .map_err(|e| rec(&p, e))?;
            let p = dir.join(format!("optim{i}.bpk"));
            me.optim[i] = optimizer(config).load(&p).map_err(|e| rec(&p, e))?;
        }
        let rp = dir.join("replay.bin");
        if config.checkpoint_replay && rp.exists() {
            me.replay = ReplayBuffer::load(&rp)?;
            if kind.has_image() {
                me.replay
                    .set_patch_stride(config.net.cnn_strides.first().copied());
            }
        }
        me.rng = state.rng.restore().ok_or_else(|| RlError::Format {
            path: p.clone(),
            message: "bad RNG state".into(),
        })?;
        me.updates = state.updates;
        if state.encoder_fixed {
            let width = me.online[0]
                .encoded_width()
                .ok_or_else(|| RlError::Format {
                    path: p.clone(),
                    message: "checkpoint has a fixed encoder, the config no frozen one".into(),
                })?;
            me.fix_encoder(width);
        }
        me.finetuned = state.encoder_finetuned;
        Ok(me)
    }
}

/// Whether the learner saved in checkpoint directory `dir` had its encoder pre-trained and
/// fixed (its `learner.json`).
pub fn checkpoint_encoder_fixed(dir: &Path) -> Result<bool, RlError> {
    Ok(read_learner_state(dir)?.1.encoder_fixed)
}

/// The path and contents of checkpoint directory `dir`'s `learner.json`.
fn read_learner_state(dir: &Path) -> Result<(PathBuf, LearnerState), RlError> {
    let p = dir.join("learner.json");
    let text = std::fs::read_to_string(&p).map_err(|e| RlError::io(&p, e))?;
    let state = serde_json::from_str(&text).map_err(|e| RlError::Format {
        path: p.clone(),
        message: e.to_string(),
    })?;
    Ok((p, state))
}

/// The mean Q-values `[B, |A|]` of `nets` (one or more networks of one structure) on `input`;
/// with `shared_encoder` (a fixed encoder, the same in every network) the image features are
/// computed once, by the first.
pub fn mean_q(nets: &[&QNet], input: NetInput, shared_encoder: bool) -> Result<Tensor<2>, RlError> {
    let Some((first, rest)) = nets.split_first() else {
        return Err(RlError::Config("no acting network".into()));
    };
    if rest.is_empty() {
        return Ok(first.forward(input)?.0);
    }
    let n = nets.len() as f64;
    if shared_encoder && first.encoded_width().is_some() {
        let state = input.state.clone();
        let encoded = first.encode(input)?;
        let mut sum = first.q_from_encoded(encoded.clone(), state.clone())?;
        for net in rest {
            sum = sum.add(net.q_from_encoded(encoded.clone(), state.clone())?);
        }
        return Ok(sum.div_scalar(n));
    }
    let mut sum = first.forward(input.clone())?.0;
    for net in rest {
        sum = sum.add(net.forward(input.clone())?.0);
    }
    Ok(sum.div_scalar(n))
}

/// Loads the acting network `file` (`q0.bpk`, or `target0.bpk` of a checkpoint whose greedy
/// net is the target) of a run's directory, on the inference device (for acting), building its
/// structure from `config`, the spec and the image shape.
pub fn load_acting_net(
    dir: &Path,
    file: &str,
    config: &DdqnConfig,
    spec: &EnvSpec,
    kind: NetKind,
    image: Option<ImageShape>,
) -> Result<QNet, RlError> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let device = backend::inference_device();
    let net = QNet::new(
        kind,
        &config.net,
        spec.state_dim as usize,
        spec.action.n_actions() as usize,
        image,
        &mut rng,
        &device,
    )?;
    let p = dir.join(file);
    let record = ModuleRecord::load(&p).map_err(|e| RlError::Record {
        path: p.clone(),
        message: e.to_string(),
    })?;
    net.try_load_record(record).map_err(|e| RlError::Record {
        path: p,
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn double_q_targets_match_hand_computation() {
        // Two samples, three actions.
        let rewards = [1.0, -0.5];
        let bootstraps = [0.9, 0.0];
        let online = [0.1, 0.7, 0.3, /**/ 2.0, 1.0, 2.0];
        let t0 = [5.0, -1.0, 4.0, /**/ 3.0, 9.0, 1.0];
        let t1 = [4.0, 6.0, 4.5, /**/ 3.0, 8.0, 2.0];
        // van Hasselt: sample 0 picks action 1 (online), valued -1 by target 0: 1 + 0.9·(−1).
        // Sample 1 is terminal: just its reward.
        let y = double_q_targets(
            TargetKind::VanHasselt,
            &rewards,
            &bootstraps,
            &online,
            &t0,
            &t1,
            3,
        );
        assert_eq!(y, vec![1.0 + 0.9 * -1.0, -0.5]);
        // Clipped: min per action (4, −1, 4) → max 4: 1 + 0.9·4.
        let y = double_q_targets(
            TargetKind::ClippedMin,
            &rewards,
            &[0.9, 0.5],
            &online,
            &t0,
            &t1,
            3,
        );
        assert_eq!(y, vec![1.0 + 0.9 * 4.0, -0.5 + 0.5 * 8.0]);
        // Ties go to the first maximum.
        assert_eq!(argmax_rows(&[1.0, 3.0, 3.0, 0.0, 0.0, 0.0], 3), vec![1, 0]);
    }

    /// A step in mid-episode: action 0, `reward`, no end.
    fn mid_step<'a>(obs: &'a Observation, reward: f64, next: &'a Observation) -> StepRecord<'a> {
        StepRecord {
            obs,
            action: 0,
            reward,
            next_obs: next,
            terminated: false,
            truncated: false,
        }
    }

    #[test]
    fn batch_mix_draws_the_offline_share_of_every_minibatch() {
        let spec = EnvSpec {
            name: "test:mix".into(),
            version: 1,
            state_dim: 2,
            state_names: vec![],
            action: crate::spec::ActionSpec {
                dims: vec![crate::spec::ActionDim {
                    name: "a".into(),
                    bins: 3,
                    low: -1.0,
                    high: 1.0,
                }],
            },
            control_period_ns: 1,
            max_steps: 10,
            sim_state_fields: vec![],
        };
        // One-step transitions, so that a transition's reward tells its ring.
        let config = DdqnConfig::new().with_batch_size(32).with_n_step(1);
        let mut learner = Ddqn::new(&config, &spec, NetKind::State, None, 3).unwrap();
        learner.enable_offline_buffer(0.75).unwrap();
        let obs = |k: usize| Observation {
            state: vec![k as f32, 0.0],
            image: None,
        };
        // Offline transitions carry reward 1, online ones reward 0; all go to network 0
        // (even episode id), 100 of each kind.
        for k in 0..100 {
            learner
                .add_offline_transition(0, 0, mid_step(&obs(k), 1.0, &obs(k + 1)))
                .unwrap();
            learner
                .add_transition(1, 0, mid_step(&obs(k), 0.0, &obs(k + 1)))
                .unwrap();
        }
        assert_eq!(learner.offline_replay().map(|r| r.len(0)), Some(100));
        for _ in 0..5 {
            assert!(learner.sample_batch(0).unwrap());
            let offline = learner.batches[0]
                .rewards
                .iter()
                .filter(|&&r| r == 1.0)
                .count();
            assert_eq!(learner.batches[0].len, 32);
            assert_eq!(offline, 24, "round(0.75 · 32) from the offline ring");
        }
        // Network 1 has no transitions in either ring.
        assert!(!learner.sample_batch(1).unwrap());
        // Without online data the whole batch comes from the offline ring.
        let mut only_offline = Ddqn::new(&config, &spec, NetKind::State, None, 3).unwrap();
        only_offline.enable_offline_buffer(0.25).unwrap();
        for k in 0..10 {
            only_offline
                .add_offline_transition(0, 0, mid_step(&obs(k), 1.0, &obs(k + 1)))
                .unwrap();
        }
        assert!(only_offline.sample_batch(0).unwrap());
        assert!(only_offline.batches[0].rewards.iter().all(|&r| r == 1.0));
        assert!(only_offline.update().unwrap().updates > 0);
    }

    #[test]
    fn huber_loss_is_quadratic_inside_and_linear_outside() {
        let device = backend::train_device();
        let errors = [-3.0f32, -1.0, -0.25, 0.0, 0.5, 1.0, 2.5];
        let delta = 1.0f64;
        let td =
            Tensor::<1>::from_data(TensorData::new(errors.to_vec(), [7]), &device).require_grad();
        let loss = huber_loss(td.clone(), delta);
        let grads = loss.backward();
        let value = f64::from(tensor_values(loss.inner())[0]);
        let expect: f64 = errors
            .iter()
            .map(|&e| {
                let e = f64::from(e);
                if e.abs() <= delta {
                    0.5 * e * e
                } else {
                    delta * e.abs() - 0.5 * delta * delta
                }
            })
            .sum::<f64>()
            / 7.0;
        assert!((value - expect).abs() < 1e-6, "{value} vs {expect}");
        let grad = tensor_values(td.grad(&grads).expect("gradient"));
        let want: Vec<f32> = errors.iter().map(|e| e.clamp(-1.0, 1.0) / 7.0).collect();
        for (g, w) in grad.iter().zip(&want) {
            assert!((g - w).abs() < 1e-6, "{grad:?} vs {want:?}");
        }
    }

    #[test]
    fn episodes_alternate_between_networks() {
        assert_eq!(
            (0..6).map(assign_net).collect::<Vec<_>>(),
            vec![0, 1, 0, 1, 0, 1]
        );
    }
}
