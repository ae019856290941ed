//! Recording episodes of an environment that someone else drives: `LiveRecorder` stores the
//! episodes of a learner's live environments (`hbl replay-train --record`) in an existing
//! dataset, frames included, as `hbl record` would have stored them.
//!
//! The driver resets and steps the environment itself and hands each result to the recorder,
//! which renders the dataset's cameras, reads the simulator-state record and writes the step.
//! Rewards are not taken from the environment: the environment may be computing the learner's
//! reward version, so the dataset's live reward and every other registered reward version are
//! recomputed from the stored simulator-state records with the task's reward registry — the
//! very functions `hbl reshape` uses — so a recorded episode serves every version the dataset
//! already serves. The caller chooses episode ids (deterministically; see `replay_train`).

use crate::env::{Env, Step};
use crate::sim;
use crate::spec::{CameraKind, CameraSpec};
use crate::store::{
    CommitRecord, DatasetWriter, EpisodeMeta, EpisodeWriter, Frame, RewardVersion, StepInput,
    manifest,
};

use super::RecordError;

/// One reward version of the dataset with its bound function.
struct VersionFn {
    version: RewardVersion,
    reward: sim::params::BoundFlatReward,
    /// Rewards of the episode being recorded.
    rewards: Vec<f64>,
}

/// Buffers and reward functions for recording one environment's episodes into a dataset.
pub struct LiveRecorder {
    cameras: Vec<CameraSpec>,
    /// Rendered bytes per camera: RGB24, or little-endian f32 millimetres for depth.
    frames: Vec<Vec<u8>>,
    depth_mm: Vec<Vec<f32>>,
    previous: Vec<f64>,
    current: Vec<f64>,
    /// Index into `versions` of the dataset's live reward.
    live: usize,
    versions: Vec<VersionFn>,
    policy: String,
}

impl LiveRecorder {
    /// A recorder for `env`'s episodes into `writer`'s dataset. Refuses an environment whose
    /// spec differs from the dataset's or that cannot render one of the dataset's cameras at
    /// its stored size, and reward versions the registry cannot recompute.
    pub fn new(writer: &DatasetWriter, env: &dyn Env, policy: &str) -> Result<Self, RecordError> {
        let m = writer.manifest();
        let dataset = writer.dir().to_path_buf();
        if env.spec() != &m.env {
            return Err(RecordError::LiveEnvMismatch {
                live: format!("{} v{}", env.spec().name, env.spec().version),
                stored: format!("{} v{}", m.env.name, m.env.version),
                dataset: dataset.clone(),
            });
        }
        let mut cameras = Vec::with_capacity(m.cameras.len());
        for c in &m.cameras {
            let live = env.cameras().iter().find(|l| l.name == c.spec.name);
            match live {
                Some(l) if l.same_frames(&c.spec) => cameras.push(c.spec.clone()),
                Some(l) => {
                    return Err(RecordError::LiveCameraSize {
                        camera: c.spec.name.clone(),
                        stored_px: (c.spec.width_px, c.spec.height_px),
                        live_px: (l.width_px, l.height_px),
                        dataset: dataset.clone(),
                    });
                }
                None => {
                    return Err(RecordError::LiveCameraMissing {
                        camera: c.spec.name.clone(),
                        dataset: dataset.clone(),
                    });
                }
            }
        }
        let mut versions = Vec::with_capacity(m.reward_versions.len());
        for v in &m.reward_versions {
            let registry = v.function.rsplit('/').next().unwrap_or_default();
            let resolved = sim::resolve_reward(&m.env.name, registry, Some(&v.params))?;
            let check = RewardVersion::new(&v.name, &resolved.function, resolved.params.clone());
            if check.params_sha256 != v.params_sha256 {
                return Err(RecordError::RewardNotRecomputable {
                    version: v.name.clone(),
                    stored: format!("{} {}", v.function, v.params),
                    resolved: format!("{} {}", resolved.function, resolved.params),
                    dataset: dataset.clone(),
                });
            }
            versions.push(VersionFn {
                version: v.clone(),
                reward: resolved.reward,
                rewards: Vec::new(),
            });
        }
        let live = versions
            .iter()
            .position(|v| v.version.name == m.live_reward)
            .ok_or_else(|| {
                RecordError::Plan(format!(
                    "live reward {} is not registered: {}",
                    m.live_reward,
                    dataset.display()
                ))
            })?;
        Ok(Self {
            frames: cameras.iter().map(|c| vec![0u8; c.frame_bytes()]).collect(),
            depth_mm: cameras
                .iter()
                .map(|c| match c.kind {
                    CameraKind::Depth => vec![0.0; c.frame_bytes() / 4],
                    CameraKind::Rgb => Vec::new(),
                })
                .collect(),
            cameras,
            previous: Vec::new(),
            current: Vec::new(),
            live,
            versions,
            policy: policy.to_string(),
        })
    }

    fn render(&mut self, env: &mut dyn Env) -> Result<(), RecordError> {
        for ((cam, buf), depth) in self
            .cameras
            .iter()
            .zip(self.frames.iter_mut())
            .zip(self.depth_mm.iter_mut())
        {
            env.render(&cam.name, buf)?;
            if cam.kind == CameraKind::Depth {
                for (d, b) in depth.iter_mut().zip(buf.chunks_exact(4)) {
                    *d = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
        }
        Ok(())
    }

    fn frame_refs(&self) -> Vec<Frame<'_>> {
        self.frames
            .iter()
            .zip(&self.depth_mm)
            .zip(&self.cameras)
            .map(|((f, d), c)| match c.kind {
                CameraKind::Rgb => Frame::Rgb(f),
                CameraKind::Depth => Frame::Depth(d),
            })
            .collect()
    }

    /// Starts episode `id` (reset with `seed`) from the environment's current, just-reset
    /// state whose observation is `state`.
    pub fn begin<'w>(
        &mut self,
        writer: &'w DatasetWriter,
        env: &mut dyn Env,
        id: u64,
        seed: u64,
        state: &[f32],
    ) -> Result<EpisodeWriter<'w>, RecordError> {
        let mut ep = writer.begin_episode(
            EpisodeMeta {
                seed,
                policy: self.policy.clone(),
            },
            Some(id),
        )?;
        self.current.clear();
        env.sim_state(&mut self.current);
        self.render(env)?;
        for v in &mut self.versions {
            v.rewards.clear();
        }
        ep.reset(state, &self.current, &self.frame_refs())?;
        Ok(ep)
    }

    /// Stores the step the environment just took.
    pub fn step(
        &mut self,
        ep: &mut EpisodeWriter<'_>,
        env: &mut dyn Env,
        step: &Step,
    ) -> Result<(), RecordError> {
        std::mem::swap(&mut self.previous, &mut self.current);
        self.current.clear();
        env.sim_state(&mut self.current);
        self.render(env)?;
        let k = ep.len();
        for v in &mut self.versions {
            let r =
                (v.reward)(&self.previous, &self.current, &step.executed_action).map_err(|e| {
                    RecordError::Plan(format!(
                        "episode {}, step {k}: cannot compute reward {}: {e}",
                        ep.id(),
                        v.version.name
                    ))
                })?;
            v.rewards.push(r);
        }
        let frames = self.frame_refs();
        ep.step(StepInput {
            action_index: step.action_index,
            action: &step.executed_action,
            reward: self.versions[self.live].rewards[k],
            observation: &step.observation.state,
            sim_state: &self.current,
            frames: &frames,
            terminated: step.terminated,
            truncated: step.truncated,
        })?;
        Ok(())
    }

    /// Commits the finished episode with its other reward versions, and returns its commit
    /// record as it now stands on disk.
    pub fn finish(
        &mut self,
        writer: &DatasetWriter,
        ep: EpisodeWriter<'_>,
        success: bool,
    ) -> Result<CommitRecord, RecordError> {
        let record = ep.commit(success)?;
        let id = record.episode_id;
        let mut extra = false;
        for (i, v) in self.versions.iter().enumerate() {
            if i != self.live {
                writer.write_rewards(id, &v.version, &v.rewards, false)?;
                extra = true;
            }
        }
        if !extra {
            return Ok(record);
        }
        let path = manifest::episodes_dir(writer.dir())
            .join(manifest::episode_dir_name(id))
            .join(manifest::COMMIT_FILE);
        Ok(manifest::read_commit(&path)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{EnvError, ObsMode, Observation};
    use crate::record::{RecordPlan, create_dataset};
    use crate::sim::EnvOptions;
    use crate::spec::EnvSpec;
    use crate::store::video::VideoCodec;

    /// A live environment that renders no camera: Needle Master with its camera list hidden.
    struct Blind(Box<dyn Env>);

    impl Env for Blind {
        fn spec(&self) -> &EnvSpec {
            self.0.spec()
        }
        fn cameras(&self) -> &[CameraSpec] {
            &[]
        }
        fn mode(&self) -> ObsMode {
            self.0.mode()
        }
        fn reward_version(&self) -> &str {
            self.0.reward_version()
        }
        fn reset_into(&mut self, seed: u64, observation: &mut Observation) {
            self.0.reset_into(seed, observation)
        }
        fn step_into(&mut self, action_index: u32, out: &mut Step) -> Result<(), EnvError> {
            self.0.step_into(action_index, out)
        }
        fn sim_state(&self, out: &mut Vec<f64>) {
            self.0.sim_state(out)
        }
        fn render(&mut self, camera: &str, out: &mut [u8]) -> Result<(), EnvError> {
            self.0.render(camera, out)
        }
    }

    /// An empty learner dataset of Needle Master with a 32 px mono camera, and a live
    /// environment that renders that camera as stored.
    fn dataset(dir: &std::path::Path) -> (DatasetWriter, Box<dyn Env>) {
        let plan = RecordPlan::for_learner(
            "needle:two-gates",
            (crate::record::CameraChoice::MONO, 32),
            VideoCodec::Ffv1,
            dir,
        );
        create_dataset(&plan).expect("create");
        let options = EnvOptions {
            mode: ObsMode::Image,
            image_size_px: 32,
            ..EnvOptions::default()
        };
        let env = sim::make_env_with("needle:two-gates", &options).expect("env");
        (DatasetWriter::open(dir).expect("open"), env)
    }

    #[test]
    fn a_live_environment_without_a_stored_camera_is_refused_by_name() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("nm");
        let (writer, env) = dataset(&dir);
        let camera = writer.manifest().cameras[0].spec.name.clone();
        assert!(LiveRecorder::new(&writer, env.as_ref(), "test").is_ok());
        match LiveRecorder::new(&writer, &Blind(env), "test") {
            Err(e @ RecordError::LiveCameraMissing { .. }) => {
                let text = e.to_string();
                assert!(text.contains(&format!("camera {camera}")), "{text}");
                assert!(
                    text.ends_with(&dir.display().to_string()),
                    "path last: {text}"
                );
            }
            Err(other) => panic!("another error: {other}"),
            Ok(_) => panic!("a blind environment was accepted"),
        }
    }

    #[test]
    fn a_reward_version_this_registry_resolves_otherwise_is_refused_by_name() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("nm");
        let (writer, env) = dataset(&dir);
        drop(writer);
        // A consistent manifest entry (its hash matches its function and parameters) that
        // names a function this hbl's registry resolves to another one.
        let path = dir.join(manifest::MANIFEST_FILE);
        let mut json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        let stored = &mut json["reward_versions"][0];
        let name = stored["name"].as_str().unwrap().to_string();
        let renamed = RewardVersion::new(&name, "legacy/v1", stored["params"].clone());
        *stored = serde_json::to_value(&renamed).unwrap();
        std::fs::write(&path, serde_json::to_vec_pretty(&json).unwrap()).unwrap();
        let writer = DatasetWriter::open(&dir).expect("open");
        match LiveRecorder::new(&writer, env.as_ref(), "test") {
            Err(e @ RecordError::RewardNotRecomputable { .. }) => {
                let text = e.to_string();
                assert!(
                    text.contains(&format!("reward version {name}")) && text.contains("legacy/v1"),
                    "{text}"
                );
                assert!(
                    text.ends_with(&dir.display().to_string()),
                    "path last: {text}"
                );
            }
            Err(other) => panic!("another error: {other}"),
            Ok(_) => panic!("an unrecomputable reward version was accepted"),
        }
    }
}
