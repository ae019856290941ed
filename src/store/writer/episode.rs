//! `EpisodeWriter`: one episode being written — its steps buffered and checked row by row, its
//! frames streamed into one video file per camera in a staging directory — and its atomic
//! commit (files fsynced, commit record, rename into `episodes/`). Handed out by
//! `DatasetWriter::begin_episode`.

use std::collections::BTreeMap;
use std::fs;
use std::path::PathBuf;

use super::{DatasetWriter, EpisodeMeta, Frame, StepInput, lock};
use crate::spec::{CameraKind, EnvSpec};
use crate::store::error::{Result, StoreError};
use crate::store::manifest::{
    self, COMMIT_FILE, CommitRecord, FileEntry, LOOSE_FORMAT_VERSION, Manifest,
};
use crate::store::stats::StatsMap;
use crate::store::tables::{self, StepColumns};
use crate::store::video::VideoWriter;

/// One episode being written. Dropping it without `commit` discards it.
pub struct EpisodeWriter<'w> {
    pub(super) ds: &'w DatasetWriter,
    pub(super) manifest: Manifest,
    pub(super) id: u64,
    pub(super) meta: EpisodeMeta,
    pub(super) staging: PathBuf,
    pub(super) cols: StepColumns,
    pub(super) rewards: Vec<f64>,
    pub(super) videos: Vec<VideoWriter>,
    pub(super) ended: bool,
    /// Set when a frame could not be written: the episode can no longer be committed.
    pub(super) poisoned: Option<String>,
    pub(super) done: bool,
}

impl EpisodeWriter<'_> {
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Steps (actions) written so far.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Writes the first row: the observation and simulator state after `reset`.
    pub fn reset(
        &mut self,
        observation: &[f32],
        sim_state: &[f64],
        frames: &[Frame<'_>],
    ) -> Result<()> {
        if self.cols.rows() != 0 {
            return Err(StoreError::BadEpisode {
                episode: self.id,
                message: "reset written twice".into(),
            });
        }
        self.check_row(0, observation, sim_state, frames)?;
        self.push_row(observation, sim_state, frames)
    }

    /// Writes one transition: the action taken from the last row, its reward and the new row.
    pub fn step(&mut self, s: StepInput<'_>) -> Result<()> {
        let step = self.cols.rows() as u64;
        if step == 0 {
            return Err(StoreError::BadEpisode {
                episode: self.id,
                message: "step written before reset".into(),
            });
        }
        if self.ended {
            return Err(StoreError::BadStep {
                episode: self.id,
                step,
                field: "step".into(),
                message: "written after the episode ended (terminated or truncated)".into(),
            });
        }
        let spec = &self.manifest.env;
        let bad = |field: String, message: String| StoreError::BadStep {
            episode: self.id,
            step,
            field,
            message,
        };
        if s.action_index >= spec.action.n_actions() {
            return Err(bad(
                "action_index".into(),
                format!(
                    "{} is out of range 0..{}",
                    s.action_index,
                    spec.action.n_actions()
                ),
            ));
        }
        if s.action.len() != spec.action.dim() {
            return Err(bad(
                "action".into(),
                format!(
                    "has {} values, the action space has {} dimensions",
                    s.action.len(),
                    spec.action.dim()
                ),
            ));
        }
        if let Some((i, v)) = s.action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(bad(format!("action[{i}]"), format!("is {v}")));
        }
        if !s.reward.is_finite() {
            return Err(bad("reward".into(), format!("is {}", s.reward)));
        }
        self.check_row(step, s.observation, s.sim_state, s.frames)?;
        // Validated: from here on the episode changes.
        let last = self.cols.rows() - 1;
        self.cols.action_index[last] = Some(s.action_index);
        let a = spec.action.dim();
        self.cols.action[last * a..(last + 1) * a].copy_from_slice(s.action);
        self.rewards.push(s.reward);
        self.push_row(s.observation, s.sim_state, s.frames)?;
        if s.terminated || s.truncated {
            self.ended = true;
            self.cols.terminated = s.terminated;
            self.cols.truncated = s.truncated;
        }
        Ok(())
    }

    fn check_row(
        &self,
        step: u64,
        observation: &[f32],
        sim_state: &[f64],
        frames: &[Frame<'_>],
    ) -> Result<()> {
        let spec = &self.manifest.env;
        let bad = |field: String, message: String| StoreError::BadStep {
            episode: self.id,
            step,
            field,
            message,
        };
        if observation.len() != spec.state_dim as usize {
            return Err(bad(
                "observation".into(),
                format!(
                    "has {} values, state_dim is {}",
                    observation.len(),
                    spec.state_dim
                ),
            ));
        }
        if let Some((i, v)) = observation.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            let name = spec
                .state_names
                .get(i)
                .map_or(String::new(), |n| format!(" ({n})"));
            return Err(bad(format!("observation[{i}]{name}"), format!("is {v}")));
        }
        if sim_state.len() != spec.sim_state_len() {
            return Err(bad(
                "sim_state".into(),
                format!(
                    "has {} values, the record has {}",
                    sim_state.len(),
                    spec.sim_state_len()
                ),
            ));
        }
        let mut offset = 0;
        for f in &spec.sim_state_fields {
            for (j, &v) in sim_state[offset..offset + f.len as usize]
                .iter()
                .enumerate()
            {
                if !v.is_finite() || !f.dtype.holds(v) {
                    let field = if f.len == 1 {
                        format!("sim_state.{}", f.name)
                    } else {
                        format!("sim_state.{}[{j}]", f.name)
                    };
                    return Err(bad(
                        field,
                        format!("value {v} is not a finite {:?}", f.dtype),
                    ));
                }
            }
            offset += f.len as usize;
        }
        if frames.len() != self.manifest.cameras.len() {
            return Err(bad(
                "frames".into(),
                format!(
                    "{} frames for {} cameras",
                    frames.len(),
                    self.manifest.cameras.len()
                ),
            ));
        }
        for (frame, cam) in frames.iter().zip(&self.manifest.cameras) {
            let px = cam.spec.width_px as usize * cam.spec.height_px as usize;
            let (ok, got) = match (frame, cam.spec.kind) {
                (Frame::Rgb(b), CameraKind::Rgb) => (b.len() == px * 3, b.len()),
                (Frame::Depth(d), CameraKind::Depth) => (d.len() == px, d.len()),
                (Frame::Rgb(b), CameraKind::Depth) => (false, b.len()),
                (Frame::Depth(d), CameraKind::Rgb) => (false, d.len()),
            };
            if !ok {
                return Err(bad(
                    format!("frame of camera {}", cam.spec.name),
                    format!(
                        "has {got} values, expected a {:?} frame of {}x{}",
                        cam.spec.kind, cam.spec.width_px, cam.spec.height_px
                    ),
                ));
            }
        }
        if let Some(p) = &self.poisoned {
            return Err(StoreError::BadEpisode {
                episode: self.id,
                message: format!("cannot continue after an earlier failure: {p}"),
            });
        }
        Ok(())
    }

    fn push_row(
        &mut self,
        observation: &[f32],
        sim_state: &[f64],
        frames: &[Frame<'_>],
    ) -> Result<()> {
        let spec = &self.manifest.env;
        let row = self.cols.rows() as i64;
        self.cols
            .time_ns
            .push(row.saturating_mul(spec.control_period_ns as i64));
        self.cols.observation.extend_from_slice(observation);
        self.cols.sim_state.extend_from_slice(sim_state);
        self.cols.action_index.push(None);
        self.cols
            .action
            .extend(std::iter::repeat_n(0.0, spec.action.dim()));
        for (video, frame) in self.videos.iter_mut().zip(frames) {
            let r = match frame {
                Frame::Rgb(b) => video.push_rgb(b),
                Frame::Depth(d) => video.push_depth(d),
            };
            if let Err(e) = r {
                self.poisoned = Some(e.to_string());
                return Err(e.into());
            }
        }
        Ok(())
    }

    /// Makes the episode visible, atomically. It must have ended (terminated or truncated).
    pub fn commit(mut self, success: bool) -> Result<CommitRecord> {
        let id = self.id;
        if let Some(p) = &self.poisoned {
            return Err(StoreError::BadEpisode {
                episode: id,
                message: format!("cannot commit after an earlier failure: {p}"),
            });
        }
        if !self.ended {
            return Err(StoreError::BadEpisode {
                episode: id,
                message: format!(
                    "committed after {} steps without terminating or truncating",
                    self.rewards.len()
                ),
            });
        }
        let rows = self.cols.rows();
        let spec = self.manifest.env.clone();
        let mut files = Vec::new();
        let mut frames = BTreeMap::new();
        let videos = std::mem::take(&mut self.videos);
        for (video, cam) in videos.into_iter().zip(&self.manifest.cameras) {
            let index = video.finish()?;
            let video_name = manifest::video_file(&cam.spec.name, cam.profile.file_extension());
            if index.len() != rows {
                return Err(StoreError::BadEpisode {
                    episode: id,
                    message: format!(
                        "camera {} has {} frames for {rows} steps",
                        cam.spec.name,
                        index.len()
                    ),
                });
            }
            let video_path = self.staging.join(&video_name);
            files.push(manifest::chunked_entry(&video_path, &video_name)?);
            let index_name = manifest::frame_index_file(&cam.spec.name);
            let bytes = tables::encode_frame_index(&index)
                .map_err(|e| StoreError::parquet(self.staging.join(&index_name), e))?;
            files.push(self.write_file(&index_name, &bytes)?);
            frames.insert(cam.spec.name.clone(), rows as u32);
        }
        let steps = tables::encode_steps(&spec, &self.cols)
            .map_err(|e| StoreError::parquet(self.staging.join(manifest::steps_file()), e))?;
        files.push(self.write_file(manifest::steps_file(), &steps)?);
        let live = self
            .manifest
            .reward_versions
            .iter()
            .find(|v| v.name == self.manifest.live_reward)
            .cloned()
            .ok_or_else(|| {
                StoreError::Config(format!(
                    "live reward {} is not registered",
                    self.manifest.live_reward
                ))
            })?;
        let reward_name = manifest::reward_file(&live.name);
        let rewards = tables::encode_rewards(id, &self.rewards, &live.name, &live.params_sha256)
            .map_err(|e| StoreError::parquet(self.staging.join(&reward_name), e))?;
        files.push(self.write_file(&reward_name, &rewards)?);
        files.sort_by(|a, b| a.name.cmp(&b.name));
        let record = CommitRecord {
            format_version: LOOSE_FORMAT_VERSION,
            episode_id: id,
            env: spec.name.clone(),
            seed: self.meta.seed,
            policy: self.meta.policy.clone(),
            length: self.rewards.len() as u32,
            terminated: self.cols.terminated,
            truncated: self.cols.truncated,
            success,
            returns: BTreeMap::from([(live.name.clone(), self.rewards.iter().sum())]),
            frames,
            files,
            stats: episode_stats(&spec, &self.cols, &live.name, &self.rewards),
            compacted: None,
        };
        let json = serde_json::to_vec_pretty(&record).map_err(|e| StoreError::BadManifest {
            path: self.staging.join(COMMIT_FILE),
            message: e.to_string(),
        })?;
        manifest::write_synced(&self.staging.join(COMMIT_FILE), &json)?;
        manifest::sync_dir(&self.staging)?;
        // Before the episode is visible: an older hbl must not meet its tables unwarned.
        self.ds.require_format_version(LOOSE_FORMAT_VERSION)?;
        let episodes = manifest::episodes_dir(&self.ds.dir);
        let target = episodes.join(manifest::episode_dir_name(id));
        fs::rename(&self.staging, &target)
            .map_err(|e| StoreError::io("committing an episode", &target, e))?;
        self.done = true;
        manifest::sync_dir(&episodes)?;
        {
            let mut ids = lock(&self.ds.ids);
            ids.in_flight.remove(&id);
            ids.used.insert(id);
        }
        tracing::debug!(episode = id, steps = record.length, "committed episode");
        Ok(record)
    }

    fn write_file(&self, name: &str, bytes: &[u8]) -> Result<FileEntry> {
        manifest::write_synced(&self.staging.join(name), bytes)?;
        Ok(FileEntry::of_bytes(name, bytes))
    }
}

impl Drop for EpisodeWriter<'_> {
    fn drop(&mut self) {
        if self.done {
            return;
        }
        // Discarded (aborted, failed or interrupted): remove what it wrote and free its id.
        for video in self.videos.drain(..) {
            video.abandon();
        }
        if let Err(e) = fs::remove_dir_all(&self.staging) {
            tracing::warn!(path = %self.staging.display(), error = %e, "could not remove a discarded episode's staging directory");
        }
        lock(&self.ds.ids).in_flight.remove(&self.id);
    }
}

fn episode_stats(spec: &EnvSpec, c: &StepColumns, reward: &str, rewards: &[f64]) -> StatsMap {
    let mut out = StatsMap::new();
    let s = spec.state_dim as usize;
    for i in 0..s {
        let name = spec.state_names.get(i).map_or_else(
            || format!("observation[{i}]"),
            |n| format!("observation.{n}"),
        );
        let st = out.entry(name).or_default();
        for row in c.observation.chunks_exact(s) {
            st.push(f64::from(row[i]));
        }
    }
    let a = spec.action.dim();
    for (i, d) in spec.action.dims.iter().enumerate() {
        let st = out.entry(format!("action.{}", d.name)).or_default();
        for (row, idx) in c.action.chunks_exact(a).zip(&c.action_index) {
            if idx.is_some() {
                st.push(row[i]);
            }
        }
    }
    let width = spec.sim_state_len();
    let mut offset = 0;
    for f in &spec.sim_state_fields {
        for j in 0..f.len as usize {
            let name = if f.len == 1 {
                format!("sim_state.{}", f.name)
            } else {
                format!("sim_state.{}[{j}]", f.name)
            };
            let st = out.entry(name).or_default();
            for row in c.sim_state.chunks_exact(width.max(1)) {
                st.push(row[offset + j]);
            }
        }
        offset += f.len as usize;
    }
    let st = out.entry(format!("reward.{reward}")).or_default();
    for &r in rewards {
        st.push(r);
    }
    out
}
