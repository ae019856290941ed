//! `RawVecEnv`: N copies of one registered hbl environment stepped together, which the Python
//! `hbl.HblVectorEnv` (a `gymnasium.vector.VectorEnv`) wraps.
//!
//! The Python half allocates the batched numpy arrays once and binds them here
//! (`bind_outputs`); each `reset`/`step` then releases the GIL, runs the sub-environments in
//! one contiguous chunk per rayon thread (at most `current_num_threads` chunks, never one
//! task per environment: a needle step takes tens of nanoseconds, less than a task costs),
//! each writing its observation, reward and flags straight into its rows of Rust-side batch
//! buffers, and takes the GIL back to copy each buffer into its numpy array in one piece. No
//! Python object is made per environment. Autoreset is Gymnasium's `NEXT_STEP`: the step after
//! a sub-environment's episode ended resets it to the next episode of its run (its action is
//! ignored) and reports its first observation with reward 0, not terminated, not truncated.
//! Seeding follows `hbl.make`: sub-environment `i` plays episode `k` of its run seed `s_i` with
//! `episode_seed(s_i, k)`, as `hbl env run --seed s_i` does, so results depend on the seeds
//! only, whatever the thread count.

use std::sync::{Mutex, MutexGuard, TryLockError};

use hbl::env::{Env, EnvError, ImageInput, ObsMode, Observation, Step, episode_seed};
use hbl::sim::{self, EnvOptions};
use pyo3::buffer::{Element, PyBuffer};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyByteArray;
use rayon::prelude::*;

use crate::error::{env_error, internal, value_error};

/// One sub-environment and the buffers it reuses.
struct Slot {
    env: Box<dyn Env>,
    run_seed: u64,
    episode: u64,
    /// Its episode ended at the last step: the next step resets it (`NEXT_STEP`).
    pending_reset: bool,
    observation: Observation,
    step: Step,
    error: Option<SlotError>,
}

/// What went wrong in one sub-environment.
#[derive(Debug)]
enum SlotError {
    Env(EnvError),
    /// An observation of another size than the spec promised (a simulator bug).
    Shape {
        what: &'static str,
        got: usize,
        want: usize,
    },
}

/// The batch results in Rust, one row per sub-environment (bools as 0/1 bytes, which numpy
/// bool arrays viewed as `uint8` take as they are).
#[derive(Default)]
struct Batch {
    state: Vec<f32>,
    image: Vec<u8>,
    reward: Vec<f64>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
    success: Vec<u8>,
    step_index: Vec<i64>,
    episode: Vec<i64>,
}

/// The numpy arrays `bind_outputs` was given, in `Batch`'s order.
struct Outputs {
    state: Option<PyBuffer<f32>>,
    image: Option<PyBuffer<u8>>,
    reward: PyBuffer<f64>,
    terminated: PyBuffer<u8>,
    truncated: PyBuffer<u8>,
    success: PyBuffer<u8>,
    step_index: PyBuffer<i64>,
    episode: PyBuffer<i64>,
}

/// One sub-environment's rows of the batch.
struct Row<'a> {
    state: &'a mut [f32],
    image: &'a mut [u8],
    reward: &'a mut f64,
    terminated: &'a mut u8,
    truncated: &'a mut u8,
    success: &'a mut u8,
    step_index: &'a mut i64,
    episode: &'a mut i64,
}

/// A run of consecutive sub-environments and their rows, stepped by one thread.
struct Chunk<'a> {
    slots: &'a mut [Slot],
    state: &'a mut [f32],
    image: &'a mut [u8],
    reward: &'a mut [f64],
    terminated: &'a mut [u8],
    truncated: &'a mut [u8],
    success: &'a mut [u8],
    step_index: &'a mut [i64],
    episode: &'a mut [i64],
}

/// What one call does to each sub-environment.
#[derive(Clone, Copy)]
enum Op<'a> {
    /// Start episode 0 of the given run seed, or (None) the next episode of the current run.
    Reset(&'a [Option<u64>]),
    /// Step with these actions (the autoreset rule applies).
    Step(&'a [u32]),
}

struct Inner {
    slots: Vec<Slot>,
    batch: Batch,
    outputs: Option<Outputs>,
    started: bool,
    actions: Vec<u32>,
    raw_actions: Vec<i64>,
}

/// N copies of a built-in hbl environment (see `hbl.make_vec`).
#[pyclass(module = "hbl._hbl")]
pub struct RawVecEnv {
    inner: Mutex<Inner>,
    num_envs: usize,
    n_actions: u32,
    state_dim: usize,
    image_len: usize,
    spec_json: String,
    cameras_json: String,
    channels: u32,
    mode: ObsMode,
}

/// `a * b`, or a `ValueError` naming `num_envs` when the batch would not fit in memory.
fn size(a: usize, b: usize) -> PyResult<usize> {
    a.checked_mul(b)
        .ok_or_else(|| value_error("make_vec(num_envs=...)", "the batch is too large"))
}

/// `buf` cut into `n_chunks` runs of `per_chunk` sub-environments' rows of `per_env` values
/// (the last run shorter); `n_chunks` empty slices where a row holds nothing.
fn split<T>(buf: &mut [T], per_env: usize, per_chunk: usize, n_chunks: usize) -> Vec<&mut [T]> {
    if per_env == 0 {
        return (0..n_chunks).map(|_| <&mut [T]>::default()).collect();
    }
    buf.chunks_mut(per_env * per_chunk).collect()
}

impl Batch {
    fn new(n: usize, state_dim: usize, image_len: usize) -> PyResult<Self> {
        Ok(Self {
            state: vec![0.0; size(n, state_dim)?],
            image: vec![0; size(n, image_len)?],
            reward: vec![0.0; n],
            terminated: vec![0; n],
            truncated: vec![0; n],
            success: vec![0; n],
            step_index: vec![0; n],
            episode: vec![0; n],
        })
    }

    /// The slots and rows cut into one chunk per thread.
    fn chunks<'a>(
        &'a mut self,
        slots: &'a mut [Slot],
        state_dim: usize,
        image_len: usize,
        threads: usize,
    ) -> Vec<Chunk<'a>> {
        let per_chunk = slots.len().div_ceil(threads.max(1)).max(1);
        let n = slots.len().div_ceil(per_chunk);
        let mut state = split(&mut self.state, state_dim, per_chunk, n).into_iter();
        let mut image = split(&mut self.image, image_len, per_chunk, n).into_iter();
        let mut reward = self.reward.chunks_mut(per_chunk);
        let mut terminated = self.terminated.chunks_mut(per_chunk);
        let mut truncated = self.truncated.chunks_mut(per_chunk);
        let mut success = self.success.chunks_mut(per_chunk);
        let mut step_index = self.step_index.chunks_mut(per_chunk);
        let mut episode = self.episode.chunks_mut(per_chunk);
        let mut out = Vec::with_capacity(n);
        for slots in slots.chunks_mut(per_chunk) {
            // Every buffer has exactly `n` runs, so none of these runs out.
            let (
                Some(state),
                Some(image),
                Some(reward),
                Some(terminated),
                Some(truncated),
                Some(success),
                Some(step_index),
                Some(episode),
            ) = (
                state.next(),
                image.next(),
                reward.next(),
                terminated.next(),
                truncated.next(),
                success.next(),
                step_index.next(),
                episode.next(),
            )
            else {
                break;
            };
            out.push(Chunk {
                slots,
                state,
                image,
                reward,
                terminated,
                truncated,
                success,
                step_index,
                episode,
            });
        }
        out
    }
}

impl Chunk<'_> {
    /// Applies `op` to every sub-environment of the chunk; `first` is the index of its first.
    fn run(self, op: Op<'_>, first: usize, state_dim: usize, image_len: usize) {
        let Chunk {
            slots,
            state,
            image,
            reward,
            terminated,
            truncated,
            success,
            step_index,
            episode,
        } = self;
        for (j, slot) in slots.iter_mut().enumerate() {
            let row = Row {
                state: state
                    .get_mut(j * state_dim..(j + 1) * state_dim)
                    .unwrap_or_default(),
                image: image
                    .get_mut(j * image_len..(j + 1) * image_len)
                    .unwrap_or_default(),
                reward: &mut reward[j],
                terminated: &mut terminated[j],
                truncated: &mut truncated[j],
                success: &mut success[j],
                step_index: &mut step_index[j],
                episode: &mut episode[j],
            };
            slot.error = match op {
                Op::Reset(seeds) => slot.reset(seeds.get(first + j).copied().flatten(), row),
                Op::Step(actions) => slot.step(actions.get(first + j).copied().unwrap_or(0), row),
            }
            .err();
        }
    }
}

/// Copies an observation into its rows.
fn write_observation(observation: &Observation, row: &mut Row<'_>) -> Result<(), SlotError> {
    if observation.state.len() != row.state.len() {
        return Err(SlotError::Shape {
            what: "state",
            got: observation.state.len(),
            want: row.state.len(),
        });
    }
    row.state.copy_from_slice(&observation.state);
    if !row.image.is_empty() {
        let pixels = observation
            .image
            .as_ref()
            .map_or(&[][..], |f| &f.pixels[..]);
        if pixels.len() != row.image.len() {
            return Err(SlotError::Shape {
                what: "image",
                got: pixels.len(),
                want: row.image.len(),
            });
        }
        row.image.copy_from_slice(pixels);
    }
    Ok(())
}

impl Slot {
    /// Episode 0 of run `seed`, or the next episode of the current run.
    fn reset(&mut self, seed: Option<u64>, mut row: Row<'_>) -> Result<(), SlotError> {
        match seed {
            Some(seed) => (self.run_seed, self.episode) = (seed, 0),
            None => self.episode += 1,
        }
        self.pending_reset = false;
        self.env.reset_into(
            episode_seed(self.run_seed, self.episode),
            &mut self.observation,
        );
        write_observation(&self.observation, &mut row)?;
        *row.reward = 0.0;
        (*row.terminated, *row.truncated, *row.success) = (0, 0, 0);
        *row.step_index = 0;
        *row.episode = self.episode as i64;
        Ok(())
    }

    /// One step with `action`, or the autoreset of an ended episode.
    fn step(&mut self, action: u32, mut row: Row<'_>) -> Result<(), SlotError> {
        if self.pending_reset {
            return self.reset(None, row);
        }
        self.env
            .step_into(action, &mut self.step)
            .map_err(SlotError::Env)?;
        let s = &self.step;
        write_observation(&s.observation, &mut row)?;
        *row.reward = s.reward;
        *row.terminated = u8::from(s.terminated);
        *row.truncated = u8::from(s.truncated);
        *row.success = u8::from(s.info.success);
        *row.step_index = i64::from(s.info.step_index);
        *row.episode = self.episode as i64;
        self.pending_reset = s.done();
        Ok(())
    }
}

/// `obj` as a writable, C-contiguous buffer of `len` values of `T`, for `bind_outputs(name=)`.
fn output<T: Element>(obj: &Bound<'_, PyAny>, name: &str, len: usize) -> PyResult<PyBuffer<T>> {
    let context = format!("bind_outputs({name}=...)");
    let buf = PyBuffer::<T>::get(obj).map_err(|e| value_error(&context, e))?;
    if buf.readonly() || !buf.is_c_contiguous() || buf.item_count() != len {
        return Err(value_error(
            &context,
            format!(
                "needs a writable C-contiguous array of {len} values (got {} values{})",
                buf.item_count(),
                if buf.readonly() { ", read-only" } else { "" }
            ),
        ));
    }
    Ok(buf)
}

impl Outputs {
    /// Copies the batch into the numpy arrays.
    fn write(&self, py: Python<'_>, batch: &Batch) -> PyResult<()> {
        if let Some(b) = &self.state {
            b.copy_from_slice(py, &batch.state)?;
        }
        if let Some(b) = &self.image {
            b.copy_from_slice(py, &batch.image)?;
        }
        self.reward.copy_from_slice(py, &batch.reward)?;
        self.terminated.copy_from_slice(py, &batch.terminated)?;
        self.truncated.copy_from_slice(py, &batch.truncated)?;
        self.success.copy_from_slice(py, &batch.success)?;
        self.step_index.copy_from_slice(py, &batch.step_index)?;
        self.episode.copy_from_slice(py, &batch.episode)
    }
}

impl RawVecEnv {
    /// The state, or an error when another thread is inside a call: waiting for the lock
    /// while holding the GIL would deadlock with that call, which takes the GIL back to
    /// return.
    fn lock(&self) -> PyResult<MutexGuard<'_, Inner>> {
        self.inner.try_lock().map_err(|e| match e {
            TryLockError::WouldBlock => PyRuntimeError::new_err(
                "another thread is inside a call on this vector environment: use one per thread",
            ),
            TryLockError::Poisoned(_) => internal(
                "vector env",
                "a previous call panicked; make a new vector environment",
            ),
        })
    }

    /// Runs `op` over every sub-environment without the GIL, then copies the results into the
    /// bound arrays. `call` names the call in errors.
    fn run(&self, py: Python<'_>, inner: &mut Inner, op: Op<'_>, call: &str) -> PyResult<()> {
        let Inner {
            slots,
            batch,
            outputs,
            ..
        } = inner;
        let Some(outputs) = outputs.as_ref() else {
            return Err(PyRuntimeError::new_err(format!(
                "{call}: bind_outputs was not called (build the environment with hbl.make_vec)"
            )));
        };
        let (state_dim, image_len) = (self.state_dim, self.image_len);
        py.detach(|| {
            let chunks = batch.chunks(slots, state_dim, image_len, rayon::current_num_threads());
            let per_chunk = chunks.first().map_or(1, |c| c.slots.len());
            if chunks.len() == 1 {
                // One thread: no hand-over to the pool.
                for c in chunks {
                    c.run(op, 0, state_dim, image_len);
                }
            } else {
                chunks
                    .into_par_iter()
                    .enumerate()
                    .for_each(|(k, c)| c.run(op, k * per_chunk, state_dim, image_len));
            }
        });
        // The lowest failing sub-environment's error, whatever the scheduling.
        if let Some((i, err)) = slots
            .iter_mut()
            .enumerate()
            .find_map(|(i, s)| s.error.take().map(|e| (i, e)))
        {
            for s in slots.iter_mut() {
                s.error = None;
            }
            return Err(match err {
                SlotError::Env(e) => env_error(&format!("{call}: environment {i}"), &e),
                SlotError::Shape { what, got, want } => internal(
                    &format!("{call}: environment {i}"),
                    format!("its {what} observation has {got} values, the spec says {want}"),
                ),
            });
        }
        outputs.write(py, batch)
    }
}

#[pymethods]
impl RawVecEnv {
    /// Builds `num_envs` copies of environment `name`; the options as `RawEnv`'s.
    #[new]
    #[pyo3(signature = (name, num_envs, obs = "state", size = 64, cameras = "mono", reward = "v1", step_mm = 1.0, sim_latency_ms = 0, reset_latency_ms = 0))]
    #[allow(clippy::too_many_arguments)] // reason: the keyword arguments of `hbl.make_vec`
    fn new(
        py: Python<'_>,
        name: &str,
        num_envs: usize,
        obs: &str,
        size: u32,
        cameras: &str,
        reward: &str,
        step_mm: f64,
        sim_latency_ms: u64,
        reset_latency_ms: u64,
    ) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(value_error(
                "make_vec(num_envs=0)",
                "a vector environment needs at least one environment",
            ));
        }
        let mode: ObsMode = obs
            .parse()
            .map_err(|e| env_error("make_vec(obs=...)", &e))?;
        let image_input: ImageInput = cameras
            .parse()
            .map_err(|e| env_error("make_vec(cameras=...)", &e))?;
        let options = EnvOptions {
            mode,
            image_size_px: size,
            image_input,
            reward_version: reward.to_string(),
            step_size_mm: step_mm,
            sim_latency_ms,
            reset_latency_ms,
        };
        let made: Vec<Result<Box<dyn Env>, EnvError>> = py.detach(|| {
            (0..num_envs)
                .into_par_iter()
                .map(|_| sim::make_env_with(name, &options))
                .collect()
        });
        let mut envs = Vec::with_capacity(num_envs);
        for env in made {
            envs.push(env.map_err(|e| env_error(&format!("make_vec({name:?})"), &e))?);
        }
        let first = &envs[0];
        let spec_json = serde_json::to_string(first.spec()).map_err(|e| internal("make_vec", e))?;
        let cameras_json =
            serde_json::to_string(first.cameras()).map_err(|e| internal("make_vec", e))?;
        let state_dim = first.spec().state_dim as usize;
        let n_actions = first.spec().action.n_actions();
        let image_len = match (mode.has_image(), first.cameras().first()) {
            (true, Some(cam)) => size_of_frame(cam.width_px, cam.height_px, image_input)?,
            _ => 0,
        };
        let batch = Batch::new(num_envs, state_dim, image_len)?;
        let slots = envs
            .into_iter()
            .map(|env| Slot {
                env,
                run_seed: 0,
                episode: 0,
                pending_reset: false,
                observation: Observation::default(),
                step: Step::default(),
                error: None,
            })
            .collect();
        tracing::debug!(env = name, num_envs, %mode, size, cameras, "made vector environment");
        Ok(Self {
            inner: Mutex::new(Inner {
                slots,
                batch,
                outputs: None,
                started: false,
                actions: vec![0; num_envs],
                raw_actions: vec![0; num_envs],
            }),
            num_envs,
            n_actions,
            state_dim,
            image_len,
            spec_json,
            cameras_json,
            channels: image_input.channels(),
            mode,
        })
    }

    /// The environments' `EnvSpec`, as JSON.
    #[getter]
    fn spec_json(&self) -> &str {
        &self.spec_json
    }

    /// The cameras (the first is the one image observations use), as JSON.
    #[getter]
    fn cameras_json(&self) -> &str {
        &self.cameras_json
    }

    /// Channels of an image observation (3 mono, 6 stereo, 4 mono+depth).
    #[getter]
    fn image_channels(&self) -> u32 {
        self.channels
    }

    /// `state`, `image` or `mixed`.
    #[getter]
    fn mode(&self) -> &'static str {
        self.mode.as_str()
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// The batch arrays every `reset` and `step` writes into: `state` float32 `[n, state_dim]`
    /// (None in image mode), `image` uint8 `[n, h, w, c]` (None in state mode), `reward`
    /// float64 `[n]`, `terminated`, `truncated`, `success` `[n]` bytes (numpy bools viewed as
    /// uint8), `step_index`, `episode` int64 `[n]`.
    #[pyo3(signature = (state, image, reward, terminated, truncated, success, step_index, episode))]
    #[allow(clippy::too_many_arguments)] // reason: one array per output
    fn bind_outputs(
        &self,
        state: Option<Bound<'_, PyAny>>,
        image: Option<Bound<'_, PyAny>>,
        reward: Bound<'_, PyAny>,
        terminated: Bound<'_, PyAny>,
        truncated: Bound<'_, PyAny>,
        success: Bound<'_, PyAny>,
        step_index: Bound<'_, PyAny>,
        episode: Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let n = self.num_envs;
        let wants_state = self.mode != ObsMode::Image;
        if state.is_some() != wants_state || image.is_some() != self.mode.has_image() {
            return Err(value_error(
                "bind_outputs",
                format!("obs={} needs its state and image arrays exactly", self.mode),
            ));
        }
        let outputs = Outputs {
            state: state
                .map(|s| output(&s, "state", n * self.state_dim))
                .transpose()?,
            image: image
                .map(|s| output(&s, "image", n * self.image_len))
                .transpose()?,
            reward: output(&reward, "reward", n)?,
            terminated: output(&terminated, "terminated", n)?,
            truncated: output(&truncated, "truncated", n)?,
            success: output(&success, "success", n)?,
            step_index: output(&step_index, "step_index", n)?,
            episode: output(&episode, "episode", n)?,
        };
        self.lock()?.outputs = Some(outputs);
        Ok(())
    }

    /// Resets every sub-environment: `seeds[i]` starts episode 0 of run seed `seeds[i]`, None
    /// the next episode of its current run.
    fn reset(&self, py: Python<'_>, seeds: Vec<Option<u64>>) -> PyResult<()> {
        if seeds.len() != self.num_envs {
            return Err(value_error(
                "reset(seed=...)",
                format!("{} seeds for {} environments", seeds.len(), self.num_envs),
            ));
        }
        let mut guard = self.lock()?;
        if !guard.started
            && let Some(i) = seeds.iter().position(Option::is_none)
        {
            return Err(value_error(
                "reset(seed=...)",
                format!("environment {i} was never seeded: its first reset needs a seed"),
            ));
        }
        let inner = &mut *guard;
        self.run(py, inner, Op::Reset(&seeds), "reset")?;
        inner.started = true;
        Ok(())
    }

    /// Steps every sub-environment with its action (`actions`: int64 `[n]`), or resets those
    /// whose episode ended at the last step.
    fn step(&self, py: Python<'_>, actions: PyBuffer<i64>) -> PyResult<()> {
        let mut guard = self.lock()?;
        let inner = &mut *guard;
        if !inner.started {
            return Err(PyRuntimeError::new_err(
                "step(actions=...): call reset(seed=...) before step",
            ));
        }
        if actions.dimensions() != 1 || actions.item_count() != self.num_envs {
            return Err(value_error(
                "step(actions=...)",
                format!(
                    "needs one action per environment, shape ({},); got shape {:?}",
                    self.num_envs,
                    actions.shape()
                ),
            ));
        }
        actions.copy_to_slice(py, &mut inner.raw_actions)?;
        for (i, (&a, out)) in inner.raw_actions.iter().zip(&mut inner.actions).enumerate() {
            *out = u32::try_from(a)
                .ok()
                .filter(|&a| a < self.n_actions)
                .ok_or_else(|| {
                    value_error(
                        "step(actions=...)",
                        format!("actions[{i}] = {a} is not in 0..{}", self.n_actions),
                    )
                })?;
        }
        let actions = std::mem::take(&mut inner.actions);
        let result = self.run(py, inner, Op::Step(&actions), "step");
        inner.actions = actions;
        result
    }

    /// The run seed and episode index of sub-environment `index` (the episode's seed is
    /// `episode_seed(run_seed, episode)`).
    fn episode_of(&self, index: usize) -> PyResult<(u64, u64)> {
        let guard = self.lock()?;
        let slot = guard
            .slots
            .get(index)
            .ok_or_else(|| value_error("index", format!("no environment {index}")))?;
        Ok((slot.run_seed, slot.episode))
    }

    /// Draws sub-environment `index`'s current state with its first camera (RGB24 bytes).
    fn render<'py>(&self, py: Python<'py>, index: usize) -> PyResult<Bound<'py, PyByteArray>> {
        let mut guard = self.lock()?;
        let slot = guard
            .slots
            .get_mut(index)
            .ok_or_else(|| value_error("render", format!("no environment {index}")))?;
        let Some(spec) = slot.env.cameras().first().cloned() else {
            return Err(value_error("render", "this environment has no camera"));
        };
        let mut pixels = vec![0u8; spec.frame_bytes()];
        py.detach(|| slot.env.render(&spec.name, &mut pixels))
            .map_err(|e| env_error("render", &e))?;
        Ok(PyByteArray::new(py, &pixels))
    }
}

/// Bytes of one image observation of `input` at `width × height`.
fn size_of_frame(width: u32, height: u32, input: ImageInput) -> PyResult<usize> {
    size(
        size(width as usize, height as usize)?,
        input.channels() as usize,
    )
}
