//! The playback environment: an `Env` over a stored dataset. `reset` picks an episode (from
//! any worker's recordings — episodes are not tied to the env that recorded them), `step`
//! ignores the agent's action and returns the recorded next observation, the reward of the
//! chosen reward version, the recorded `terminated`/`truncated` and, as `executed_action` /
//! `action_index`, the action that was actually taken, so the learner trains on what happened.
//!
//! In image or mixed mode the observation's image is the camera stack of
//! `PlaybackOptions::image_input` (mono `rgb`, stereo `left` + `right`, or `rgb` + depth) built
//! from the stored frames: each needed camera decoded sequentially (the playback path), depth
//! (stored in mm) quantised to `u8` by `env::depth_to_u8` over the range the dataset stores
//! with its depth camera — the live environment's quantisation — each resized to the
//! requested size when it differs, then interleaved (layout in `env::image`). This is also how
//! state-recorded data trains image networks (curriculum HBL). A dataset without a needed
//! camera is refused at construction. Memory holds the episode being played and a bounded
//! cache of recently played ones (steps and rewards only).
//! Errors while loading an episode cannot be returned by `reset_into` (the trait's reset is
//! infallible); they are kept and returned by the next `step_into`.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::image::{depth_plane_to_u8, interleave, resize_hwc};
use crate::env::{Env, EnvError, Frame, ImageInput, ObsMode, Observation, Step, StepInfo};
use crate::spec::{CameraKind, CameraSpec, EnvSpec};
use crate::store::{Dataset, EpisodeData, FrameReader, StoreError};

/// Decoded episodes a playback environment keeps (about 30 KB each for Needle Master).
const CACHE_EPISODES: usize = 256;

/// How a playback environment is set up.
#[derive(Debug, Clone)]
pub struct PlaybackOptions {
    /// Reward version read for `Step::reward`.
    pub reward_version: String,
    pub mode: ObsMode,
    /// Side of the image observation in px (frames are resized to it when they differ).
    pub image_size_px: u32,
    /// Cameras stacked into the image observation (image and mixed modes).
    pub image_input: ImageInput,
    /// Episodes to draw from (`None`: every episode of the dataset).
    pub episodes: Option<Vec<u64>>,
}

/// Replays stored episodes as an environment.
pub struct PlaybackEnv {
    dataset: Arc<Dataset>,
    spec: EnvSpec,
    cameras: Vec<CameraSpec>,
    options: PlaybackOptions,
    ids: Vec<u64>,
    /// Cameras of the image observations, in channel order (empty in state mode).
    stack: Vec<CameraSpec>,
    episode: Option<Arc<EpisodeData>>,
    /// Recently played episodes, decoded (steps and rewards only; frames are always decoded
    /// afresh), so that replaying an episode costs no Parquet decode. Bounded.
    cache: std::collections::VecDeque<(u64, Arc<EpisodeData>)>,
    success: bool,
    /// One sequential reader per camera of `stack` while an episode is played in image mode.
    readers: Vec<FrameReader>,
    /// Decode buffers: an RGB frame, a depth frame (mm), its `u8` plane.
    rgb_buf: Vec<u8>,
    depth_buf: Vec<f32>,
    plane_buf: Vec<u8>,
    /// Per-camera images at the observation size, before interleaving: (bytes, channels).
    parts: Vec<(Vec<u8>, usize)>,
    /// Row of the step table the environment is at.
    row: usize,
    error: Option<StoreError>,
    /// Steps where the agent asked for another action than the recorded one.
    divergent_steps: u64,
}

impl PlaybackEnv {
    /// A playback environment over `dataset`. Fails if the dataset is empty, lacks the reward
    /// version, or lacks a camera of the stack while an image mode is asked for.
    pub fn new(dataset: Arc<Dataset>, options: PlaybackOptions) -> Result<Self, EnvError> {
        let invalid = |m: String| EnvError::InvalidOption(m);
        let ids: Vec<u64> = match &options.episodes {
            Some(ids) => {
                for &id in ids {
                    dataset.episode(id).map_err(|e| invalid(e.to_string()))?;
                }
                ids.clone()
            }
            None => dataset.episodes().iter().map(|e| e.episode_id).collect(),
        };
        if ids.is_empty() {
            return Err(invalid(format!(
                "dataset {} has no episodes to play back",
                dataset.dir().display()
            )));
        }
        for &id in &ids {
            let e = dataset.episode(id).map_err(|e| invalid(e.to_string()))?;
            if !e.returns.contains_key(&options.reward_version) {
                return Err(EnvError::MissingRewardVersion {
                    episode: id,
                    version: options.reward_version.clone(),
                    has: e.returns.keys().cloned().collect::<Vec<_>>().join(", "),
                    dataset: dataset.dir().to_path_buf(),
                });
            }
        }
        let stored: Vec<CameraSpec> = dataset
            .manifest()
            .cameras
            .iter()
            .map(|c| c.spec.clone())
            .collect();
        let stack = if options.mode.has_image() {
            let source = format!("dataset {}", dataset.dir().display());
            options.image_input.select(&stored, &source)?
        } else {
            Vec::new()
        };
        let observed = CameraSpec::rgb("rgb", options.image_size_px, options.image_size_px);
        observed.validate().map_err(invalid)?;
        Ok(PlaybackEnv {
            spec: dataset.manifest().env.clone(),
            cameras: dataset
                .manifest()
                .cameras
                .iter()
                .map(|c| c.spec.clone())
                .collect(),
            dataset,
            options,
            ids,
            stack,
            episode: None,
            cache: std::collections::VecDeque::new(),
            success: false,
            readers: Vec::new(),
            rgb_buf: Vec::new(),
            depth_buf: Vec::new(),
            plane_buf: Vec::new(),
            parts: Vec::new(),
            row: 0,
            error: None,
            divergent_steps: 0,
        })
    }

    /// The episode being played, if any.
    pub fn episode_id(&self) -> Option<u64> {
        self.episode.as_ref().map(|e| e.steps.episode_id)
    }

    /// Makes episode `id` available to the next resets; `dataset` is a newer snapshot of the
    /// same dataset that lists it (`replay-train --record` adds live episodes this way). The
    /// episode being played is not disturbed.
    pub fn add_episode(&mut self, dataset: Arc<Dataset>, id: u64) -> Result<(), EnvError> {
        let e = dataset
            .episode(id)
            .map_err(|e| EnvError::InvalidOption(e.to_string()))?;
        if !e.returns.contains_key(&self.options.reward_version) {
            return Err(EnvError::InvalidOption(format!(
                "recorded episode {id} has no reward version {:?}",
                self.options.reward_version
            )));
        }
        self.dataset = dataset;
        if !self.ids.contains(&id) {
            self.ids.push(id);
        }
        Ok(())
    }

    /// Episodes this environment draws from.
    pub fn episode_count(&self) -> usize {
        self.ids.len()
    }

    /// How often the agent's action differed from the recorded one.
    pub fn divergent_steps(&self) -> u64 {
        self.divergent_steps
    }

    fn load(&mut self, id: u64) -> Result<(), StoreError> {
        let data = match self.cache.iter().find(|(cached, _)| *cached == id) {
            Some((_, data)) => data.clone(),
            None => {
                let data = Arc::new(
                    self.dataset
                        .load_episode(id, &self.options.reward_version)?,
                );
                if self.cache.len() == CACHE_EPISODES {
                    self.cache.pop_front();
                }
                self.cache.push_back((id, data.clone()));
                data
            }
        };
        self.success = self.dataset.episode(id)?.success;
        self.readers.clear();
        if self.options.mode.has_image() {
            for cam in &self.stack {
                self.readers.push(self.dataset.frames(id, &cam.name)?);
            }
        }
        self.episode = Some(data);
        self.row = 0;
        Ok(())
    }

    /// Fills `observation` with row `self.row`: the state, and the next decoded frames.
    fn observe(&mut self, observation: &mut Observation) -> Result<(), StoreError> {
        let Some(ep) = &self.episode else {
            return Ok(());
        };
        let s = ep.state_dim;
        observation.state.clear();
        observation
            .state
            .extend_from_slice(&ep.steps.observation[self.row * s..(self.row + 1) * s]);
        if self.readers.is_empty() {
            observation.image = None;
            return Ok(());
        }
        let episode = ep.steps.episode_id;
        let size = self.options.image_size_px;
        let frame = observation.image.get_or_insert_with(Frame::default);
        frame.width_px = size;
        frame.height_px = size;
        frame.channels = self.options.image_input.channels();
        self.parts.resize_with(self.stack.len(), Default::default);
        let mut single_channels = 0;
        for (k, (reader, cam)) in self.readers.iter_mut().zip(&self.stack).enumerate() {
            let ended = || StoreError::BadEpisode {
                episode,
                message: format!("camera {} ended before step {}", cam.name, self.row),
            };
            let from = (cam.width_px, cam.height_px);
            // A single camera is resized straight into the observation.
            let (dst, channels) = if self.stack.len() == 1 {
                (&mut frame.pixels, &mut single_channels)
            } else {
                let (buf, c) = &mut self.parts[k];
                (buf, c)
            };
            match (cam.kind, cam.depth_range_mm) {
                (CameraKind::Depth, Some(range)) => {
                    self.depth_buf
                        .resize(cam.width_px as usize * cam.height_px as usize, 0.0);
                    if !reader.next_depth(&mut self.depth_buf)? {
                        return Err(ended());
                    }
                    depth_plane_to_u8(&self.depth_buf, range, &mut self.plane_buf);
                    resize_hwc(&self.plane_buf, 1, from, (size, size), dst);
                    *channels = 1;
                }
                _ => {
                    self.rgb_buf.resize(cam.frame_bytes(), 0);
                    if !reader.next_rgb(&mut self.rgb_buf)? {
                        return Err(ended());
                    }
                    resize_hwc(&self.rgb_buf, 3, from, (size, size), dst);
                    *channels = 3;
                }
            }
        }
        if self.stack.len() > 1 {
            let parts: Vec<(&[u8], usize)> =
                self.parts.iter().map(|(b, c)| (b.as_slice(), *c)).collect();
            interleave(&parts, size as usize * size as usize, &mut frame.pixels);
        }
        Ok(())
    }
}

/// Resizes RGB24 `src` (w×h) into `out` (W×H): copied when the sizes agree, else area-averaged
/// (box filter) when shrinking and nearest-neighbour when growing (`env::image::resize_hwc`
/// with 3 channels).
pub fn resize_rgb(src: &[u8], w: u32, h: u32, out_w: u32, out_h: u32, out: &mut Vec<u8>) {
    resize_hwc(src, 3, (w, h), (out_w, out_h), out);
}

impl Env for PlaybackEnv {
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
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let id = self.ids[rng.random_range(0..self.ids.len())];
        self.error = self.load(id).and_then(|()| self.observe(observation)).err();
        if let Some(e) = &self.error {
            tracing::error!(episode = id, error = %e, "playback episode cannot be read");
            self.episode = None;
        }
    }

    fn step_into(&mut self, action_index: u32, out: &mut Step) -> Result<(), EnvError> {
        if let Some(e) = self.error.take() {
            return Err(EnvError::Sim(Box::new(e)));
        }
        let n_actions = self.spec.action.n_actions();
        if action_index >= n_actions {
            return Err(EnvError::ActionOutOfRange {
                index: action_index,
                n_actions,
            });
        }
        let Some(ep) = &self.episode else {
            return Err(EnvError::NeedsReset);
        };
        let t = ep.len();
        if self.row >= t {
            return Err(EnvError::NeedsReset);
        }
        let k = self.row;
        let a = ep.action_dim;
        let recorded = ep.steps.action_index[k].unwrap_or(0);
        if recorded != action_index {
            self.divergent_steps += 1;
        }
        out.action_index = recorded;
        out.executed_action.clear();
        out.executed_action
            .extend_from_slice(&ep.steps.action[k * a..(k + 1) * a]);
        out.reward = ep.rewards[k];
        let last = k + 1 == t;
        out.terminated = last && ep.steps.terminated;
        out.truncated = last && ep.steps.truncated;
        out.info = StepInfo {
            success: last && self.success,
            step_index: (k + 1) as u32,
        };
        self.row += 1;
        let mut obs = std::mem::take(&mut out.observation);
        let r = self.observe(&mut obs);
        out.observation = obs;
        r.map_err(|e| EnvError::Sim(Box::new(e)))?;
        if last {
            self.readers.clear();
        }
        Ok(())
    }

    fn sim_state(&self, out: &mut Vec<f64>) {
        out.clear();
        if let Some(ep) = &self.episode {
            let w = ep.sim_state_len;
            out.extend_from_slice(&ep.steps.sim_state[self.row * w..(self.row + 1) * w]);
        }
    }

    fn render(&mut self, camera: &str, out: &mut [u8]) -> Result<(), EnvError> {
        let known = || {
            self.cameras
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let Some(cam) = self.cameras.iter().find(|c| c.name == camera).cloned() else {
            return Err(EnvError::UnknownCamera {
                name: camera.into(),
                known: known(),
            });
        };
        if out.len() != cam.frame_bytes() {
            return Err(EnvError::FrameSize {
                camera: camera.into(),
                got: out.len(),
                want: cam.frame_bytes(),
            });
        }
        let Some(ep) = &self.episode else {
            return Err(EnvError::NeedsReset);
        };
        // Random access by frame number: rendering is rare on the playback path.
        let sim = |e: StoreError| EnvError::Sim(Box::new(e));
        let mut reader = self
            .dataset
            .frames(ep.steps.episode_id, camera)
            .map_err(sim)?;
        if cam.kind == CameraKind::Depth {
            // As a live depth camera renders: little-endian f32 mm per pixel.
            let mut mm = vec![0.0f32; out.len() / 4];
            reader.read_depth(self.row as u32, &mut mm).map_err(sim)?;
            for (o, d) in out.chunks_exact_mut(4).zip(&mm) {
                o.copy_from_slice(&d.to_le_bytes());
            }
            return Ok(());
        }
        reader.read_rgb(self.row as u32, out).map_err(sim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_copies_averages_and_repeats() {
        let src: Vec<u8> = (0..4 * 4 * 3).map(|i| (i * 5) as u8).collect();
        let mut out = Vec::new();
        resize_rgb(&src, 4, 4, 4, 4, &mut out);
        assert_eq!(out, src);
        resize_rgb(&src, 4, 4, 2, 2, &mut out);
        assert_eq!(out.len(), 12);
        // Top-left output pixel, red: mean of src pixels (0,0),(1,0),(0,1),(1,1).
        let mean =
            (u32::from(src[0]) + u32::from(src[3]) + u32::from(src[12]) + u32::from(src[15]) + 2)
                / 4;
        assert_eq!(u32::from(out[0]), mean);
        resize_rgb(&src, 4, 4, 8, 8, &mut out);
        assert_eq!(&out[0..3], &src[0..3]);
        assert_eq!(&out[3..6], &src[0..3]);
    }
}
