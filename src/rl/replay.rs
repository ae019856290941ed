//! The replay ring: every observation is stored once (state `f32`s and frame `u8`s in two flat
//! rings), and a transition is a pair of observation sequence numbers, so s′ costs no copy and
//! the memory is the raw frame bytes plus a few dozen bytes per observation.
//!
//! Observations come in per *stream* (one per environment slot): `add_transition` recognises
//! that a transition starts from the stream's previous s′ (same state and frame) and reuses
//! it. n-step returns are formed per stream as steps arrive: a transition holds
//! `R = Σ γ^j r_j` over up to n steps and `bootstrap = γ^k` (0 when the episode terminated;
//! truncation bootstraps). Each transition goes to the queue of the Q-network it is assigned
//! to (`net` 0 or 1, the caller's rule: see `ddqn::assign_net`), and network `i` samples only
//! its own queue, uniformly with replacement, from the caller's seeded RNG. When the ring wraps,
//! the oldest observations are overwritten and transitions that refer to them are dropped.

use std::collections::VecDeque;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::RlError;
use super::augment::{Shift, shift_replicate};
use super::nets::{ImageShape, frames_to_chw, frames_to_patches};
use crate::env::{Observation, Step};

/// One environment step as the rings take it: `obs --action--> next_obs`, its reward and how
/// the episode ended there (`terminated`: no bootstrap; `truncated`: bootstrap).
#[derive(Debug, Clone, Copy)]
pub struct StepRecord<'a> {
    pub obs: &'a Observation,
    /// The executed action (`Step::action_index`).
    pub action: u32,
    pub reward: f64,
    pub next_obs: &'a Observation,
    pub terminated: bool,
    pub truncated: bool,
}

impl<'a> StepRecord<'a> {
    /// The step `obs → step` an environment reported.
    pub fn of(obs: &'a Observation, step: &'a Step) -> Self {
        Self {
            obs,
            action: step.action_index,
            reward: step.reward,
            next_obs: &step.observation,
            terminated: step.terminated,
            truncated: step.truncated,
        }
    }
}

/// A stored transition: observation sequence numbers and what happened between them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// Sequence number of s.
    pub obs: u64,
    /// Sequence number of s′ (n steps later, or the episode's last observation).
    pub next_obs: u64,
    /// The action index taken in s (as the environment reported it).
    pub action: u32,
    /// Discounted sum of the rewards between s and s′.
    pub reward: f32,
    /// Factor of the bootstrap value of s′: γ^k, or 0 when the episode terminated.
    pub bootstrap: f32,
    /// From a stream the learner does not act in (playback): what `cql_weight` is about.
    pub offline: bool,
}

const TRANSITION_BYTES: usize = 28;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct Pending {
    obs: u64,
    action: u32,
    reward: f64,
    net: usize,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
struct Stream {
    /// s′ of the stream's last step, when its episode goes on.
    last: Option<u64>,
    pending: VecDeque<Pending>,
    /// Its transitions are `Transition::offline` (`set_stream_offline`).
    #[serde(default)]
    offline: bool,
}

/// A sampled minibatch, flattened for the networks.
#[derive(Debug, Clone, Default)]
pub struct Batch {
    pub len: usize,
    /// `[B, state_dim]` states of s (also the auxiliary targets).
    pub states: Vec<f32>,
    pub next_states: Vec<f32>,
    /// Frames of s in [0, 1] (empty without frames): `[B, C, H, W]`, or first-layer patches
    /// `[B·H₁·W₁, 9·C]` after `set_patch_stride`.
    pub frames: Vec<f32>,
    pub next_frames: Vec<f32>,
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    pub bootstraps: Vec<f32>,
    /// 1 for an offline (playback) transition, 0 for one of the learner's own.
    pub offline: Vec<f32>,
    /// A fixed encoder's features of s and s′ `[B, width]`, in place of the frames (filled by
    /// the learner from its feature cache; empty otherwise).
    pub encoded: Vec<f32>,
    pub next_encoded: Vec<f32>,
}

impl Batch {
    /// Appends `other`'s transitions after this batch's (both from rings of the same shape).
    pub fn append(&mut self, other: &Batch) {
        self.len += other.len;
        self.states.extend_from_slice(&other.states);
        self.next_states.extend_from_slice(&other.next_states);
        self.frames.extend_from_slice(&other.frames);
        self.next_frames.extend_from_slice(&other.next_frames);
        self.actions.extend_from_slice(&other.actions);
        self.rewards.extend_from_slice(&other.rewards);
        self.bootstraps.extend_from_slice(&other.bootstraps);
        self.offline.extend_from_slice(&other.offline);
        self.encoded.extend_from_slice(&other.encoded);
        self.next_encoded.extend_from_slice(&other.next_encoded);
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct Header {
    state_dim: usize,
    frame_height_px: usize,
    frame_width_px: usize,
    /// Channels of a frame (files from before channels were stored hold RGB).
    #[serde(default = "rgb_channels")]
    frame_channels: usize,
    capacity: usize,
    gamma: f64,
    n_step: usize,
    written: u64,
    states_len: usize,
    frames_len: usize,
    queue_lens: [usize; 2],
    streams: Vec<Stream>,
}

const MAGIC: &[u8; 8] = b"HBLRPL01";

impl Header {
    /// Checks a loaded header before anything is sized by it: the shapes within the config's
    /// bounds, the ring's lengths exactly what `written` observations fill, and the file exactly
    /// as long as they say (so a damaged header cannot make `load` allocate more than the file
    /// holds). Returns the frame channels and bytes per frame.
    fn check(&self, file_len: u64, header_len: u64) -> Result<(usize, usize), String> {
        let (h, w) = (self.frame_height_px, self.frame_width_px);
        let channels = if h == 0 || w == 0 {
            0
        } else {
            self.frame_channels
        };
        if h > MAX_FRAME_SIDE_PX || w > MAX_FRAME_SIDE_PX || channels > MAX_FRAME_CHANNELS {
            return Err(format!(
                "frames of {w}×{h} px and {channels} channels (at most {MAX_FRAME_SIDE_PX} px and {MAX_FRAME_CHANNELS})"
            ));
        }
        let frame_bytes = h * w * channels;
        if !(2..=super::config::MAX_REPLAY_CAPACITY).contains(&self.capacity)
            || !(1..=super::config::MAX_N_STEP).contains(&self.n_step)
            || self.state_dim > MAX_STATE_DIM
            || !(self.gamma.is_finite() && (0.0..=1.0).contains(&self.gamma))
        {
            return Err(format!(
                "capacity {}, n_step {}, state_dim {} or gamma {} out of range",
                self.capacity, self.n_step, self.state_dim, self.gamma
            ));
        }
        let held = self.written.min(self.capacity as u64);
        let want = |per: usize| held.checked_mul(per as u64);
        if want(self.state_dim) != Some(self.states_len as u64)
            || want(frame_bytes) != Some(self.frames_len as u64)
        {
            return Err(format!(
                "{} state values and {} frame bytes for {held} observations",
                self.states_len, self.frames_len
            ));
        }
        let transitions = (self.queue_lens[0] as u64).checked_add(self.queue_lens[1] as u64);
        let expected = transitions
            .and_then(|t| t.checked_mul(TRANSITION_BYTES as u64))
            .and_then(|t| t.checked_add((self.states_len as u64).checked_mul(4)?))
            .and_then(|t| t.checked_add(self.frames_len as u64))
            .and_then(|t| t.checked_add(16 + header_len));
        if expected != Some(file_len) {
            return Err(format!(
                "the header describes {} bytes, the file has {file_len}",
                expected.map_or("more than 2^64".to_string(), |n| n.to_string())
            ));
        }
        Ok((channels, frame_bytes))
    }
}

/// The widest frame side and most channels a replay file may hold (far above any camera stack).
const MAX_FRAME_SIDE_PX: usize = 8192;
const MAX_FRAME_CHANNELS: usize = 16;
/// The longest state vector a replay file may hold.
const MAX_STATE_DIM: usize = 1 << 20;

/// Every sequence number a loaded buffer refers to is one it wrote, and every pending step
/// names one of the two networks.
fn check_indices(
    written: u64,
    queues: &[VecDeque<Transition>; 2],
    streams: &[Stream],
) -> Result<(), String> {
    for (net, q) in queues.iter().enumerate() {
        if let Some(t) = q
            .iter()
            .find(|t| t.obs >= written || t.next_obs >= written || t.next_obs < t.obs)
        {
            return Err(format!(
                "a transition of network {net} joins observations {} and {}, of {written} written",
                t.obs, t.next_obs
            ));
        }
    }
    for (i, s) in streams.iter().enumerate() {
        let bad_last = s.last.is_some_and(|l| l >= written);
        if bad_last || s.pending.iter().any(|p| p.obs >= written || p.net > 1) {
            return Err(format!(
                "stream {i} refers to an observation past the {written} written, or to a network past 1"
            ));
        }
    }
    Ok(())
}

fn rgb_channels() -> usize {
    3
}

/// The replay ring of observations and the two transition queues.
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    state_dim: usize,
    frame_hw: (usize, usize),
    frame_channels: usize,
    frame_bytes: usize,
    capacity: usize,
    gamma: f64,
    n_step: usize,
    written: u64,
    states: Vec<f32>,
    frames: Vec<u8>,
    queues: [VecDeque<Transition>; 2],
    streams: Vec<Stream>,
    /// When set, `fill_batch` writes first-layer patches (`frames_to_patches`) instead of CHW.
    patch_stride: Option<usize>,
}

/// Grows `v` to hold `need` more items, by at most a sixteenth beyond what it holds (so the
/// allocation stays within ~1.06× of the data), never past `total`.
fn reserve_bounded<T>(v: &mut Vec<T>, need: usize, total: usize) {
    if v.len() + need > v.capacity() {
        let extra = (v.len() / 16)
            .max(need * 64)
            .min(total.saturating_sub(v.len()))
            .max(need);
        v.reserve_exact(extra);
    }
}

impl ReplayBuffer {
    /// A ring of `capacity` observations with `state_dim` states and, when `frame_hw` is
    /// `Some((height, width))`, RGB frames of that size (`with_frames` for other channels).
    pub fn new(
        capacity: usize,
        state_dim: usize,
        frame_hw: Option<(usize, usize)>,
        gamma: f64,
        n_step: usize,
    ) -> Result<Self, RlError> {
        let frames = frame_hw.map(|(h, w)| ImageShape {
            channels: 3,
            height_px: h,
            width_px: w,
        });
        Self::with_frames(capacity, state_dim, frames, gamma, n_step)
    }

    /// A ring of `capacity` observations with `state_dim` states and, when `frames` is given,
    /// frames of that shape (C interleaved `u8` channels each, stored once per observation).
    pub fn with_frames(
        capacity: usize,
        state_dim: usize,
        frames: Option<ImageShape>,
        gamma: f64,
        n_step: usize,
    ) -> Result<Self, RlError> {
        if capacity < 2 || n_step == 0 {
            return Err(RlError::Config(format!(
                "replay capacity {capacity} and n_step {n_step} must be ≥ 2 and ≥ 1"
            )));
        }
        let (h, w, c) = frames.map_or((0, 0, 0), |s| (s.height_px, s.width_px, s.channels));
        // What the ring holds once full, refused up front rather than met hours into a run.
        let per_obs = state_dim as u128 * 4
            + (h * w * c) as u128
            + 2 * std::mem::size_of::<Transition>() as u128;
        super::config::check_memory("replay_capacity", capacity as u128 * per_obs)?;
        Ok(Self {
            state_dim,
            frame_hw: (h, w),
            frame_channels: c,
            frame_bytes: h * w * c,
            capacity,
            gamma,
            n_step,
            written: 0,
            states: Vec::new(),
            frames: Vec::new(),
            queues: [VecDeque::new(), VecDeque::new()],
            streams: Vec::new(),
            patch_stride: None,
        })
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Makes `fill_batch` write the frames as 3×3 first-layer patches of this stride
    /// (`nets::frames_to_patches`, what `QNet` reads fastest) instead of `[B, C, H, W]`.
    pub fn set_patch_stride(&mut self, stride: Option<usize>) {
        self.patch_stride = stride;
    }

    /// Observations currently held.
    pub fn observations(&self) -> usize {
        (self.written.min(self.capacity as u64)) as usize
    }

    /// Observations ever written.
    pub fn written(&self) -> u64 {
        self.written
    }

    /// Transitions queued for network `net` (a few at the front may have lost their s).
    pub fn len(&self, net: usize) -> usize {
        self.queues.get(net).map_or(0, VecDeque::len)
    }

    pub fn is_empty(&self) -> bool {
        self.queues.iter().all(VecDeque::is_empty)
    }

    /// Raw bytes of the frames held.
    pub fn frame_bytes_held(&self) -> usize {
        self.observations() * self.frame_bytes
    }

    /// Bytes allocated: rings, queues and stream state.
    pub fn memory_bytes(&self) -> usize {
        self.states.capacity() * 4
            + self.frames.capacity()
            + self
                .queues
                .iter()
                .map(|q| q.capacity() * std::mem::size_of::<Transition>())
                .sum::<usize>()
            + self
                .streams
                .iter()
                .map(|s| {
                    std::mem::size_of::<Stream>()
                        + s.pending.capacity() * std::mem::size_of::<Pending>()
                })
                .sum::<usize>()
    }

    fn alive(&self, seq: u64) -> bool {
        seq < self.written && seq + self.capacity as u64 >= self.written
    }

    fn slot(&self, seq: u64) -> usize {
        (seq % self.capacity as u64) as usize
    }

    fn check(&self, obs: &Observation) -> Result<(), RlError> {
        if obs.state.len() != self.state_dim {
            return Err(RlError::Observation(format!(
                "state has {} values, the replay holds {}",
                obs.state.len(),
                self.state_dim
            )));
        }
        if self.frame_bytes > 0 {
            let (h, w) = self.frame_hw;
            match &obs.image {
                Some(f) if f.has_shape(w as u32, h as u32, self.frame_channels as u32) => {}
                Some(f) => {
                    return Err(RlError::Observation(format!(
                        "frame {}×{} px of {} channels, the replay holds {w}×{h} of {}",
                        f.width_px, f.height_px, f.channels, self.frame_channels
                    )));
                }
                None => {
                    return Err(RlError::Observation(
                        "observation has no image; the replay holds frames".into(),
                    ));
                }
            }
        }
        Ok(())
    }

    fn same_obs(&self, seq: u64, obs: &Observation) -> bool {
        if !self.alive(seq) {
            return false;
        }
        let i = self.slot(seq);
        let sd = self.state_dim;
        if self.states[i * sd..(i + 1) * sd] != obs.state[..] {
            return false;
        }
        match &obs.image {
            Some(f) if self.frame_bytes > 0 => {
                self.frames[i * self.frame_bytes..(i + 1) * self.frame_bytes] == f.pixels[..]
            }
            _ => self.frame_bytes == 0,
        }
    }

    fn push_obs(&mut self, obs: &Observation) -> u64 {
        let seq = self.written;
        let i = self.slot(seq);
        let sd = self.state_dim;
        if self.states.len() < (i + 1) * sd {
            reserve_bounded(&mut self.states, sd, self.capacity * sd);
            self.states.extend_from_slice(&obs.state);
        } else {
            self.states[i * sd..(i + 1) * sd].copy_from_slice(&obs.state);
        }
        if let (Some(f), true) = (&obs.image, self.frame_bytes > 0) {
            let fb = self.frame_bytes;
            if self.frames.len() < (i + 1) * fb {
                reserve_bounded(&mut self.frames, fb, self.capacity * fb);
                self.frames.extend_from_slice(&f.pixels);
            } else {
                self.frames[i * fb..(i + 1) * fb].copy_from_slice(&f.pixels);
            }
        }
        self.written += 1;
        seq
    }

    fn emit(&mut self, stream: usize, next_obs: u64, terminated: bool, all: bool) {
        let gamma = self.gamma;
        loop {
            let pending = &self.streams[stream].pending;
            let Some(first) = pending.front().copied() else {
                break;
            };
            if !all && pending.len() < self.n_step {
                break;
            }
            let mut reward = 0.0;
            let mut discount = 1.0;
            for p in pending {
                reward += discount * p.reward;
                discount *= gamma;
            }
            let bootstrap = if terminated { 0.0 } else { discount };
            let offline = self.streams[stream].offline;
            let queue = &mut self.queues[first.net.min(1)];
            queue.push_back(Transition {
                obs: first.obs,
                next_obs,
                action: first.action,
                reward: reward as f32,
                bootstrap: bootstrap as f32,
                offline,
            });
            while queue.len() > self.capacity {
                queue.pop_front();
            }
            self.streams[stream].pending.pop_front();
            if !all {
                break;
            }
        }
    }

    /// Stores the step `obs --action--> next_obs` of `stream`, for network `net` (0 or 1).
    ///
    /// `obs` is stored only when it is not the stream's previous `next_obs`; `action` must be
    /// the action the environment executed (`Step::action_index`). An episode ends at
    /// `terminated` (no bootstrap) or `truncated` (bootstrap); a stream that jumps to an
    /// observation that does not continue it closes its open steps as truncated.
    pub fn add_transition(
        &mut self,
        stream: usize,
        net: usize,
        step: StepRecord<'_>,
    ) -> Result<(), RlError> {
        let StepRecord {
            obs,
            action,
            reward,
            next_obs,
            terminated,
            truncated,
        } = step;
        if net > 1 {
            return Err(RlError::Config(format!(
                "network {net} does not exist (0 or 1)"
            )));
        }
        if !reward.is_finite() {
            return Err(RlError::Observation(format!(
                "reward {reward} is not finite"
            )));
        }
        self.check(obs)?;
        self.check(next_obs)?;
        if self.streams.len() <= stream {
            self.streams.resize_with(stream + 1, Stream::default);
        }
        let continues = self.streams[stream].last.filter(|&q| self.same_obs(q, obs));
        let s = match continues {
            Some(q) => q,
            None => {
                if let Some(last) = self.streams[stream].last.take() {
                    self.emit(stream, last, false, true);
                }
                self.streams[stream].pending.clear();
                self.push_obs(obs)
            }
        };
        let s_next = self.push_obs(next_obs);
        self.streams[stream].pending.push_back(Pending {
            obs: s,
            action,
            reward,
            net,
        });
        if terminated || truncated {
            self.emit(stream, s_next, terminated, true);
            self.streams[stream].last = None;
        } else {
            self.emit(stream, s_next, false, false);
            self.streams[stream].last = Some(s_next);
        }
        Ok(())
    }

    /// Draws `batch` transitions of network `net` uniformly with replacement, or `None` when
    /// it has none.
    pub fn sample(
        &mut self,
        net: usize,
        batch: usize,
        rng: &mut ChaCha8Rng,
    ) -> Option<Vec<Transition>> {
        let written = self.written;
        let capacity = self.capacity as u64;
        let alive =
            |t: &Transition| t.obs < written && t.obs + capacity >= written && t.next_obs < written;
        let queue = self.queues.get_mut(net)?;
        while queue.front().is_some_and(|t| !alive(t)) {
            queue.pop_front();
        }
        let n = queue.len();
        let newest = *queue.back()?;
        let mut out = Vec::with_capacity(batch);
        for _ in 0..batch {
            let mut pick = newest;
            for _ in 0..32 {
                let t = queue[rng.random_range(0..n)];
                if alive(&t) {
                    pick = t;
                    break;
                }
            }
            out.push(pick);
        }
        Some(out)
    }

    /// Fills `out` with the states, frames and scalars of `transitions`.
    pub fn fill_batch(&self, transitions: &[Transition], out: &mut Batch) {
        self.fill_batch_shifted(transitions, &mut |_| Vec::new(), out);
    }

    /// `fill_batch`, the frames of s and then of s′ each moved by the shifts `shifts(n)` gives
    /// for their `n` observations (`frames_of_shifted`; called only where there are frames).
    pub fn fill_batch_shifted(
        &self,
        transitions: &[Transition],
        shifts: &mut dyn FnMut(usize) -> Vec<Shift>,
        out: &mut Batch,
    ) {
        self.fill_scalars(transitions, out);
        if self.frame_bytes > 0 {
            let s: Vec<u64> = transitions.iter().map(|t| t.obs).collect();
            let n: Vec<u64> = transitions.iter().map(|t| t.next_obs).collect();
            self.frames_of_shifted(&s, &shifts(s.len()), &mut out.frames);
            self.frames_of_shifted(&n, &shifts(n.len()), &mut out.next_frames);
        } else {
            out.frames.clear();
            out.next_frames.clear();
        }
    }

    /// Fills `out` with the states and scalars of `transitions`, not their frames (`frames`
    /// and `next_frames` are left empty).
    pub fn fill_scalars(&self, transitions: &[Transition], out: &mut Batch) {
        let sd = self.state_dim;
        out.len = transitions.len();
        out.states.clear();
        out.next_states.clear();
        out.frames.clear();
        out.next_frames.clear();
        for t in transitions {
            let (a, b) = (self.slot(t.obs), self.slot(t.next_obs));
            out.states
                .extend_from_slice(&self.states[a * sd..(a + 1) * sd]);
            out.next_states
                .extend_from_slice(&self.states[b * sd..(b + 1) * sd]);
        }
        out.actions = transitions.iter().map(|t| t.action).collect();
        out.rewards = transitions.iter().map(|t| t.reward).collect();
        out.bootstraps = transitions.iter().map(|t| t.bootstrap).collect();
        out.offline = transitions
            .iter()
            .map(|t| if t.offline { 1.0 } else { 0.0 })
            .collect();
    }

    /// Marks the transitions `stream` produces from now on as offline (playback) or not.
    pub fn set_stream_offline(&mut self, stream: usize, offline: bool) {
        if self.streams.len() <= stream {
            self.streams.resize_with(stream + 1, Stream::default);
        }
        self.streams[stream].offline = offline;
    }

    /// Writes the frames of the held observations `seqs` into `out` as the networks read
    /// them (first-layer patches after `set_patch_stride`, else CHW in [0, 1]); nothing
    /// without frames.
    pub fn frames_of(&self, seqs: &[u64], out: &mut Vec<f32>) {
        self.frames_of_shifted(seqs, &[], out);
    }

    /// `frames_of`, each frame first moved by its offset in `shifts` (DrQ's random shift,
    /// `augment::shift_replicate`; one per sequence number, or none to leave them as stored).
    pub fn frames_of_shifted(&self, seqs: &[u64], shifts: &[Shift], out: &mut Vec<f32>) {
        out.clear();
        if self.frame_bytes == 0 {
            return;
        }
        let fb = self.frame_bytes;
        let (h, w) = self.frame_hw;
        let c = self.frame_channels;
        let stored = |seq: u64| {
            let i = self.slot(seq);
            &self.frames[i * fb..(i + 1) * fb]
        };
        // (A frame past the end of `shifts` stays where it is.)
        let moved: Vec<Vec<u8>> = if shifts.is_empty() {
            Vec::new()
        } else {
            seqs.iter()
                .enumerate()
                .map(|(i, &seq)| {
                    let mut m = Vec::new();
                    let shift = shifts.get(i).copied().unwrap_or_default();
                    shift_replicate(stored(seq), c, (h, w), shift, &mut m);
                    m
                })
                .collect()
        };
        let frames: Vec<&[u8]> = if moved.is_empty() {
            seqs.iter().map(|&seq| stored(seq)).collect()
        } else {
            moved.iter().map(Vec::as_slice).collect()
        };
        match self.patch_stride {
            Some(stride) => {
                frames_to_patches(&frames, c, h, w, stride, out);
            }
            None => frames_to_chw(&frames, c, h, w, out),
        }
    }

    /// Draws `n` sequence numbers uniformly with replacement from the oldest `oldest` held
    /// observations (all of them when `oldest` is at least as many), or none when there are
    /// none.
    pub fn sample_oldest_observations(
        &self,
        n: usize,
        oldest: usize,
        rng: &mut ChaCha8Rng,
    ) -> Vec<u64> {
        let held = self.observations() as u64;
        let kept = held.min(oldest as u64);
        if kept == 0 {
            return Vec::new();
        }
        let first = self.written - held;
        (0..n).map(|_| first + rng.random_range(0..kept)).collect()
    }

    /// Slot of a held observation in the ring (`seq % capacity`), for caches kept beside it.
    pub fn slot_of(&self, seq: u64) -> usize {
        self.slot(seq)
    }

    /// The state vector of a held observation.
    pub fn state_of(&self, seq: u64) -> Option<&[f32]> {
        self.alive(seq).then(|| {
            let i = self.slot(seq);
            &self.states[i * self.state_dim..(i + 1) * self.state_dim]
        })
    }

    /// Writes the whole buffer (rings, queues, open n-step steps) to `path`.
    pub fn save(&self, path: &Path) -> Result<(), RlError> {
        let io = |e| RlError::io(path, e);
        let file = std::fs::File::create(path).map_err(io)?;
        let mut w = BufWriter::new(file);
        let header = Header {
            state_dim: self.state_dim,
            frame_height_px: self.frame_hw.0,
            frame_width_px: self.frame_hw.1,
            frame_channels: self.frame_channels,
            capacity: self.capacity,
            gamma: self.gamma,
            n_step: self.n_step,
            written: self.written,
            states_len: self.states.len(),
            frames_len: self.frames.len(),
            queue_lens: [self.queues[0].len(), self.queues[1].len()],
            streams: self.streams.clone(),
        };
        let json = serde_json::to_vec(&header).map_err(|e| RlError::Format {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        w.write_all(MAGIC).map_err(io)?;
        w.write_all(&(json.len() as u64).to_le_bytes())
            .map_err(io)?;
        w.write_all(&json).map_err(io)?;
        for chunk in self.states.chunks(4096) {
            let bytes: Vec<u8> = chunk.iter().flat_map(|v| v.to_le_bytes()).collect();
            w.write_all(&bytes).map_err(io)?;
        }
        w.write_all(&self.frames).map_err(io)?;
        for q in &self.queues {
            for t in q {
                let mut rec = [0u8; TRANSITION_BYTES];
                rec[0..8].copy_from_slice(&t.obs.to_le_bytes());
                rec[8..16].copy_from_slice(&t.next_obs.to_le_bytes());
                // Actions are below 2^31: the top bit carries `offline` (0 in older files).
                let action = t.action | (u32::from(t.offline) << 31);
                rec[16..20].copy_from_slice(&action.to_le_bytes());
                rec[20..24].copy_from_slice(&t.reward.to_le_bytes());
                rec[24..28].copy_from_slice(&t.bootstrap.to_le_bytes());
                w.write_all(&rec).map_err(io)?;
            }
        }
        w.flush().map_err(io)?;
        w.into_inner()
            .map_err(|e| io(e.into_error()))?
            .sync_all()
            .map_err(io)
    }

    /// Reads a buffer written by `save`.
    pub fn load(path: &Path) -> Result<Self, RlError> {
        let io = |e| RlError::io(path, e);
        let bad = |m: String| RlError::Format {
            path: path.to_path_buf(),
            message: m,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        let file_len = file.metadata().map_err(io)?.len();
        let mut r = BufReader::new(file);
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic).map_err(io)?;
        if &magic != MAGIC {
            return Err(bad("not an hbl replay file".into()));
        }
        let mut len = [0u8; 8];
        r.read_exact(&mut len).map_err(io)?;
        let len = u64::from_le_bytes(len) as usize;
        if len > 1 << 30 {
            return Err(bad(format!("header of {len} bytes")));
        }
        let mut json = vec![0u8; len];
        r.read_exact(&mut json).map_err(io)?;
        let h: Header = serde_json::from_slice(&json).map_err(|e| bad(e.to_string()))?;
        let (frame_channels, frame_bytes) = h
            .check(file_len, len as u64)
            .map_err(|m| bad(format!("damaged replay checkpoint: {m}")))?;
        let mut raw = vec![0u8; h.states_len * 4];
        r.read_exact(&mut raw).map_err(io)?;
        let states: Vec<f32> = raw
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let mut frames = Vec::new();
        frames.reserve_exact(h.frames_len);
        frames.resize(h.frames_len, 0);
        r.read_exact(&mut frames).map_err(io)?;
        let mut queues = [VecDeque::new(), VecDeque::new()];
        for (q, &n) in queues.iter_mut().zip(&h.queue_lens) {
            let mut rec = [0u8; TRANSITION_BYTES];
            for _ in 0..n {
                r.read_exact(&mut rec).map_err(io)?;
                let u64_at = |i: usize| {
                    u64::from_le_bytes([
                        rec[i],
                        rec[i + 1],
                        rec[i + 2],
                        rec[i + 3],
                        rec[i + 4],
                        rec[i + 5],
                        rec[i + 6],
                        rec[i + 7],
                    ])
                };
                let b4 = |i: usize| [rec[i], rec[i + 1], rec[i + 2], rec[i + 3]];
                let action = u32::from_le_bytes(b4(16));
                q.push_back(Transition {
                    obs: u64_at(0),
                    next_obs: u64_at(8),
                    action: action & 0x7fff_ffff,
                    reward: f32::from_le_bytes(b4(20)),
                    bootstrap: f32::from_le_bytes(b4(24)),
                    offline: action >> 31 == 1,
                });
            }
        }
        check_indices(h.written, &queues, &h.streams)
            .map_err(|m| bad(format!("damaged replay checkpoint: {m}")))?;
        Ok(Self {
            state_dim: h.state_dim,
            frame_hw: (h.frame_height_px, h.frame_width_px),
            frame_channels,
            frame_bytes,
            capacity: h.capacity,
            gamma: h.gamma,
            n_step: h.n_step,
            written: h.written,
            states,
            frames,
            queues,
            streams: h.streams,
            patch_stride: None,
        })
    }

    /// Whether two buffers hold the same data (for resume tests).
    pub fn same_contents(&self, other: &Self) -> bool {
        self.state_dim == other.state_dim
            && self.frame_hw == other.frame_hw
            && self.frame_channels == other.frame_channels
            && self.capacity == other.capacity
            && self.written == other.written
            && self.states == other.states
            && self.frames == other.frames
            && self.queues == other.queues
            && self.streams == other.streams
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Frame;
    use rand::SeedableRng;

    fn obs(v: f32, px: Option<usize>) -> Observation {
        obs_c(v, px, 3)
    }

    fn obs_c(v: f32, px: Option<usize>, channels: usize) -> Observation {
        Observation {
            state: vec![v, -v],
            image: px.map(|n| Frame {
                width_px: n as u32,
                height_px: n as u32,
                channels: channels as u32,
                pixels: vec![(v as i64 % 251) as u8; n * n * channels],
            }),
        }
    }

    /// DrQ's shifts move each frame by its own offset before it becomes network input, in
    /// both layouts; no shifts read the frames as stored.
    #[test]
    fn shifted_frames_are_the_stored_frames_moved() {
        let px = 6;
        let frame = |t: u8| Observation {
            state: vec![f32::from(t), 0.0],
            image: Some(Frame {
                width_px: px as u32,
                height_px: px as u32,
                channels: 3,
                pixels: (0..px * px * 3)
                    .map(|i| (i as u8).wrapping_mul(7).wrapping_add(t))
                    .collect(),
            }),
        };
        let mut rb = ReplayBuffer::new(10, 2, Some((px, px)), 0.9, 1).expect("rb");
        rb.add_transition(
            0,
            0,
            StepRecord {
                obs: &frame(1),
                action: 0,
                reward: 0.0,
                next_obs: &frame(2),
                terminated: true,
                truncated: false,
            },
        )
        .expect("add");
        let seqs = [0u64, 1];
        let shifts = [Shift { dy: 2, dx: -1 }, Shift { dy: -3, dx: 3 }];
        for stride in [None, Some(2)] {
            rb.set_patch_stride(stride);
            let (mut plain, mut shifted, mut expected) = (Vec::new(), Vec::new(), Vec::new());
            rb.frames_of(&seqs, &mut plain);
            rb.frames_of_shifted(&seqs, &[], &mut shifted);
            assert_eq!(plain, shifted, "no shifts: as stored");
            rb.frames_of_shifted(&seqs, &shifts, &mut shifted);
            let moved: Vec<Vec<u8>> = [frame(1), frame(2)]
                .iter()
                .zip(shifts)
                .map(|(o, shift)| {
                    let mut m = Vec::new();
                    let pixels = &o.image.as_ref().expect("frame").pixels;
                    shift_replicate(pixels, 3, (px, px), shift, &mut m);
                    m
                })
                .collect();
            let refs: Vec<&[u8]> = moved.iter().map(Vec::as_slice).collect();
            match stride {
                Some(s) => {
                    frames_to_patches(&refs, 3, px, px, s, &mut expected);
                }
                None => frames_to_chw(&refs, 3, px, px, &mut expected),
            }
            assert_eq!(shifted, expected, "stride {stride:?}");
            assert_ne!(shifted, plain);
        }
    }

    #[test]
    fn consecutive_steps_share_observations_and_episodes_add_one() {
        let mut rb = ReplayBuffer::new(100, 2, None, 0.9, 1).expect("rb");
        for t in 0..5 {
            rb.add_transition(
                0,
                0,
                StepRecord {
                    obs: &obs(t as f32, None),
                    action: t,
                    reward: 1.0,
                    next_obs: &obs(t as f32 + 1.0, None),
                    terminated: false,
                    truncated: t == 4,
                },
            )
            .expect("add");
        }
        // 5 steps → 6 observations, not 10.
        assert_eq!(rb.observations(), 6);
        assert_eq!(rb.len(0), 5);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let batch = rb.sample(0, 64, &mut rng).expect("sample");
        let mut b = Batch::default();
        rb.fill_batch(&batch, &mut b);
        for i in 0..b.len {
            assert_eq!(b.next_states[2 * i], b.states[2 * i] + 1.0);
            assert_eq!(b.actions[i] as f32, b.states[2 * i]);
        }
        assert!(rb.sample(1, 4, &mut rng).is_none(), "net 1 has no data");
    }

    #[test]
    fn observation_draws_stay_among_the_oldest_asked_for() {
        let mut rb = ReplayBuffer::new(8, 2, None, 0.9, 1).expect("rb");
        for t in 0..12 {
            let step = StepRecord {
                obs: &obs(t as f32, None),
                action: 0,
                reward: 0.0,
                next_obs: &obs(t as f32 + 1.0, None),
                terminated: false,
                truncated: false,
            };
            rb.add_transition(0, 0, step).expect("add");
        }
        // 13 observations written, the newest 8 held: sequence numbers 5..13.
        let first = rb.written() - rb.observations() as u64;
        assert_eq!((first, rb.observations()), (5, 8));
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let oldest = rb.sample_oldest_observations(400, 3, &mut rng);
        assert!(oldest.iter().all(|&s| (5..8).contains(&s)), "{oldest:?}");
        assert!(
            (5..8).all(|s| oldest.contains(&s)),
            "each of the three drawn"
        );
        // Asking for more than are held draws from all of them, as many as held.
        let all = rb.sample_oldest_observations(400, 100, &mut rng);
        assert!(all.iter().all(|&s| (5..13).contains(&s)));
        assert!((5..13).all(|s| all.contains(&s)));
        assert!(rb.sample_oldest_observations(4, 0, &mut rng).is_empty());
    }

    #[test]
    fn n_step_returns_and_terminal_masks() {
        let mut rb = ReplayBuffer::new(100, 2, None, 0.5, 3).expect("rb");
        // Rewards 1, 2, 4, 8, terminating on the 4th step.
        for (t, r) in [1.0, 2.0, 4.0, 8.0].iter().enumerate() {
            rb.add_transition(
                0,
                1,
                StepRecord {
                    obs: &obs(t as f32, None),
                    action: t as u32,
                    reward: *r,
                    next_obs: &obs(t as f32 + 1.0, None),
                    terminated: t == 3,
                    truncated: false,
                },
            )
            .expect("add");
        }
        let q: Vec<Transition> = rb.queues[1].iter().copied().collect();
        assert_eq!(q.len(), 4);
        // First: 3 steps, bootstrapped γ³ from obs 3.
        assert_eq!(
            (
                q[0].reward,
                q[0].bootstrap,
                rb.state_of(q[0].next_obs).map(|s| s[0])
            ),
            (1.0 + 1.0 + 1.0, 0.125, Some(3.0))
        );
        // Then the terminal flush: 2+2+2, 4+4, 8, none bootstrapped.
        assert_eq!(
            (q[1].reward, q[1].bootstrap),
            (2.0 + 0.5 * 4.0 + 0.25 * 8.0, 0.0)
        );
        assert_eq!((q[2].reward, q[2].bootstrap), (4.0 + 0.5 * 8.0, 0.0));
        assert_eq!((q[3].reward, q[3].bootstrap), (8.0, 0.0));
        // A truncated episode bootstraps its tail.
        let mut rb = ReplayBuffer::new(100, 2, None, 0.5, 1).expect("rb");
        rb.add_transition(
            0,
            0,
            StepRecord {
                obs: &obs(0.0, None),
                action: 0,
                reward: 1.0,
                next_obs: &obs(1.0, None),
                terminated: false,
                truncated: true,
            },
        )
        .expect("add");
        assert_eq!(rb.queues[0][0].bootstrap, 0.5);
    }

    #[test]
    fn ring_wraps_drops_stale_transitions_and_stays_within_memory_bound() {
        let px = 32;
        let cap = 500;
        for channels in [3, 4, 6] {
            let shape = ImageShape {
                channels,
                height_px: px,
                width_px: px,
            };
            let mut rb = ReplayBuffer::with_frames(cap, 2, Some(shape), 0.99, 1).expect("rb");
            for ep in 0..40u32 {
                for t in 0..30u32 {
                    let v = (ep * 100 + t) as f32;
                    rb.add_transition(
                        (ep % 3) as usize,
                        (ep % 2) as usize,
                        StepRecord {
                            obs: &obs_c(v, Some(px), channels),
                            action: t,
                            reward: 0.0,
                            next_obs: &obs_c(v + 1.0, Some(px), channels),
                            terminated: false,
                            truncated: t == 29,
                        },
                    )
                    .expect("add");
                }
            }
            assert_eq!(rb.observations(), cap);
            let raw = rb.frame_bytes_held();
            assert_eq!(raw, cap * px * px * channels);
            assert!(
                rb.memory_bytes() as f64 <= 1.1 * raw as f64,
                "{channels} channels: {} bytes for {raw} frame bytes",
                rb.memory_bytes()
            );
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            for net in 0..2 {
                let batch = rb.sample(net, 256, &mut rng).expect("sample");
                let mut b = Batch::default();
                rb.fill_batch(&batch, &mut b);
                for i in 0..b.len {
                    assert_eq!(b.next_states[2 * i], b.states[2 * i] + 1.0, "s′ follows s");
                    assert_eq!(b.frames.len(), b.len * channels * px * px);
                }
            }
            // A frame of another channel count is refused, naming both counts.
            let e = rb
                .add_transition(
                    0,
                    0,
                    StepRecord {
                        obs: &obs_c(0.0, Some(px), 3 + channels % 3 + 1),
                        action: 0,
                        reward: 0.0,
                        next_obs: &obs_c(1.0, Some(px), channels),
                        terminated: false,
                        truncated: false,
                    },
                )
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(e.contains(&format!("of {channels}")), "{e}");
        }
    }

    #[test]
    fn sampling_is_seeded_and_save_load_round_trips() {
        let shape = ImageShape {
            channels: 6,
            height_px: 16,
            width_px: 16,
        };
        let mut rb = ReplayBuffer::with_frames(64, 2, Some(shape), 0.9, 2).expect("rb");
        for t in 0..100u32 {
            rb.add_transition(
                t as usize % 2,
                t as usize % 2,
                StepRecord {
                    obs: &obs_c(t as f32, Some(16), 6),
                    action: t,
                    reward: 0.5,
                    next_obs: &obs_c(t as f32 + 0.5, Some(16), 6),
                    terminated: t % 7 == 0,
                    truncated: false,
                },
            )
            .expect("add");
        }
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("replay.bin");
        rb.save(&path).expect("save");
        let mut back = ReplayBuffer::load(&path).expect("load");
        assert!(back.same_contents(&rb));
        let mut r1 = ChaCha8Rng::seed_from_u64(1);
        let mut r2 = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(rb.sample(0, 32, &mut r1), back.sample(0, 32, &mut r2));
    }

    /// Rewrites the JSON header of a saved replay file with `edit` (the payload stays).
    fn edit_header(path: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
        let bytes = std::fs::read(path).expect("read");
        let len = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes")) as usize;
        let mut header: serde_json::Value =
            serde_json::from_slice(&bytes[16..16 + len]).expect("header");
        edit(&mut header);
        let json = serde_json::to_vec(&header).expect("json");
        let mut out = bytes[..8].to_vec();
        out.extend_from_slice(&(json.len() as u64).to_le_bytes());
        out.extend_from_slice(&json);
        out.extend_from_slice(&bytes[16 + len..]);
        std::fs::write(path, out).expect("write");
    }

    #[test]
    fn a_damaged_checkpoint_header_is_refused_by_name_before_allocating() {
        let mut rb = ReplayBuffer::new(8, 2, Some((16, 16)), 0.9, 2).expect("rb");
        for t in 0..12u32 {
            let (o, o2) = (obs(t as f32, Some(16)), obs(t as f32 + 0.5, Some(16)));
            let step = StepRecord {
                obs: &o,
                action: t,
                reward: 0.5,
                next_obs: &o2,
                terminated: t % 5 == 4,
                truncated: false,
            };
            rb.add_transition(0, t as usize % 2, step).expect("add");
        }
        let dir = tempfile::tempdir().expect("tmp");
        let good = dir.path().join("good.bin");
        rb.save(&good).expect("save");
        type Edit = fn(&mut serde_json::Value);
        let cases: [(&str, Edit); 7] = [
            ("capacity 18446744073709551615", |h| {
                h["capacity"] = u64::MAX.into()
            }),
            ("frames of 1000000000000×16 px", |h| {
                h["frame_width_px"] = 1_000_000_000_000u64.into()
            }),
            ("state values and", |h| {
                h["states_len"] = (1u64 << 40).into()
            }),
            ("state values and", |h| h["written"] = 3.into()),
            ("the header describes", |h| {
                h["queue_lens"][0] = (1u64 << 50).into()
            }),
            ("stream 0 refers to an observation past", |h| {
                h["streams"][0]["last"] = 1_000_000.into()
            }),
            (
                "stream 0 refers to",
                |h| {
                    h["streams"][0]["pending"] =
                        serde_json::json!([{"obs": 0, "action": 0, "reward": 0.0, "net": 7}])
                },
            ),
        ];
        for (i, (message, edit)) in cases.into_iter().enumerate() {
            let path = dir.path().join(format!("case-{i}.bin"));
            std::fs::copy(&good, &path).expect("copy");
            edit_header(&path, edit);
            match ReplayBuffer::load(&path) {
                Err(RlError::Format {
                    path: p,
                    message: m,
                }) => {
                    assert_eq!(p, path);
                    assert!(m.starts_with("damaged replay checkpoint: "), "{m}");
                    assert!(m.contains(message), "case {i}: {m}");
                }
                other => panic!("case {i}: {other:?}"),
            }
        }
        // A transition that points past what was written, and a truncated file.
        let path = dir.path().join("index.bin");
        let mut bytes = std::fs::read(&good).expect("read");
        let n = bytes.len();
        bytes[n - TRANSITION_BYTES..n - TRANSITION_BYTES + 8]
            .copy_from_slice(&1000u64.to_le_bytes());
        std::fs::write(&path, &bytes).expect("write");
        let e = ReplayBuffer::load(&path).expect_err("index");
        assert!(e.to_string().contains("joins observations 1000 and"), "{e}");
        std::fs::write(&path, &bytes[..n - 1]).expect("write");
        let e = ReplayBuffer::load(&path).expect_err("truncated");
        assert!(e.to_string().contains("the header describes"), "{e}");
        assert!(ReplayBuffer::load(&good).expect("good").same_contents(&rb));
    }

    #[test]
    fn a_ring_bigger_than_the_machine_is_refused_by_its_field() {
        if super::super::config::check_memory("x", u128::MAX).is_ok() {
            return; // no /proc/meminfo here: nothing to compare with
        }
        let e = ReplayBuffer::new(1 << 30, 1 << 20, Some((64, 64)), 0.9, 1).expect_err("huge");
        assert!(e.to_string().contains("replay_capacity needs about"), "{e}");
        assert!(e.to_string().contains("above this machine's"), "{e}");
    }

    #[test]
    fn wrong_shapes_are_refused() {
        let mut rb = ReplayBuffer::new(10, 2, Some((16, 16)), 0.9, 1).expect("rb");
        assert!(
            rb.add_transition(
                0,
                0,
                StepRecord {
                    obs: &obs(0.0, None),
                    action: 0,
                    reward: 0.0,
                    next_obs: &obs(1.0, Some(16)),
                    terminated: false,
                    truncated: false
                }
            )
            .is_err()
        );
        assert!(
            rb.add_transition(
                0,
                0,
                StepRecord {
                    obs: &obs(0.0, Some(8)),
                    action: 0,
                    reward: 0.0,
                    next_obs: &obs(1.0, Some(16)),
                    terminated: false,
                    truncated: false
                }
            )
            .is_err()
        );
        assert!(
            rb.add_transition(
                0,
                2,
                StepRecord {
                    obs: &obs(0.0, Some(16)),
                    action: 0,
                    reward: 0.0,
                    next_obs: &obs(1.0, Some(16)),
                    terminated: false,
                    truncated: false
                }
            )
            .is_err()
        );
    }
}
