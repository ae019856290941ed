//! Needle Master (NMRL), the paper's fast 2D environment (spec §2), behind the `Env` trait:
//! a needle moving at 50 px per step on a 1920 × 1080 canvas, steered in 51 bins of ±π/4,
//! through gates with end caps, over light and deep tissue, for at most 150 steps.
//!
//! `NeedleEnv` ties together the level (`level`, `import`, `random_level`), the kinematics
//! and rules (`dynamics`), the sim-state record (`record`), the rewards (`reward`), the
//! renderer (`render`) and the scripted expert (`expert`). It renders only when an image is
//! asked for. It draws random numbers only for `needle:random` levels, from a stream seeded by
//! the episode seed alone. It knows nothing of the store or the command line.
//!
//! Deliberate differences from the reference (spec §9): tissue acts (damping, damage, deep
//! tissue and damage over 100 are fatal); the executed action is the bin value; success means
//! every gate passed; the time limit truncates after 150 steps (the reference's `t > 150` let a
//! 151st step run and called it done). Kept from the reference: an episode whose last gate was
//! resolved ends one step later, when the step finds no gate left (event `Done`, reward 0
//! besides tissue terms).

pub mod dynamics;
pub mod expert;
pub mod geometry;
pub mod import;
pub mod level;
pub mod random_level;
pub mod record;
pub mod render;
pub mod reward;

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::env::{Env, EnvError, Frame, ImageInput, ObsMode, Observation, Step};
use crate::spec::{ActionDim, ActionSpec, CameraSpec, EnvSpec};

pub use dynamics::NeedleSim;
pub use expert::{ExpertConfig, NeedleExpert};
pub use level::{Level, LevelError};
pub use random_level::RandomLevelConfig;
pub use record::{GateEvent, GateStatus, Record};
pub use reward::RewardFn;

/// Version of the needle dynamics and record layout (`EnvSpec::version`).
pub const NEEDLE_ENV_VERSION: u32 = 1;
/// Steering bins.
pub const STEER_BINS: u32 = 51;
/// Time limit in steps (reaching it truncates).
pub const MAX_STEPS: u32 = 150;
/// Simulated time per step: the reference records video at 5 steps per second.
pub const CONTROL_PERIOD_NS: u64 = 200_000_000;
/// Name of the RGB camera.
pub const CAMERA: &str = "rgb";
/// Default camera side, px.
pub const DEFAULT_IMAGE_SIZE_PX: u32 = 224;

/// Where each episode's level comes from.
#[derive(Debug, Clone)]
pub enum LevelSource {
    /// The same level every episode.
    Fixed(Arc<Level>),
    /// A fresh random level per episode, drawn from the episode seed.
    Random(RandomLevelConfig),
}

impl LevelSource {
    /// A level with the canvas and tissue a policy may rely on before any reset.
    pub fn template(&self) -> Arc<Level> {
        match self {
            LevelSource::Fixed(level) => level.clone(),
            LevelSource::Random(config) => Arc::new(config.empty_level()),
        }
    }
}

/// Construction options of a needle environment.
#[derive(Debug, Clone, PartialEq)]
pub struct NeedleOptions {
    pub mode: ObsMode,
    /// Side of the square RGB camera, px (even, 16..=8192).
    pub image_size_px: u32,
    /// Cameras of image observations: only `Mono` (the one `rgb` camera) is served.
    pub image_input: ImageInput,
    /// Reward function version for `Step::reward`.
    pub reward_version: String,
}

impl Default for NeedleOptions {
    fn default() -> Self {
        Self {
            mode: ObsMode::State,
            image_size_px: DEFAULT_IMAGE_SIZE_PX,
            image_input: ImageInput::Mono,
            reward_version: "v1".into(),
        }
    }
}

/// The needle action space: one dimension `steer`, 51 bins over [−1, 1] (dw = a·π/4).
pub fn action_spec() -> ActionSpec {
    ActionSpec {
        dims: vec![ActionDim {
            name: "steer".into(),
            bins: STEER_BINS,
            low: -1.0,
            high: 1.0,
        }],
    }
}

/// The spec of a needle environment registered as `name`.
pub fn env_spec(name: &str) -> EnvSpec {
    EnvSpec {
        name: name.into(),
        version: NEEDLE_ENV_VERSION,
        state_dim: 6,
        state_names: [
            "needle_x_norm",
            "needle_y_up_norm",
            "needle_heading_turns",
            "gate_x_norm",
            "gate_y_up_norm",
            "gate_angle_turns",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
        action: action_spec(),
        control_period_ns: CONTROL_PERIOD_NS,
        max_steps: MAX_STEPS,
        sim_state_fields: Record::fields(),
    }
}

/// The Needle Master environment.
pub struct NeedleEnv {
    spec: EnvSpec,
    cameras: Vec<CameraSpec>,
    mode: ObsMode,
    source: LevelSource,
    sim: NeedleSim,
    renderer: Option<render::Renderer>,
    reward: RewardFn,
    reward_version: String,
    /// Record of the current state (the previous one for the next step's reward).
    current: Record,
    episode_active: bool,
}

impl NeedleEnv {
    /// An environment named `name` over `source`; call `reset` before stepping.
    pub fn new(name: &str, source: LevelSource, options: &NeedleOptions) -> Result<Self, EnvError> {
        let spec = env_spec(name);
        spec.validate().map_err(EnvError::InvalidOption)?;
        let camera = CameraSpec::rgb(CAMERA, options.image_size_px, options.image_size_px);
        camera.validate().map_err(EnvError::InvalidOption)?;
        if options.mode.has_image() {
            // Needle Master has one RGB camera: stereo and depth stacks are refused here.
            options
                .image_input
                .select(std::slice::from_ref(&camera), name)?;
        }
        let reward = reward::entry(&options.reward_version)?.live;
        let sim = NeedleSim::new(source.template());
        let current = sim.record();
        Ok(Self {
            spec,
            cameras: vec![camera],
            mode: options.mode,
            source,
            sim,
            renderer: None,
            reward,
            reward_version: options.reward_version.clone(),
            current,
            episode_active: false,
        })
    }

    /// The simulator (level, pose, thread) of the current episode.
    pub fn sim(&self) -> &NeedleSim {
        &self.sim
    }

    /// The decoded record of the current state.
    pub fn record(&self) -> &Record {
        &self.current
    }

    fn render_into(&mut self, out: &mut [u8]) -> Result<(), EnvError> {
        let camera = &self.cameras[0];
        let want = camera.frame_bytes();
        if out.len() != want {
            return Err(EnvError::FrameSize {
                camera: camera.name.clone(),
                got: out.len(),
                want,
            });
        }
        if self.renderer.is_none() {
            self.renderer = render::Renderer::new(camera.width_px, camera.height_px);
        }
        let Some(renderer) = self.renderer.as_mut() else {
            return Err(EnvError::InvalidOption(format!(
                "camera {} cannot be allocated",
                camera.name
            )));
        };
        renderer.render(&self.sim, out);
        Ok(())
    }

    fn observe(&mut self, observation: &mut Observation) {
        self.sim.write_state(&mut observation.state);
        if self.mode.has_image() {
            let camera = &self.cameras[0];
            let frame = observation
                .image
                .get_or_insert_with(|| Frame::for_camera(camera));
            if !frame.has_shape(camera.width_px, camera.height_px, 3) {
                *frame = Frame::for_camera(camera);
            }
            let mut rgb = std::mem::take(&mut frame.pixels);
            // The size was just checked, so this cannot fail.
            let _ = self.render_into(&mut rgb);
            if let Some(frame) = observation.image.as_mut() {
                frame.pixels = rgb;
            }
        } else {
            observation.image = None;
        }
    }
}

impl Env for NeedleEnv {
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
        &self.reward_version
    }

    fn reset_into(&mut self, seed: u64, observation: &mut Observation) {
        let level = match &self.source {
            LevelSource::Fixed(level) => level.clone(),
            LevelSource::Random(config) => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                Arc::new(random_level::random_level(config, &mut rng))
            }
        };
        self.sim.reset(level);
        self.current = self.sim.record();
        self.episode_active = true;
        self.observe(observation);
    }

    fn step_into(&mut self, action_index: u32, out: &mut Step) -> Result<(), EnvError> {
        let n_actions = self.spec.action.n_actions();
        if action_index >= n_actions {
            return Err(EnvError::ActionOutOfRange {
                index: action_index,
                n_actions,
            });
        }
        if !self.episode_active {
            return Err(EnvError::NeedsReset);
        }
        let steer = self.spec.action.dims[0].value(action_index);
        out.executed_action.clear();
        out.executed_action.push(steer);
        out.action_index = action_index;

        self.sim.advance(steer);
        let record = self.sim.record();
        out.reward = (self.reward)(&self.current, &record, &out.executed_action);
        out.terminated = reward::terminated(&record);
        out.truncated = !out.terminated && self.sim.step_index() >= self.spec.max_steps;
        out.info.success = record.all_gates_passed();
        out.info.step_index = self.sim.step_index();
        self.current = record;
        self.episode_active = !(out.terminated || out.truncated);
        self.observe(&mut out.observation);
        Ok(())
    }

    fn sim_state(&self, out: &mut Vec<f64>) {
        out.clear();
        self.current.write_values(out);
    }

    fn render(&mut self, camera: &str, out: &mut [u8]) -> Result<(), EnvError> {
        if camera != CAMERA {
            return Err(EnvError::UnknownCamera {
                name: camera.into(),
                known: CAMERA.into(),
            });
        }
        self.render_into(out)
    }
}
