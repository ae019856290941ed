//! A pre-trained, fixed image encoder and the features it caches (`DdqnConfig::pretrain_steps`).
//!
//! Every stored observation carries its simulator state, so the image encoder of a network with a
//! frozen encoder (`NetConfig::freeze_encoder`: the CNN and the block after it, read by the
//! auxiliary head) can be trained on the auxiliary state loss alone before any Q-learning:
//! `pretrain` does that over observations drawn from the replay ring (with `pretrain_halves`, each
//! minibatch as two halves at once on two cores, their gradients summed). The learner copies the
//! encoder into all four networks and never changes it again, so an observation's features are a
//! function of its frame alone: `FeatureCache` computes them once per observation the minibatches
//! draw (in batches, on the inference device) and keeps them beside the ring, slot for slot, until
//! the ring overwrites the observation. Q-learning then runs the networks after the encoder only
//! (`QNet::q_from_encoded`), at the cost of a fully connected network.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::RlError;
use super::augment::{self, Shift};
use super::nets::{ImageShape, NetInput, QNet};
use super::replay::ReplayBuffer;

/// Observations encoded per forward pass when filling the cache.
const ENCODE_CHUNK: usize = 256;

/// What pre-training did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PretrainStats {
    /// Minibatch updates made.
    pub steps: u64,
    /// Observations the minibatches were drawn from (the rings' observations less those held
    /// out).
    pub observations: usize,
    /// Mean auxiliary L2 loss (state units) over the first and the last tenth of the updates.
    pub aux_loss_first: f64,
    pub aux_loss_last: f64,
    /// Root-mean-square error of each state field over the last tenth (state units; angles
    /// wrapped as in `aux_l2`).
    pub aux_rms_last: Vec<f64>,
    /// Observations held out (`DdqnConfig::pretrain_holdout`: the newest of each ring), and
    /// each field's RMS error on them after the last update (empty when none were).
    pub holdout_observations: usize,
    pub holdout_rms: Vec<f64>,
    pub wall_s: f64,
}

/// How long and how `pretrain` trains.
#[derive(Debug, Clone, Copy)]
pub struct PretrainSettings {
    pub steps: u64,
    pub batch_size: usize,
    pub learning_rate: f64,
    /// Each minibatch as two halves at once (`DdqnConfig::pretrain_halves`).
    pub halves: bool,
    /// The newest share of each ring's observations, measured but not trained on.
    pub holdout: f64,
    /// The learning rate at the last update as a share of `learning_rate` (cosine; 1:
    /// constant).
    pub lr_end: f64,
    /// DrQ's random shift of every frame, in pixels (`DdqnConfig::augment_shift_px`; 0: off).
    pub shift_px: usize,
}

impl PretrainSettings {
    /// The learning rate of update `step`: a cosine from `learning_rate` at step 0 to
    /// `learning_rate · lr_end` at the last one, exactly `learning_rate` when `lr_end` is 1.
    pub fn learning_rate_at(&self, step: u64) -> f64 {
        if self.lr_end >= 1.0 {
            return self.learning_rate;
        }
        let progress = step as f64 / self.steps.saturating_sub(1).max(1) as f64;
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos());
        self.learning_rate * (self.lr_end + (1.0 - self.lr_end) * cosine)
    }
}

/// Shapes of the network being pre-trained.
pub struct PretrainShape {
    pub state_dim: usize,
    pub image: ImageShape,
    /// Which state fields are angles in turns (`periodic_fields`).
    pub periodic: Vec<bool>,
}

/// Which fields of a state vector are angles in turns — named `…_turns`, as units are in this
/// crate — whose auxiliary error is taken modulo one turn (`aux_l2`).
pub fn periodic_fields(state_names: &[String], state_dim: usize) -> Vec<bool> {
    (0..state_dim)
        .map(|i| state_names.get(i).is_some_and(|n| n.ends_with("_turns")))
        .collect()
}

/// Mean squared error of a state prediction `[B, D]` against the truth, with the error of each
/// periodic field (`periodic[i]`, angles in turns) wrapped into [−½, ½] turn: heading 0.99 and
/// −0.01 look the same in a frame, and an unwrapped target would ask the network to tell them
/// apart. (Rounding has no gradient, so the wrapped error's gradient is the plain one.)
pub fn aux_l2(pred: Tensor<2>, truth: Tensor<2>, periodic: &[bool]) -> Tensor<1> {
    let diff = pred.sub(truth);
    if !periodic.iter().any(|&p| p) {
        return diff.square().mean();
    }
    let device = diff.device();
    let mask: Vec<f32> = periodic
        .iter()
        .map(|&p| if p { 1.0 } else { 0.0 })
        .collect();
    let mask = Tensor::<2>::from_data(TensorData::new(mask, [1, periodic.len()]), &device);
    let turns = diff.clone().round().mul(mask);
    diff.sub(turns).square().mean()
}

/// Trains `model`'s encoder and auxiliary head (online network, autodiff device) on the
/// auxiliary loss alone for `steps` minibatches of `batch_size` observations drawn from
/// `rings` with `rng`, with a fresh Adam at `settings.learning_rate_at` each update; returns
/// the trained network, or `None` when `stop` was set before the last update (a stopped run:
/// the network is dropped, and `rng` is left part-way).
pub fn pretrain(
    mut model: QNet,
    rings: &[&ReplayBuffer],
    shape: &PretrainShape,
    settings: PretrainSettings,
    rng: &mut ChaCha8Rng,
    device: &Device,
    stop: &AtomicBool,
) -> Result<Option<(QNet, PretrainStats)>, RlError> {
    let PretrainSettings {
        steps,
        batch_size,
        halves,
        holdout,
        ..
    } = settings;
    let start = Instant::now();
    let mut optim: ModuleOptimizer = AdamConfig::new().init();
    let tenth = (steps / 10).max(1);
    let (mut first, mut last) = (0.0, 0.0);
    let mut field_sq = vec![(0.0, 0usize); shape.state_dim];
    // The newest `holdout` share of each ring is left out of training (measured at the end);
    // `held` is what the minibatches draw from.
    let all: Vec<usize> = rings.iter().map(|r| r.observations()).collect();
    let held: Vec<usize> = all
        .iter()
        .map(|&n| n - (n as f64 * holdout).floor() as usize)
        .collect();
    let total = held.iter().sum::<usize>();
    if total == 0 {
        return Err(RlError::Config(
            "pre-training needs observations in the replay ring".into(),
        ));
    }
    tracing::info!(
        "pre-training the encoder: {steps} updates over {total} observations (Ctrl-C stops the run)"
    );
    for step in 0..steps {
        if stop.load(Ordering::Relaxed) {
            tracing::info!("pre-training stopped after {step} of {steps} updates");
            return Ok(None);
        }
        if step > 0 && step.is_multiple_of(tenth) {
            tracing::info!(
                "pre-training: {step} of {steps} updates, {:.0} s",
                start.elapsed().as_secs_f64()
            );
        }
        // Each minibatch from one ring, drawn in proportion to the observations it holds
        // (`--mix batch` keeps playback in a ring of its own).
        // (One ring with observations: no draw, so a run without one is unchanged.)
        let mut pick = if held.iter().filter(|&&n| n > 0).count() > 1 {
            rng.random_range(0..total)
        } else {
            held.iter()
                .position(|&n| n > 0)
                .map_or(0, |i| held[..i].iter().sum())
        };
        let ring_index = held
            .iter()
            .position(|&n| {
                let here = pick < n;
                pick = pick.saturating_sub(n);
                here
            })
            .unwrap_or(0);
        let ring = rings[ring_index];
        let seqs = ring.sample_oldest_observations(batch_size, held[ring_index], rng);
        // Drawn here, before the halves split the work, so a seed fixes them.
        let shifts = augment::draw(seqs.len(), settings.shift_px, rng);
        let part = |net: &QNet, (seqs, shifts): (&[u64], &[Shift])| {
            part_step(net, ring, (seqs, shifts), batch_size, shape, device)
        };
        let (ha, hb) = if halves {
            // Two halves of the minibatch on the two cores: each half's loss is weighted by
            // its share of the minibatch, so the halves' gradients sum to the minibatch's (the
            // network normalises per observation; nothing couples the rows). Always two
            // halves, in this order, whatever the thread count, so a seed fixes the result.
            // The second half runs on a twin of the network (`QNet::aux_twin`).
            let (a, b) = seqs.split_at(seqs.len() / 2);
            let (sa, sb) = shifts.split_at(shifts.len().min(a.len()));
            let twin = model.aux_twin(device);
            rayon::join(|| part(&model, (a, sa)), || part(&twin, (b, sb)))
        } else {
            (part(&model, (&seqs, &shifts)), Ok(None))
        };
        let mut accumulated = GradientsAccumulator::<QNet>::new();
        let mut value = 0.0;
        for h in [ha?, hb?].into_iter().flatten() {
            value += h.loss;
            if step >= steps.saturating_sub(tenth) {
                add_squared_errors(&h.pred, &h.truth, &shape.periodic, &mut field_sq);
            }
            accumulated.accumulate(&model, h.grads);
        }
        if step < tenth {
            first += value / tenth as f64;
        }
        if step >= steps.saturating_sub(tenth) {
            last += value / tenth as f64;
        }
        model = optim.step(settings.learning_rate_at(step), model, accumulated.grads());
    }
    let holdout_seqs: Vec<(usize, Vec<u64>)> = rings
        .iter()
        .zip(all.iter().zip(&held))
        .enumerate()
        .map(|(i, (ring, (&n, &kept)))| {
            let first = ring.written() - n as u64;
            (i, (first + kept as u64..first + n as u64).collect())
        })
        .collect();
    let holdout_rms = holdout_errors(&model, rings, &holdout_seqs, shape)?;
    Ok(Some((
        model,
        PretrainStats {
            steps,
            observations: total,
            holdout_observations: all.iter().sum::<usize>() - total,
            holdout_rms,
            aux_loss_first: first,
            aux_loss_last: last,
            aux_rms_last: field_sq
                .iter()
                .map(|&(sum, n)| (sum / n.max(1) as f64).sqrt())
                .collect(),
            wall_s: start.elapsed().as_secs_f64(),
        },
    )))
}

/// Each field's RMS error (wrapped as in `aux_l2`) of `model`'s state prediction on the held-out
/// observations `seqs` (ring index, sequence numbers), on the inference device; empty when
/// there are none.
fn holdout_errors(
    model: &QNet,
    rings: &[&ReplayBuffer],
    seqs: &[(usize, Vec<u64>)],
    shape: &PretrainShape,
) -> Result<Vec<f64>, RlError> {
    if seqs.iter().all(|(_, s)| s.is_empty()) {
        return Ok(Vec::new());
    }
    let device = super::backend::inference_device();
    let valid = model.valid();
    let mut field_sq = vec![(0.0, 0usize); shape.state_dim];
    let mut frames = Vec::new();
    for (ring, seqs) in seqs {
        for chunk in seqs.chunks(ENCODE_CHUNK) {
            let mut states = Vec::with_capacity(chunk.len() * shape.state_dim);
            for &seq in chunk {
                states.extend_from_slice(rings[*ring].state_of(seq).unwrap_or_default());
            }
            rings[*ring].frames_of(chunk, &mut frames);
            let input = patches_input(&shape.image, std::mem::take(&mut frames), &device);
            let pred = valid.predict_state(input)?;
            let truth = Tensor::<2>::from_data(
                TensorData::new(states, [chunk.len(), shape.state_dim]),
                &device,
            );
            add_squared_errors(&pred, &truth, &shape.periodic, &mut field_sq);
        }
    }
    Ok(field_sq
        .iter()
        .map(|&(sum, n)| (sum / n.max(1) as f64).sqrt())
        .collect())
}

/// A part of a pre-training minibatch (all of it, or one of its halves).
struct PartStep {
    grads: GradientsParams,
    /// The part's loss, weighted by its share of the minibatch.
    loss: f64,
    pred: Tensor<2>,
    truth: Tensor<2>,
}

/// The auxiliary loss of `model` on the held observations `seqs` of `ring` (their frames moved
/// by `shifts`, one each, or as stored when there are none), weighted by
/// `seqs.len() / batch_size`, and its gradients; none for an empty half.
fn part_step(
    model: &QNet,
    ring: &ReplayBuffer,
    (seqs, shifts): (&[u64], &[Shift]),
    batch_size: usize,
    shape: &PretrainShape,
    device: &Device,
) -> Result<Option<PartStep>, RlError> {
    let b = seqs.len();
    if b == 0 {
        return Ok(None);
    }
    let mut states = Vec::with_capacity(b * shape.state_dim);
    for &seq in seqs {
        states.extend_from_slice(ring.state_of(seq).unwrap_or_default());
    }
    let mut frames = Vec::new();
    ring.frames_of_shifted(seqs, shifts, &mut frames);
    let input = patches_input(&shape.image, frames, device);
    // Only the auxiliary path: an unused Q output would leave orphaned autodiff nodes
    // that every later step pays to clean up.
    let pred = model.predict_state(input)?;
    let truth = Tensor::<2>::from_data(TensorData::new(states, [b, shape.state_dim]), device);
    let mut loss = aux_l2(pred.clone(), truth.clone(), &shape.periodic);
    if b < batch_size {
        loss = loss.mul_scalar(b as f64 / batch_size as f64);
    }
    let value = f64::from(
        loss.clone()
            .inner()
            .into_data()
            .try_into_vec::<f32>()
            .unwrap_or_default()
            .first()
            .copied()
            .unwrap_or(f32::NAN),
    );
    Ok(Some(PartStep {
        grads: GradientsParams::from_grads(loss.backward(), model),
        loss: value,
        pred,
        truth,
    }))
}

/// Adds each field's squared (wrapped) prediction error over the rows of `pred` and `truth`
/// (`[B, D]`) to `sums` (sum, count per field).
fn add_squared_errors(
    pred: &Tensor<2>,
    truth: &Tensor<2>,
    periodic: &[bool],
    sums: &mut [(f64, usize)],
) {
    let values = |t: &Tensor<2>| {
        t.clone()
            .inner()
            .into_data()
            .try_into_vec::<f32>()
            .unwrap_or_default()
    };
    let (p, t) = (values(pred), values(truth));
    let d = sums.len().max(1);
    for (i, (a, b)) in p.iter().zip(&t).enumerate() {
        let mut e = f64::from(a - b);
        if periodic.get(i % d).copied().unwrap_or(false) {
            e -= e.round();
        }
        if let Some(s) = sums.get_mut(i % d) {
            s.0 += e * e;
            s.1 += 1;
        }
    }
}

/// Encoder input of first-layer patches (`[rows, 9·C]` of `image`'s channels).
fn patches_input(image: &ImageShape, frames: Vec<f32>, device: &Device) -> NetInput {
    let cols = 9 * image.channels.max(1);
    let rows = frames.len() / cols;
    NetInput {
        state: None,
        image: None,
        patches: Some(Tensor::from_data(
            TensorData::new(frames, [rows, cols]),
            device,
        )),
    }
}

/// The fixed encoder's features of a ring's observations, slot for slot.
#[derive(Debug, Clone, Default)]
pub struct FeatureCache {
    width: usize,
    values: Vec<f32>,
    /// Sequence number cached in each slot (`u64::MAX`: none).
    seqs: Vec<u64>,
}

impl FeatureCache {
    /// An empty cache for features of `width`; it takes the size of the ring it first fills
    /// from, so a ring that is never sampled costs nothing.
    pub fn new(width: usize) -> Self {
        Self {
            width,
            values: Vec::new(),
            seqs: Vec::new(),
        }
    }

    /// Writes the features of the held observations `seqs` of `ring` into `out`
    /// (`[seqs.len(), width]`), encoding with `encoder` (inference device) those not cached.
    pub fn fill(
        &mut self,
        ring: &ReplayBuffer,
        encoder: &QNet,
        seqs: &[u64],
        out: &mut Vec<f32>,
        device: &Device,
    ) -> Result<(), RlError> {
        if self.seqs.len() != ring.capacity() {
            self.seqs = vec![u64::MAX; ring.capacity()];
            self.values = vec![0.0; ring.capacity() * self.width];
        }
        let mut missing: Vec<u64> = seqs
            .iter()
            .copied()
            .filter(|&seq| self.seqs.get(ring.slot_of(seq)) != Some(&seq))
            .collect();
        missing.sort_unstable();
        missing.dedup();
        let mut frames = Vec::new();
        for chunk in missing.chunks(ENCODE_CHUNK) {
            ring.frames_of(chunk, &mut frames);
            let image = encoder
                .image_shape()
                .ok_or_else(|| RlError::Config("a fixed encoder reads images".into()))?;
            let input = patches_input(&image, std::mem::take(&mut frames), device);
            let features = encoder
                .encode(input)?
                .into_data()
                .try_into_vec::<f32>()
                .map_err(|e| RlError::Observation(format!("{e:?}")))?;
            let w = self.width;
            for (k, &seq) in chunk.iter().enumerate() {
                let slot = ring.slot_of(seq);
                self.values[slot * w..(slot + 1) * w]
                    .copy_from_slice(&features[k * w..(k + 1) * w]);
                self.seqs[slot] = seq;
            }
        }
        out.clear();
        let w = self.width;
        for &seq in seqs {
            let slot = ring.slot_of(seq);
            out.extend_from_slice(&self.values[slot * w..(slot + 1) * w]);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pretraining_learning_rate_falls_on_a_cosine_to_its_end_share() {
        let at = |lr_end: f64, step: u64| {
            PretrainSettings {
                steps: 101,
                batch_size: 8,
                learning_rate: 1e-3,
                halves: false,
                holdout: 0.0,
                lr_end,
                shift_px: 0,
            }
            .learning_rate_at(step)
        };
        assert!((0..101).all(|s| at(1.0, s) == 1e-3), "constant at share 1");
        assert!((at(0.1, 0) - 1e-3).abs() < 1e-12);
        assert!((at(0.1, 50) - 0.55e-3).abs() < 1e-12, "half-way: the mean");
        assert!((at(0.1, 100) - 1e-4).abs() < 1e-12);
        assert!(
            (1..101).all(|s| at(0.1, s) < at(0.1, s - 1)),
            "falls at every step"
        );
    }

    #[test]
    fn the_error_of_an_angle_in_turns_wraps_and_the_rest_does_not() {
        let device = crate::rl::backend::inference_device();
        let t = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [2, 2]), &device);
        // Row 0: heading 0.99 vs −0.01 (the same direction), position 0.5 vs 0.4.
        // Row 1: heading 0.25 vs 0.75 (half a turn apart), position 0.9 vs 0.1.
        let pred = t(vec![0.99, 0.5, 0.25, 0.9]);
        let truth = t(vec![-0.01, 0.4, 0.75, 0.1]);
        let names = [
            "needle_heading_turns".to_string(),
            "needle_x_norm".to_string(),
        ];
        let periodic = periodic_fields(&names, 2);
        assert_eq!(periodic, [true, false]);
        let l2 = aux_l2(pred.clone(), truth.clone(), &periodic)
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32")[0];
        let expected = (0.0 + 0.01 + 0.25 + 0.64) / 4.0;
        assert!((l2 - expected).abs() < 1e-5, "{l2} vs {expected}");
        let plain = aux_l2(pred, truth, &[false, false])
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32")[0];
        let expected = (1.0 + 0.01 + 0.25 + 0.64) / 4.0;
        assert!((plain - expected).abs() < 1e-5, "{plain} vs {expected}");
    }
}
