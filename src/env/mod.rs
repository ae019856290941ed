//! The `Env` trait every simulator and the playback environment implement, the observation
//! and step-result types, seed derivation, vectorised environments (`vec_env`), the
//! task-independent policies (`policy`) and the camera stacks of image observations
//! (`image`: `ImageInput`, the depth-to-`u8` quantisation).
//!
//! This module owns the *vocabulary* of interaction only. It owns no simulator (those live in
//! `crate::sim`, which builds on this module, together with the name registry `make_env`), no
//! reward function and no storage: it never uses `crate::store`, `crate::sim` or `crate::cli`.

pub mod image;
pub mod latency;
pub mod policy;
pub mod vec_env;

use std::fmt;
use std::str::FromStr;

use crate::spec::{CameraSpec, EnvSpec};

pub use image::{ImageInput, depth_to_u8, write_png_rgb8};
pub use latency::Latency;
pub use policy::{ConstantPolicy, OuConfig, OuNoise, OuNoisePolicy, Policy, UniformRandomPolicy};
pub use vec_env::{VecEnv, VecStep, slot_seed};

/// What an environment puts in its observations besides the state vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObsMode {
    /// The state vector only; nothing is rendered unless `render` is called.
    #[default]
    State,
    /// An image every step — the default camera's RGB, or the `ImageInput` camera stack the
    /// environment was built with (the state vector is still filled in).
    Image,
    /// Image and state vector.
    Mixed,
}

impl ObsMode {
    /// Whether observations in this mode carry an image.
    pub fn has_image(self) -> bool {
        matches!(self, ObsMode::Image | ObsMode::Mixed)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            ObsMode::State => "state",
            ObsMode::Image => "image",
            ObsMode::Mixed => "mixed",
        }
    }
}

impl fmt::Display for ObsMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ObsMode {
    type Err = EnvError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "state" => Ok(ObsMode::State),
            "image" => Ok(ObsMode::Image),
            "mixed" => Ok(ObsMode::Mixed),
            other => Err(EnvError::InvalidOption(format!(
                "observation mode {other:?} is not one of state, image, mixed"
            ))),
        }
    }
}

/// One image observation: `channels` `u8` values per pixel, interleaved (HWC), row-major,
/// `channels * width_px * height_px` bytes. RGB24 (3 channels) for a mono camera; the camera
/// stacks of `ImageInput` otherwise (layout in `env::image`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Frame {
    pub width_px: u32,
    pub height_px: u32,
    pub channels: u32,
    pub pixels: Vec<u8>,
}

impl Frame {
    /// A black RGB frame of the camera's size.
    pub fn for_camera(camera: &CameraSpec) -> Self {
        Self::black(camera.width_px, camera.height_px, 3)
    }

    /// A black frame of `channels` channels.
    pub fn black(width_px: u32, height_px: u32, channels: u32) -> Self {
        Self {
            width_px,
            height_px,
            channels,
            pixels: vec![0; width_px as usize * height_px as usize * channels as usize],
        }
    }

    /// Whether the frame has this shape (and as many bytes as the shape says).
    pub fn has_shape(&self, width_px: u32, height_px: u32, channels: u32) -> bool {
        (self.width_px, self.height_px, self.channels) == (width_px, height_px, channels)
            && self.pixels.len() == width_px as usize * height_px as usize * channels as usize
    }
}

/// What the agent sees after a reset or a step.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation {
    /// The state vector (`spec().state_dim` entries), present in every mode.
    pub state: Vec<f32>,
    /// The image in image and mixed mode (the default camera's RGB, or the camera stack the
    /// environment was built with); `None` in state mode.
    pub image: Option<Frame>,
}

/// Task-independent facts about a step besides reward and episode end.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct StepInfo {
    /// Whether the task is solved in the state reached by this step (needle: every gate
    /// passed, none failed).
    pub success: bool,
    /// Index of the state reached by this step: 1 for the first step after a reset.
    pub step_index: u32,
}

/// The result of one environment step.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Step {
    /// Observation of the state reached by this step.
    pub observation: Observation,
    pub reward: f64,
    /// The episode ended in a terminal state (success, failure): do not bootstrap.
    pub terminated: bool,
    /// The episode was cut by the time limit while not terminal: bootstrap.
    pub truncated: bool,
    /// The continuous action actually executed: the bin values of `action_index`.
    pub executed_action: Vec<f64>,
    /// The discrete action index that was asked for.
    pub action_index: u32,
    pub info: StepInfo,
}

impl Step {
    /// Whether the episode is over (terminated or truncated).
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// An environment: a simulator (or, later, a playback of stored episodes) behind a discrete
/// action space. Object safe, so environments travel as `Box<dyn Env>`.
///
/// The `*_into` methods are the primitive ones and reuse the caller's buffers; `reset` and
/// `step` are conveniences that allocate a fresh result.
pub trait Env: Send {
    /// The environment's interface: spaces, time limit, sim-state record layout.
    fn spec(&self) -> &EnvSpec;

    /// The cameras `render` can draw, the first being the one image observations use.
    fn cameras(&self) -> &[CameraSpec];

    /// What observations carry besides the state vector.
    fn mode(&self) -> ObsMode;

    /// Name of the reward function used for `Step::reward` (e.g. `v1`).
    fn reward_version(&self) -> &str;

    /// Starts a new episode; every random draw of the episode comes from `seed` alone.
    fn reset_into(&mut self, seed: u64, observation: &mut Observation);

    /// Advances one step with a flat discrete action index.
    ///
    /// Fails with `ActionOutOfRange` for an index outside `spec().action`, and with
    /// `NeedsReset` before the first reset or after the episode has ended.
    fn step_into(&mut self, action_index: u32, out: &mut Step) -> Result<(), EnvError>;

    /// The flat simulator-state record of the current state, in `spec().sim_state_fields`
    /// order. Every value is exactly representable in its field's dtype.
    fn sim_state(&self, out: &mut Vec<f64>);

    /// Draws the current state with `camera` into `out` (RGB24, row-major).
    fn render(&mut self, camera: &str, out: &mut [u8]) -> Result<(), EnvError>;

    /// The auxiliary regression target of the current state, for a learner's auxiliary loss
    /// (surgery: needle tip and current target in the camera frame); `None` where the
    /// environment has none.
    fn aux_target(&self) -> Option<Vec<f32>> {
        None
    }

    /// Starts a new episode and returns its first observation.
    fn reset(&mut self, seed: u64) -> Observation {
        let mut observation = Observation::default();
        self.reset_into(seed, &mut observation);
        observation
    }

    /// Advances one step and returns a freshly allocated result.
    fn step(&mut self, action_index: u32) -> Result<Step, EnvError> {
        let mut out = Step::default();
        self.step_into(action_index, &mut out)?;
        Ok(out)
    }
}

/// Errors of environments, their registry and their policies.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown environment {name:?} (known: {known})")]
    UnknownEnv { name: String, known: String },
    #[error("unknown policy {name:?} (known: {known})")]
    UnknownPolicy { name: String, known: String },
    #[error("unknown reward version {version:?} for {task} (known: {known})")]
    UnknownReward {
        task: String,
        version: String,
        known: String,
    },
    #[error("action index {index} is out of range: this environment has actions 0..{n_actions}")]
    ActionOutOfRange { index: u32, n_actions: u32 },
    #[error("the episode has ended or was never started: call reset before step")]
    NeedsReset,
    #[error("camera stack {input}: {source_name} has no {missing} camera (it has: {known})")]
    MissingCamera {
        input: ImageInput,
        source_name: String,
        missing: &'static str,
        known: String,
    },
    /// A stored episode lacks the reward version asked for.
    #[error("episode {episode} has no reward version {version:?} (it has: {has}): {}", dataset.display())]
    MissingRewardVersion {
        episode: u64,
        version: String,
        has: String,
        dataset: std::path::PathBuf,
    },
    #[error("camera stack {text:?} is not one of mono, stereo, mono,depth")]
    UnknownCameraStack { text: String },
    /// A depth camera recorded before cameras carried their depth range.
    #[error(
        "camera stack {input} needs the depth range of depth camera {camera}, which was recorded before hbl stored them (record it again): {source_name}"
    )]
    NoDepthRange {
        input: ImageInput,
        camera: String,
        source_name: String,
    },
    #[error("unknown camera {name:?} (this environment has: {known})")]
    UnknownCamera { name: String, known: String },
    #[error("frame buffer of {got} bytes for camera {camera}, which needs {want}")]
    FrameSize {
        camera: String,
        got: usize,
        want: usize,
    },
    #[error("sim-state record has {got} values, expected {want}")]
    RecordLength { got: usize, want: usize },
    #[error("sim-state field {field} holds {value}, which is not a valid {expected}")]
    RecordValue {
        field: String,
        value: f64,
        expected: String,
    },
    #[error("invalid option: {0}")]
    InvalidOption(String),
    /// A simulator-specific failure (a level file that does not parse, …), kept whole so
    /// its message names the file and line.
    #[error(transparent)]
    Sim(Box<dyn std::error::Error + Send + Sync + 'static>),
}

/// Mixes a seed with a stream number into an independent seed (SplitMix64 finaliser over
/// both), so that one run seed fans out into per-environment, per-episode and per-policy
/// streams that do not depend on thread count or scheduling.
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(17);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Stream numbers used with `derive_seed`, so that the environment and the policy of one
/// episode never share a random stream.
pub mod streams {
    /// Seed of episode `k` of a run: `derive_seed(run_seed, EPISODE + k)`.
    pub const EPISODE: u64 = 0x0100_0000;
    /// Seed of the policy of an episode: `derive_seed(episode_seed, POLICY)`.
    pub const POLICY: u64 = 0x0200_0000;
    /// Seed of slot `i` of a vectorised environment: `derive_seed(run_seed, VEC_SLOT + i)`.
    pub const VEC_SLOT: u64 = 0x0300_0000;
}

/// The seed of episode `episode_index` of a run started with `run_seed`.
pub fn episode_seed(run_seed: u64, episode_index: u64) -> u64 {
    derive_seed(run_seed, streams::EPISODE.wrapping_add(episode_index))
}

/// The seed a policy is reset with for the episode whose seed is `episode_seed`.
pub fn policy_seed(episode_seed: u64) -> u64 {
    derive_seed(episode_seed, streams::POLICY)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derived_seeds_differ_by_stream_and_seed() {
        let a = derive_seed(1, 0);
        assert_ne!(a, derive_seed(1, 1));
        assert_ne!(a, derive_seed(2, 0));
        assert_eq!(a, derive_seed(1, 0));
        assert_ne!(episode_seed(7, 0), policy_seed(episode_seed(7, 0)));
    }

    #[test]
    fn obs_mode_parses_and_rejects() {
        assert_eq!("mixed".parse::<ObsMode>().ok(), Some(ObsMode::Mixed));
        let err = "rgb"
            .parse::<ObsMode>()
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("\"rgb\""), "{err}");
    }
}
