//! Surgery 3D: the paper's dVSS reach and suture tasks on an open simulator — a tool holding
//! a curved suture needle over a deformable tissue pad, seen by an endoscope (mono, stereo,
//! depth), behind the `Env` trait.
//!
//! `SurgeryEnv` ties together the rigid bodies on rapier3d (`scene`: jaws, shaft, needle, the
//! breakable grasp joint), the tissue (`tissue`: dents, pierce, channel, tearing damage), the
//! fixed geometry and cameras (`geometry`), the sim-state record (`record`), the rewards
//! (`reward`), the rasteriser (`render`) and the scripted experts (`expert`).
//!
//! Tasks: `surgery:reach` — the needle starts held at a fixed pose, a target is drawn
//! uniformly over the tissue surface from the episode seed, the tip must come within 2 mm;
//! 27 actions (x, y, z steps of −`step_mm`, 0, +`step_mm`, executed values in mm). `surgery:suture` — the needle starts
//! 5 mm above the ingress target (±1 mm in x and y from the seed); the tip must pierce at the
//! ingress and leave through the egress 8 mm away; 81 actions (the reach ones × a roll of −1,
//! 0, +1 × `rotation_step_rad` about the needle's arc axis, which drives the tip along its
//! arc). Phases 1 (outside), 2 (inserted), 3 (exited: success). Both: 100 steps at most
//! (truncation), 100 ms of simulated time per step.
//!
//! Observations: a 22-float state vector in the camera frame (x right, y down, z forward;
//! positions in cm) in every mode — its first `MINIMAL_STATE_LEN` entries (tool pose, grasp)
//! are the minimal state of `mixed` mode — plus, in `image` and `mixed` mode, the camera stack
//! of `SurgeryOptions::image_input`: `rgb` (3 channels), `left` + `right` (6) or `rgb` + depth
//! quantised to `u8` by `env::depth_to_u8` over `geometry::DEPTH_IMAGE_NEAR_MM..FAR_MM` (4);
//! only the cameras of the stack are rendered. Cameras: `rgb` (centre eye), `left` and `right`
//! (stereo, 5 mm apart), `depth` (centre eye, f32 mm). The auxiliary target of the learner's
//! auxiliary loss is the tip and the current target in the camera frame
//! (`SurgeryEnv::aux_target_into`, `Env::aux_target`).
//!
//! Deliberate differences from the reference (spec §6): the executed action is the bin value
//! (the all-zero action is allowed and recorded as executed); rotation is allowed in every
//! phase; rewards follow the paper's equations and constants, not the reference code's.

pub mod expert;
pub mod geometry;
pub mod record;
pub mod render;
pub mod reward;
pub mod scene;
pub mod tissue;

use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::DVec3;

use crate::env::image::{depth_bytes_to_u8, interleave};
use crate::env::{Env, EnvError, Frame, ImageInput, ObsMode, Observation, Step};
use crate::spec::{ActionDim, ActionSpec, CameraSpec, DepthRange, EnvSpec};

pub use expert::{SurgeryExpert, SurgeryExpertConfig};
pub use geometry::{Camera, Eye};
pub use record::Record;
pub use reward::{ReachV1Params, SutureV1Params};
pub use scene::PhysicsParams;
pub use tissue::TissueParams;

use geometry::{NEEDLE_RADIUS_MM, NEEDLE_SAMPLES, arc_point_local, entry_roll_rad, sample_phi, v};
use record::{PHASE_EXITED, PHASE_INSERTED, PHASE_OUTSIDE};
use render::{Output, Renderer, SceneView};
use scene::{Command, NeedlePose, PhysicsStep, Scene};
use tissue::{Channel, Tissue};

/// Version of the surgery dynamics and record layout (`EnvSpec::version`).
pub const SURGERY_ENV_VERSION: u32 = 1;
/// Time limit in steps (the reference's `max_steps`).
pub const MAX_STEPS: u32 = 100;
/// Simulated time per step.
pub const CONTROL_PERIOD_NS: u64 = 100_000_000;
/// Camera names: `rgb` first (image observations use it).
pub const CAMERA_RGB: &str = "rgb";
pub const CAMERA_LEFT: &str = "left";
pub const CAMERA_RIGHT: &str = "right";
pub const CAMERA_DEPTH: &str = "depth";
/// Default camera side, px; the largest accepted.
pub const DEFAULT_IMAGE_SIZE_PX: u32 = 224;
pub const MAX_IMAGE_SIZE_PX: u32 = 4096;
/// Length of the state vector and of its minimal (mixed-mode) prefix.
pub const STATE_DIM: usize = 22;
pub const MINIMAL_STATE_LEN: usize = 5;
/// Length of the auxiliary target vector.
pub const AUX_TARGET_LEN: usize = 6;
/// Reach: fixed start of the needle tip, world mm.
pub const REACH_START_TIP_MM: [f64; 3] = [10.0, -12.0, 14.0];
/// Reach: targets are drawn uniformly over `|x|, |y| <= this` on the surface, mm.
pub const REACH_TARGET_HALF_MM: f64 = 20.0;
/// Suture: ingress and egress targets, world mm.
pub const SUTURE_INGRESS_MM: [f64; 3] = [4.0, 0.0, 0.0];
pub const SUTURE_EGRESS_MM: [f64; 3] = [-4.0, 0.0, 0.0];
/// Suture: the tip starts this far above the ingress target, mm, jittered by up to ±this in
/// x and y.
pub const SUTURE_START_HEIGHT_MM: f64 = 5.0;
pub const SUTURE_START_JITTER_MM: f64 = 1.0;

/// The two tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    Reach,
    Suture,
}

impl Task {
    /// The task of a registry name (`surgery:reach`, `surgery:suture`).
    pub fn from_env_name(name: &str) -> Result<Task, EnvError> {
        match name {
            "surgery:reach" => Ok(Task::Reach),
            "surgery:suture" => Ok(Task::Suture),
            _ => Err(EnvError::UnknownEnv {
                name: name.into(),
                known: "surgery:reach, surgery:suture".into(),
            }),
        }
    }

    pub fn env_name(self) -> &'static str {
        match self {
            Task::Reach => "surgery:reach",
            Task::Suture => "surgery:suture",
        }
    }
}

/// Rules of the task (pierce, tearing, target radii), all in mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RuleParams {
    /// The tip pierces once pressed this far below the rest surface while pointing down.
    pub pierce_depth_mm: f64,
    /// ... with at least this downward component of its direction.
    pub pierce_min_downward: f64,
    /// Inserted needle points may deviate this far from the channel without tearing.
    pub tear_yield_mm: f64,
    /// Reach: success radius around the target.
    pub reach_radius_mm: f64,
    /// Suture: a pierce farther than this from the ingress is a penetration error; a tip
    /// coming out within this of its entry is withdrawn (phase regression).
    pub ingress_radius_mm: f64,
    /// Suture: a tip coming out within this of the egress completes the task.
    pub egress_radius_mm: f64,
    /// The jaws pressing this far below the rest surface is a penetration error.
    pub jaw_penetration_mm: f64,
}

impl Default for RuleParams {
    fn default() -> Self {
        Self {
            pierce_depth_mm: 0.8,
            pierce_min_downward: 0.5,
            tear_yield_mm: 0.25,
            reach_radius_mm: 2.0,
            ingress_radius_mm: 2.0,
            egress_radius_mm: 2.0,
            jaw_penetration_mm: 1.0,
        }
    }
}

/// Construction options of a surgery environment.
#[derive(Debug, Clone, PartialEq)]
pub struct SurgeryOptions {
    pub mode: ObsMode,
    /// Side of the square cameras, px (even, 16..=4096).
    pub image_size_px: u32,
    /// Cameras stacked into image observations (image and mixed modes; default mono).
    pub image_input: ImageInput,
    /// Reward function version for `Step::reward`.
    pub reward_version: String,
    /// Translation per unit action, mm (finite, positive; default 1).
    pub step_mm: f64,
    /// Roll per unit action (suture), rad (finite, positive; default 0.1).
    pub rotation_step_rad: f64,
    /// Wall-clock sleep per step, ms (the paper's simulator: 600).
    pub sim_latency_ms: u64,
    /// Wall-clock sleep per reset, ms (the paper's simulator: 1500).
    pub reset_latency_ms: u64,
    pub tissue: TissueParams,
    pub physics: PhysicsParams,
    pub rules: RuleParams,
}

impl Default for SurgeryOptions {
    fn default() -> Self {
        Self {
            mode: ObsMode::State,
            image_size_px: DEFAULT_IMAGE_SIZE_PX,
            image_input: ImageInput::Mono,
            reward_version: "v1".into(),
            step_mm: 1.0,
            rotation_step_rad: 0.1,
            sim_latency_ms: 0,
            reset_latency_ms: 0,
            tissue: TissueParams::default(),
            physics: PhysicsParams::default(),
            rules: RuleParams::default(),
        }
    }
}

impl SurgeryOptions {
    /// Checks sizes, steps and tuning; the message names the option.
    pub fn validate(&self) -> Result<(), EnvError> {
        let bad = |m: String| Err(EnvError::InvalidOption(m));
        if self.image_size_px == 0 || self.image_size_px > MAX_IMAGE_SIZE_PX {
            return bad(format!(
                "image size {} px is outside 1..={MAX_IMAGE_SIZE_PX}",
                self.image_size_px
            ));
        }
        if !(self.step_mm.is_finite() && self.step_mm > 0.0) {
            return bad(format!(
                "step size {} mm is not finite and positive",
                self.step_mm
            ));
        }
        if !(self.rotation_step_rad.is_finite() && self.rotation_step_rad > 0.0) {
            return bad(format!(
                "rotation step {} rad is not finite and positive",
                self.rotation_step_rad
            ));
        }
        if self.tissue.nodes < 3 || self.tissue.nodes > 513 {
            return bad(format!(
                "tissue grid of {} nodes per side is outside 3..=513",
                self.tissue.nodes
            ));
        }
        if self.physics.substeps == 0 || self.physics.substeps > 64 {
            return bad(format!(
                "{} physics substeps is outside 1..=64",
                self.physics.substeps
            ));
        }
        Ok(())
    }
}

/// The action space of a task: `dx`, `dy`, `dz`, 3 bins over [−`step_mm`, `step_mm`] — the
/// executed values are the translation in mm, so a dataset's spec records the step size it
/// was recorded with — and for suture `droll`, 3 bins over [−1, 1] (× the rotation step).
pub fn action_spec(task: Task, step_mm: f64) -> ActionSpec {
    let names: &[&str] = match task {
        Task::Reach => &["dx", "dy", "dz"],
        Task::Suture => &["dx", "dy", "dz", "droll"],
    };
    ActionSpec {
        dims: names
            .iter()
            .map(|n| {
                let half = if *n == "droll" { 1.0 } else { step_mm };
                ActionDim {
                    name: (*n).into(),
                    bins: 3,
                    low: -half,
                    high: half,
                }
            })
            .collect(),
    }
}

/// Names of the state vector entries.
pub fn state_names() -> Vec<String> {
    let mut names = Vec::with_capacity(STATE_DIM);
    let xyz = |names: &mut Vec<String>, what: &str| {
        for a in ["x", "y", "z"] {
            names.push(format!("{what}_{a}_cam_cm"));
        }
    };
    xyz(&mut names, "tool");
    names.push("tool_roll_rad".into());
    names.push("grasped".into());
    xyz(&mut names, "tip");
    xyz(&mut names, "needle_end");
    for a in ["x", "y", "z"] {
        names.push(format!("needle_axis_{a}_cam"));
    }
    xyz(&mut names, "target_in");
    xyz(&mut names, "target_out");
    names.push("phase".into());
    names.push("inserted".into());
    names
}

/// The spec of a surgery task at a step size (mm per translation step; 1 by default).
pub fn env_spec(task: Task, step_mm: f64) -> EnvSpec {
    EnvSpec {
        name: task.env_name().into(),
        version: SURGERY_ENV_VERSION,
        state_dim: STATE_DIM as u32,
        state_names: state_names(),
        action: action_spec(task, step_mm),
        control_period_ns: CONTROL_PERIOD_NS,
        max_steps: MAX_STEPS,
        sim_state_fields: Record::fields(),
    }
}

/// The cameras of a surgery environment at a size.
pub fn cameras(size_px: u32) -> Vec<CameraSpec> {
    vec![
        CameraSpec::rgb(CAMERA_RGB, size_px, size_px),
        CameraSpec::rgb(CAMERA_LEFT, size_px, size_px),
        CameraSpec::rgb(CAMERA_RIGHT, size_px, size_px),
        CameraSpec::depth(CAMERA_DEPTH, size_px, size_px, depth_image_range()),
    ]
}

/// The depth range of the depth camera's `u8` image observations.
pub fn depth_image_range() -> DepthRange {
    DepthRange {
        near_mm: geometry::DEPTH_IMAGE_NEAR_MM,
        far_mm: geometry::DEPTH_IMAGE_FAR_MM,
    }
}

/// The eye a camera is drawn from, and whether it is the depth camera.
fn eye_of(camera: &str) -> (Eye, bool) {
    match camera {
        CAMERA_LEFT => (Eye::Left, false),
        CAMERA_RIGHT => (Eye::Right, false),
        CAMERA_DEPTH => (Eye::Centre, true),
        _ => (Eye::Centre, false),
    }
}

/// A surgery environment.
pub struct SurgeryEnv {
    spec: EnvSpec,
    cameras: Vec<CameraSpec>,
    task: Task,
    options: SurgeryOptions,
    reward: reward::RewardFn,
    camera: Camera,
    scene: Scene,
    tissue: Tissue,
    channel: Option<Channel>,
    command: Command,
    start_roll_rad: f64,
    target_in: DVec3,
    target_out: DVec3,
    exited: bool,
    bad_pierce: bool,
    damage_mm: f64,
    current: Record,
    /// The cameras of image observations, in channel order (empty in state mode).
    stack: Vec<CameraSpec>,
    /// Per-camera renders of a multi-camera stack: (bytes, `u8` channels).
    stack_buffers: Vec<(Vec<u8>, usize)>,
    /// The depth camera's render (little-endian `f32` mm) before quantisation.
    depth_raw: Vec<u8>,
    renderer: Option<Renderer>,
    /// Number of the current state (for render caches).
    version: u64,
    step_index: u32,
    episode_active: bool,
}

fn arr(p: DVec3) -> [f64; 3] {
    [p.x, p.y, p.z]
}

impl SurgeryEnv {
    /// An environment for `task`; call `reset` before stepping.
    pub fn new(task: Task, options: &SurgeryOptions) -> Result<SurgeryEnv, EnvError> {
        options.validate()?;
        let spec = env_spec(task, options.step_mm);
        spec.validate().map_err(EnvError::InvalidOption)?;
        let cameras = cameras(options.image_size_px);
        for c in &cameras {
            c.validate().map_err(EnvError::InvalidOption)?;
        }
        let stack = if options.mode.has_image() {
            options.image_input.select(&cameras, task.env_name())?
        } else {
            Vec::new()
        };
        let reward = reward::entry(task, &options.reward_version)?.live;
        let start_roll_rad = entry_roll_rad();
        let command = Command {
            centre_mm: DVec3::new(0.0, 0.0, 10.0),
            roll_rad: start_roll_rad,
        };
        let mut env = SurgeryEnv {
            spec,
            cameras,
            task,
            options: options.clone(),
            reward,
            camera: Camera::endoscope(Eye::Centre, options.image_size_px, options.image_size_px),
            scene: Scene::new(options.physics, command),
            tissue: Tissue::new(options.tissue),
            channel: None,
            command,
            start_roll_rad,
            target_in: v(SUTURE_INGRESS_MM),
            target_out: v(SUTURE_EGRESS_MM),
            exited: false,
            bad_pierce: false,
            damage_mm: 0.0,
            current: Record::default(),
            stack_buffers: Vec::new(),
            depth_raw: Vec::new(),
            stack,
            renderer: None,
            version: 0,
            step_index: 0,
            episode_active: false,
        };
        env.start_episode(0);
        env.episode_active = false;
        Ok(env)
    }

    pub fn task(&self) -> Task {
        self.task
    }

    pub fn options(&self) -> &SurgeryOptions {
        &self.options
    }

    /// The decoded record of the current state.
    pub fn record(&self) -> &Record {
        &self.current
    }

    /// The centre (mono, depth) camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    pub fn tissue(&self) -> &Tissue {
        &self.tissue
    }

    /// The needle's pose from the physics.
    pub fn needle_pose(&self) -> NeedlePose {
        self.scene.needle_pose()
    }

    /// The auxiliary regression target: the needle tip and the current target (reach: the
    /// target; suture: the ingress in phase 1, the egress after), both in the camera frame
    /// (x right, y down, z forward), in cm — the same frame and unit as the state vector.
    pub fn aux_target_into(&self, out: &mut [f32; AUX_TARGET_LEN]) {
        let r = &self.current;
        let target = if r.phase == PHASE_OUTSIDE {
            r.target_in_world_mm
        } else {
            r.target_out_world_mm
        };
        let tip = self.cam_cm(v(r.tip_world_mm));
        let t = self.cam_cm(v(target));
        *out = [tip.x, tip.y, tip.z, t.x, t.y, t.z].map(|x| x as f32);
    }

    /// Makes the next step's physics produce a non-finite state (to exercise the fault path).
    pub fn inject_physics_fault(&mut self) {
        self.scene.poison();
    }

    fn cam_cm(&self, p: DVec3) -> DVec3 {
        self.camera.to_camera(p) * 0.1
    }

    fn start_episode(&mut self, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let roll = self.start_roll_rad;
        let tip_offset = geometry::roll(roll) * arc_point_local(0.0);
        let centre = match self.task {
            Task::Reach => {
                let h = REACH_TARGET_HALF_MM;
                self.target_in =
                    DVec3::new(rng.random_range(-h..=h), rng.random_range(-h..=h), 0.0);
                self.target_out = self.target_in;
                v(REACH_START_TIP_MM) - tip_offset
            }
            Task::Suture => {
                self.target_in = v(SUTURE_INGRESS_MM);
                self.target_out = v(SUTURE_EGRESS_MM);
                let j = SUTURE_START_JITTER_MM;
                let jitter = DVec3::new(
                    rng.random_range(-j..=j),
                    rng.random_range(-j..=j),
                    SUTURE_START_HEIGHT_MM,
                );
                self.target_in + jitter - tip_offset
            }
        };
        self.command = Command {
            centre_mm: centre,
            roll_rad: roll,
        };
        self.scene = Scene::new(self.options.physics, self.command);
        self.tissue.reset();
        self.channel = None;
        self.exited = false;
        self.bad_pierce = false;
        self.damage_mm = 0.0;
        self.step_index = 0;
        self.current = self.make_record(&PhysicsStep::default(), 0.0, false, false);
        self.version += 1;
        self.episode_active = true;
    }

    fn make_record(
        &self,
        phys: &PhysicsStep,
        new_damage_mm: f64,
        penetration: bool,
        exit_missed: bool,
    ) -> Record {
        let pose = self.scene.needle_pose();
        let (jaws, _) = self.scene.jaws_pose();
        let tip = pose.point(0.0);
        let phase = match self.task {
            Task::Reach => PHASE_OUTSIDE,
            Task::Suture if self.exited => PHASE_EXITED,
            Task::Suture if self.channel.is_some() => PHASE_INSERTED,
            Task::Suture => PHASE_OUTSIDE,
        };
        let grasped = self.scene.grasped();
        let success = match self.task {
            Task::Reach => {
                grasped
                    && !penetration
                    && (tip - self.target_in).length() <= self.options.rules.reach_radius_mm
            }
            Task::Suture => self.exited,
        };
        Record {
            step: self.step_index as i32,
            phase,
            tip_world_mm: arr(tip),
            end_world_mm: arr(pose.point(-geometry::NEEDLE_SPAN_RAD)),
            needle_centre_world_mm: arr(pose.centre_mm),
            needle_axis_world: arr(pose.axis()),
            tool_world_mm: arr(jaws),
            tool_roll_rad: self.command.roll_rad - self.start_roll_rad,
            target_in_world_mm: arr(self.target_in),
            target_out_world_mm: arr(self.target_out),
            in_view: self.camera.sees(tip),
            grasped,
            inserted: self.channel.is_some(),
            penetration,
            exit_missed,
            success,
            damage_mm: self.damage_mm,
            new_damage_mm,
            max_dent_mm: self.tissue.max_dent_mm(),
            grip_force_mn: phys.max_grip_force_mn,
            grip_torque_mn_mm: phys.max_grip_torque_mn_mm,
            physics_fault: phys.fault,
        }
    }

    /// Tissue response after the physics of a step: dents, pierce, tearing, emergence.
    /// Returns (new damage, penetration, exit missed).
    fn tissue_step(&mut self) -> (f64, bool, bool) {
        let rules = self.options.rules;
        let pose = self.scene.needle_pose();
        let (jaws, _) = self.scene.jaws_pose();
        let grasped = self.scene.grasped();
        let mut penetration = false;
        if self.channel.is_none() {
            for k in 0..NEEDLE_SAMPLES {
                self.tissue.press(pose.point(sample_phi(k)));
            }
        }
        let jaw_low = jaws - DVec3::new(0.0, 0.0, scene::JAW_HALF_MM[2]);
        self.tissue.press(jaw_low);
        if jaw_low.z < -rules.jaw_penetration_mm && Tissue::covers(jaw_low.x, jaw_low.y) {
            penetration = true;
        }
        self.tissue.relax();

        let tip = pose.point(0.0);
        if self.channel.is_none() && grasped {
            let dir = pose.tangent(0.0);
            if tip.z < -rules.pierce_depth_mm
                && Tissue::covers(tip.x, tip.y)
                && dir.z < -rules.pierce_min_downward
            {
                let entry = DVec3::new(tip.x, tip.y, 0.0);
                self.channel = Some(Channel {
                    centre_mm: pose.centre_mm,
                    axis: pose.axis(),
                    radius_mm: NEEDLE_RADIUS_MM,
                    entry_mm: entry,
                });
                if self.task == Task::Suture {
                    let d = (entry - self.target_in).truncate().length();
                    self.bad_pierce |= d > rules.ingress_radius_mm;
                }
            }
        }
        let mut new_damage = 0.0;
        let mut exit_missed = false;
        if let Some(mut ch) = self.channel {
            let mut worst = 0.0f64;
            for k in 0..NEEDLE_SAMPLES {
                let p = pose.point(sample_phi(k));
                if p.z < 0.0 {
                    let e = ch.deviation(p).length();
                    worst = worst.max(e);
                    new_damage += (e - rules.tear_yield_mm).max(0.0);
                }
            }
            if worst > rules.tear_yield_mm {
                let tear = 1.0 - rules.tear_yield_mm / worst;
                ch.centre_mm += (pose.centre_mm - ch.centre_mm) * tear;
                ch.axis = (ch.axis + (pose.axis() - ch.axis) * tear).normalize_or(ch.axis);
            }
            self.channel = Some(ch);
            if tip.z > 0.0 {
                let from_entry = (tip - ch.entry_mm).truncate().length();
                let from_egress = (tip - self.target_out).truncate().length();
                if self.task == Task::Suture
                    && from_egress <= rules.egress_radius_mm
                    && from_entry > rules.ingress_radius_mm
                {
                    self.exited = true;
                } else if from_entry <= rules.ingress_radius_mm {
                    // Withdrawn through the entry: back outside.
                    self.channel = None;
                } else {
                    exit_missed = true;
                }
            }
        }
        self.damage_mm += new_damage;
        match self.task {
            Task::Reach => penetration |= self.channel.is_some() || exit_missed,
            Task::Suture => penetration |= self.bad_pierce,
        }
        (
            new_damage,
            penetration,
            exit_missed && self.task == Task::Suture,
        )
    }

    fn write_state(&self, out: &mut Vec<f32>) {
        out.clear();
        let r = &self.current;
        let push3 = |out: &mut Vec<f32>, p: DVec3| {
            out.extend_from_slice(&[p.x as f32, p.y as f32, p.z as f32])
        };
        push3(out, self.cam_cm(v(r.tool_world_mm)));
        out.push(r.tool_roll_rad as f32);
        out.push(if r.grasped { 1.0 } else { 0.0 });
        push3(out, self.cam_cm(v(r.tip_world_mm)));
        push3(out, self.cam_cm(v(r.end_world_mm)));
        push3(out, self.camera.dir_to_camera(v(r.needle_axis_world)));
        push3(out, self.cam_cm(v(r.target_in_world_mm)));
        push3(out, self.cam_cm(v(r.target_out_world_mm)));
        out.push(r.phase as f32);
        out.push(if r.inserted { 1.0 } else { 0.0 });
    }

    fn observe(&mut self, observation: &mut Observation) {
        self.write_state(&mut observation.state);
        if self.stack.is_empty() {
            observation.image = None;
            return;
        }
        let size = self.options.image_size_px;
        let channels = self.options.image_input.channels();
        let frame = observation
            .image
            .get_or_insert_with(|| Frame::black(size, size, channels));
        if !frame.has_shape(size, size, channels) {
            *frame = Frame::black(size, size, channels);
        }
        let mut pixels = std::mem::take(&mut frame.pixels);
        if self.options.image_input == ImageInput::Mono {
            self.draw(Eye::Centre, false, &mut pixels);
        } else {
            self.draw_stack(&mut pixels);
        }
        if let Some(frame) = observation.image.as_mut() {
            frame.pixels = pixels;
        }
    }

    /// Renders each camera of a multi-camera stack and interleaves them into `out` (HWC).
    fn draw_stack(&mut self, out: &mut Vec<u8>) {
        let mut buffers = std::mem::take(&mut self.stack_buffers);
        buffers.resize_with(self.stack.len(), Default::default);
        let mut raw = std::mem::take(&mut self.depth_raw);
        for (k, (buf, channels)) in buffers.iter_mut().enumerate() {
            let camera = self.stack[k].clone();
            let (eye, depth) = eye_of(&camera.name);
            match camera.depth_range_mm {
                Some(range) if depth => {
                    raw.resize(camera.frame_bytes(), 0);
                    self.draw(eye, true, &mut raw);
                    depth_bytes_to_u8(&raw, range, buf);
                    *channels = 1;
                }
                _ => {
                    buf.resize(camera.frame_bytes(), 0);
                    self.draw(eye, false, buf);
                    *channels = 3;
                }
            }
        }
        let pixels = (self.options.image_size_px as usize).pow(2);
        let parts: Vec<(&[u8], usize)> = buffers.iter().map(|(b, c)| (b.as_slice(), *c)).collect();
        interleave(&parts, pixels, out);
        self.stack_buffers = buffers;
        self.depth_raw = raw;
    }

    fn draw(&mut self, eye: Eye, depth: bool, out: &mut [u8]) {
        let size = self.options.image_size_px;
        let renderer = self
            .renderer
            .get_or_insert_with(|| Renderer::new(size, size));
        let pose = self.scene.needle_pose();
        let (jaws_mm, jaws_rotation) = self.scene.jaws_pose();
        let ingress = if self.channel.is_some() || self.exited {
            render::INGRESS_ENTERED_RGB
        } else {
            render::INGRESS_RGB
        };
        let targets_buf;
        let targets: &[([f64; 3], [u8; 3])] = match self.task {
            Task::Reach => {
                targets_buf = [
                    (arr(self.target_in), ingress),
                    (arr(self.target_in), ingress),
                ];
                &targets_buf[..1]
            }
            Task::Suture => {
                targets_buf = [
                    (arr(self.target_in), ingress),
                    (arr(self.target_out), render::EGRESS_RGB),
                ];
                &targets_buf[..]
            }
        };
        let view = SceneView {
            tissue: &self.tissue,
            needle: pose,
            jaws_mm,
            jaws_rotation,
            targets,
        };
        let output = if depth {
            Output::Depth(out)
        } else {
            Output::Rgb(out)
        };
        renderer.render(&view, self.version, eye, output);
    }

    fn sleep(ms: u64) {
        if ms > 0 {
            std::thread::sleep(Duration::from_millis(ms));
        }
    }
}

impl Env for SurgeryEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn cameras(&self) -> &[CameraSpec] {
        &self.cameras
    }

    fn mode(&self) -> ObsMode {
        self.options.mode
    }

    fn reward_version(&self) -> &str {
        &self.options.reward_version
    }

    fn reset_into(&mut self, seed: u64, observation: &mut Observation) {
        Self::sleep(self.options.reset_latency_ms);
        self.start_episode(seed);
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
        let dims = self.spec.action.dims.len();
        let mut a = [0.0f64; 4];
        let mut rest = action_index;
        for k in (0..dims).rev() {
            let d = &self.spec.action.dims[k];
            a[k] = d.value(rest % d.bins);
            rest /= d.bins;
        }
        out.executed_action.clear();
        out.executed_action.extend_from_slice(&a[..dims]);
        out.action_index = action_index;

        let from = self.command;
        // The executed translation values are millimetres (`action_spec`).
        let to = Command {
            centre_mm: from.centre_mm + DVec3::new(a[0], a[1], a[2]),
            roll_rad: from.roll_rad + a[3] * self.options.rotation_step_rad,
        };
        let phys = self.scene.advance(from, to, self.channel.as_ref());
        self.command = to;
        self.step_index += 1;
        let prev = self.current;
        let record = if phys.fault {
            tracing::warn!(
                env = %self.spec.name,
                step = self.step_index,
                "physics produced a non-finite state; the episode is truncated"
            );
            Record {
                step: self.step_index as i32,
                physics_fault: true,
                new_damage_mm: 0.0,
                ..prev
            }
        } else {
            let (new_damage, penetration, exit_missed) = self.tissue_step();
            self.make_record(&phys, new_damage, penetration, exit_missed)
        };
        out.reward = (self.reward)(&prev, &record, &out.executed_action);
        out.terminated = !record.physics_fault && reward::terminated(self.task, &prev, &record);
        out.truncated =
            !out.terminated && (record.physics_fault || self.step_index >= self.spec.max_steps);
        out.info.success = record.success;
        out.info.step_index = self.step_index;
        self.current = record;
        self.version += 1;
        self.episode_active = !(out.terminated || out.truncated);
        self.observe(&mut out.observation);
        Self::sleep(self.options.sim_latency_ms);
        Ok(())
    }

    fn sim_state(&self, out: &mut Vec<f64>) {
        out.clear();
        self.current.write_values(out);
    }

    /// Draws `rgb`, `left` or `right` as RGB24, or `depth` as little-endian `f32` camera-frame
    /// depth in mm per pixel (row-major; `geometry::BACKGROUND_DEPTH_MM` where nothing is hit).
    fn render(&mut self, camera: &str, out: &mut [u8]) -> Result<(), EnvError> {
        let Some(spec) = self.cameras.iter().find(|c| c.name == camera) else {
            return Err(EnvError::UnknownCamera {
                name: camera.into(),
                known: self
                    .cameras
                    .iter()
                    .map(|c| c.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        };
        let want = spec.frame_bytes();
        if out.len() != want {
            return Err(EnvError::FrameSize {
                camera: camera.into(),
                got: out.len(),
                want,
            });
        }
        let (eye, depth) = eye_of(camera);
        self.draw(eye, depth, out);
        Ok(())
    }

    fn aux_target(&self) -> Option<Vec<f32>> {
        let mut out = [0.0; AUX_TARGET_LEN];
        self.aux_target_into(&mut out);
        Some(out.to_vec())
    }
}
