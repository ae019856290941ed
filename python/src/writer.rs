//! `RawDatasetWriter` and `RawEpisodeWriter`: hbl's episode store written from Python, for
//! episodes of any environment (`hbl.DatasetWriter` and `hbl.RecordEpisodes` wrap them); and
//! `write_reward_version`, a reward version of a committed dataset (`hbl.Dataset.reshape`).
//!
//! They are `hbl::store::DatasetWriter` and `EpisodeWriter` themselves, so a recorded episode
//! gets exactly the store's checks, staging, video encoding, checksums and atomic commit. An
//! `EpisodeWriter` borrows its `DatasetWriter`, which a Python object cannot hold (and this
//! crate writes no unsafe code to pretend it can); so each episode is written by a thread of
//! its own that owns a share of the dataset writer, begins the episode there and serves the
//! episode's calls one at a time over a channel: every call waits for its answer (so a bad
//! step is refused by the call that wrote it), with the GIL released while the thread checks,
//! encodes frames and commits. Dropping or aborting the episode ends the thread without a
//! commit, which discards the episode: its staging directory goes and nothing becomes
//! visible. Only RGB cameras are written from Python (frames arrive as `H·W·3` bytes).

use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;

use hbl::spec::{CameraKind, CameraSpec, EnvSpec};
use hbl::store::manifest::{CameraConfig, RewardVersion, Shard};
use hbl::store::video::CodecProfile;
use hbl::store::{DatasetConfig, DatasetWriter, EpisodeMeta, Frame, StepInput, StoreError};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::error::{HblError, internal, value_error};

/// How a store error reaches Python: the class of exception and its message (made in the
/// episode's thread, where the error is).
#[derive(Debug)]
enum Failure {
    /// A bad argument: a step, frame or spec the store refuses (`ValueError`).
    Value(String),
    /// A call in the wrong state, e.g. a commit before the episode ended (`RuntimeError`).
    State(String),
    /// I/O, encoding, a lock held elsewhere (`hbl.HblError`).
    Other(String),
}

impl Failure {
    fn of(e: &StoreError) -> Self {
        let message = e.to_string();
        match e {
            StoreError::BadStep { .. }
            | StoreError::Config(_)
            | StoreError::AlreadyExists { .. } => Failure::Value(message),
            StoreError::BadEpisode { .. } => Failure::State(message),
            _ => Failure::Other(message),
        }
    }

    fn into_py(self, context: &str) -> PyErr {
        match self {
            Failure::Value(m) => PyValueError::new_err(format!("{context}: {m}")),
            Failure::State(m) => PyRuntimeError::new_err(format!("{context}: {m}")),
            Failure::Other(m) => HblError::new_err(format!("{context}: {m}")),
        }
    }
}

/// One row's data: the observation, the sim-state record and one RGB frame per camera.
struct Row {
    observation: Vec<f32>,
    sim_state: Vec<f64>,
    frames: Vec<Vec<u8>>,
}

/// A call on the episode, served by its thread.
enum Call {
    Reset(Row),
    Step {
        action_index: u32,
        action: Vec<f64>,
        reward: f64,
        row: Row,
        terminated: bool,
        truncated: bool,
    },
    Commit {
        success: bool,
    },
}

/// What a call answers: nothing, or the committed episode's id.
type Answer = Result<Option<u64>, Failure>;

/// An hbl dataset created for writing from Python (see `hbl.DatasetWriter`).
#[pyclass(module = "hbl._hbl")]
pub struct RawDatasetWriter {
    /// `None` once closed; episodes in flight hold shares of their own.
    ds: Mutex<Option<Arc<DatasetWriter>>>,
    manifest_json: String,
}

#[pymethods]
impl RawDatasetWriter {
    /// Creates the dataset `path` (a new or empty directory) for the environment `spec_json`
    /// (an `EnvSpec` as JSON) with the RGB cameras `cameras_json` (a JSON list of
    /// `CameraSpec`s, encoded with hbl's default codec), whose live reward version is named
    /// `live_reward` (its function is `<env name>/live`: the rewards the environment gave).
    #[new]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        spec_json: &str,
        cameras_json: &str,
        live_reward: &str,
    ) -> PyResult<Self> {
        let env: EnvSpec = serde_json::from_str(spec_json)
            .map_err(|e| value_error("DatasetWriter(spec)", format!("not an EnvSpec: {e}")))?;
        env.validate()
            .map_err(|m| value_error("DatasetWriter(spec)", m))?;
        let cameras: Vec<CameraSpec> = serde_json::from_str(cameras_json).map_err(|e| {
            value_error(
                "DatasetWriter(cameras)",
                format!("not a list of cameras: {e}"),
            )
        })?;
        if let Some(c) = cameras.iter().find(|c| c.kind != CameraKind::Rgb) {
            return Err(value_error(
                "DatasetWriter(cameras)",
                format!(
                    "camera {} is {:?}: only RGB cameras are written from Python",
                    c.name, c.kind
                ),
            ));
        }
        let fps_num = u32::try_from(1_000_000_000 / env.control_period_ns)
            .unwrap_or(u32::MAX)
            .max(1);
        let config = DatasetConfig {
            live_reward: RewardVersion::new(
                live_reward,
                &format!("{}/live", env.name),
                serde_json::json!({}),
            ),
            env,
            cameras: cameras
                .into_iter()
                .map(|spec| CameraConfig {
                    spec,
                    profile: CodecProfile::default(),
                })
                .collect(),
            fps: (fps_num, 1),
            shard: Shard::default(),
        };
        let ds = py
            .detach(|| DatasetWriter::create(&path, config))
            .map_err(|e| Failure::of(&e).into_py(&format!("DatasetWriter({})", path.display())))?;
        let manifest_json =
            serde_json::to_string(&ds.manifest()).map_err(|e| internal("DatasetWriter", e))?;
        Ok(Self {
            ds: Mutex::new(Some(Arc::new(ds))),
            manifest_json,
        })
    }

    /// The manifest as written at creation (JSON).
    #[getter]
    fn manifest_json(&self) -> &str {
        &self.manifest_json
    }

    /// Begins an episode (the next free id) recorded with `seed` by policy `policy`.
    fn begin_episode(
        &self,
        py: Python<'_>,
        seed: u64,
        policy: String,
    ) -> PyResult<RawEpisodeWriter> {
        let ds = self.lock()?.as_ref().map(Arc::clone).ok_or_else(|| {
            PyRuntimeError::new_err("DatasetWriter.episode: the writer is closed")
        })?;
        py.detach(|| RawEpisodeWriter::spawn(ds, EpisodeMeta { seed, policy }))
            .map_err(|f| f.into_py("DatasetWriter.episode"))
    }

    /// Releases the dataset (its write lock goes once no episode is in flight). Idempotent.
    fn close(&self) -> PyResult<()> {
        self.lock()?.take();
        Ok(())
    }

    #[getter]
    fn closed(&self) -> PyResult<bool> {
        Ok(self.lock()?.is_none())
    }
}

impl RawDatasetWriter {
    fn lock(&self) -> PyResult<MutexGuard<'_, Option<Arc<DatasetWriter>>>> {
        self.ds
            .lock()
            .map_err(|_| internal("DatasetWriter", "a writer call panicked"))
    }
}

/// The thread writing one episode and the ends of its channels.
struct Worker {
    calls: Sender<Call>,
    answers: Receiver<Answer>,
    thread: JoinHandle<()>,
}

/// One episode being written (see `hbl.DatasetWriter.episode`). Dropped or aborted without a
/// commit, it is discarded.
#[pyclass(module = "hbl._hbl")]
pub struct RawEpisodeWriter {
    id: u64,
    /// `None` once committed or aborted.
    worker: Mutex<Option<Worker>>,
}

impl RawEpisodeWriter {
    /// Starts the episode's thread, which begins the episode and answers with its id.
    fn spawn(ds: Arc<DatasetWriter>, meta: EpisodeMeta) -> Result<Self, Failure> {
        let (calls, call_rx) = mpsc::channel::<Call>();
        let (answer_tx, answers) = mpsc::channel::<Answer>();
        let thread = std::thread::Builder::new()
            .name("hbl-episode-writer".into())
            .spawn(move || serve(&ds, meta, &call_rx, &answer_tx))
            .map_err(|e| {
                Failure::Other(format!("cannot start the episode's writer thread: {e}"))
            })?;
        let id = match answers.recv() {
            Ok(Ok(Some(id))) => id,
            Ok(Err(f)) => return Err(f),
            Ok(Ok(None)) | Err(_) => {
                return Err(Failure::Other("the episode's writer thread stopped".into()));
            }
        };
        Ok(Self {
            id,
            worker: Mutex::new(Some(Worker {
                calls,
                answers,
                thread,
            })),
        })
    }

    /// Sends `call` and waits (without the GIL) for its answer. The worker leaves its slot
    /// for the wait (a lock guard cannot cross into the GIL-free closure) and comes back after.
    fn call(&self, py: Python<'_>, context: &str, call: Call) -> PyResult<Option<u64>> {
        let mut guard = self.worker.try_lock().map_err(|_| {
            PyRuntimeError::new_err(format!("{context}: another thread is writing this episode"))
        })?;
        let worker = guard.take().ok_or_else(|| {
            PyRuntimeError::new_err(format!(
                "{context}: the episode was already committed or aborted"
            ))
        })?;
        let (worker, answer) = py.detach(move || {
            let answer = worker
                .calls
                .send(call)
                .ok()
                .and_then(|()| worker.answers.recv().ok());
            (worker, answer)
        });
        *guard = Some(worker);
        match answer {
            Some(Ok(v)) => Ok(v),
            Some(Err(f)) => Err(f.into_py(context)),
            None => Err(internal(context, "the episode's writer thread stopped")),
        }
    }

    /// Ends the thread (a pending episode is discarded by it) and waits for it.
    fn finish(&self, py: Python<'_>) -> PyResult<()> {
        let worker = self
            .worker
            .lock()
            .map_err(|_| internal("episode", "a writer call panicked"))?
            .take();
        if let Some(Worker { calls, thread, .. }) = worker {
            drop(calls);
            py.detach(|| thread.join())
                .map_err(|_| internal("episode", "the episode's writer thread panicked"))?;
        }
        Ok(())
    }
}

/// One row's arguments, the frames (`bytes`, `H·W·3` RGB each) copied for the thread.
fn row(observation: Vec<f32>, sim_state: Vec<f64>, frames: &[Bound<'_, PyBytes>]) -> Row {
    Row {
        observation,
        sim_state,
        frames: frames.iter().map(|f| f.as_bytes().to_vec()).collect(),
    }
}

#[pymethods]
impl RawEpisodeWriter {
    /// The episode's id in the dataset.
    #[getter]
    fn id(&self) -> u64 {
        self.id
    }

    /// Writes row 0: the observation (and sim-state record, frames) after `reset`.
    fn reset(
        &self,
        py: Python<'_>,
        observation: Vec<f32>,
        sim_state: Vec<f64>,
        frames: Vec<Bound<'_, PyBytes>>,
    ) -> PyResult<()> {
        let call = Call::Reset(row(observation, sim_state, &frames));
        self.call(py, "episode.add_step", call).map(|_| ())
    }

    /// Writes one transition: the action taken from the last row (its flat index and the
    /// executed vector), its reward, and the row reached.
    #[allow(clippy::too_many_arguments)] // reason: one transition's fields, as Python passes them
    fn step(
        &self,
        py: Python<'_>,
        action_index: u32,
        action: Vec<f64>,
        reward: f64,
        observation: Vec<f32>,
        sim_state: Vec<f64>,
        frames: Vec<Bound<'_, PyBytes>>,
        terminated: bool,
        truncated: bool,
    ) -> PyResult<()> {
        let call = Call::Step {
            action_index,
            action,
            reward,
            row: row(observation, sim_state, &frames),
            terminated,
            truncated,
        };
        self.call(py, "episode.add_step", call).map(|_| ())
    }

    /// Commits the episode atomically (it must have terminated or truncated); returns its id.
    fn commit(&self, py: Python<'_>, success: bool) -> PyResult<u64> {
        let id = self.call(py, "episode.commit", Call::Commit { success })?;
        self.finish(py)?;
        id.ok_or_else(|| internal("episode.commit", "the commit gave no episode id"))
    }

    /// Discards the episode: nothing of it becomes visible. Idempotent; a no-op after commit.
    fn abort(&self, py: Python<'_>) -> PyResult<()> {
        self.finish(py)
    }

    #[getter]
    fn done(&self) -> PyResult<bool> {
        Ok(self
            .worker
            .lock()
            .map_err(|_| internal("episode", "a writer call panicked"))?
            .is_none())
    }
}

/// The episode's thread: begins the episode, answers with its id, then serves calls until a
/// commit or until the caller hangs up (which drops, so discards, the episode).
fn serve(ds: &DatasetWriter, meta: EpisodeMeta, calls: &Receiver<Call>, answers: &Sender<Answer>) {
    let mut ep = match ds.begin_episode(meta, None) {
        Ok(ep) => ep,
        Err(e) => {
            let _ = answers.send(Err(Failure::of(&e)));
            return;
        }
    };
    if answers.send(Ok(Some(ep.id()))).is_err() {
        return;
    }
    while let Ok(call) = calls.recv() {
        let answer = match call {
            Call::Reset(r) => {
                let frames: Vec<Frame<'_>> = r.frames.iter().map(|f| Frame::Rgb(f)).collect();
                ep.reset(&r.observation, &r.sim_state, &frames)
                    .map(|()| None)
            }
            Call::Step {
                action_index,
                action,
                reward,
                row: r,
                terminated,
                truncated,
            } => {
                let frames: Vec<Frame<'_>> = r.frames.iter().map(|f| Frame::Rgb(f)).collect();
                ep.step(StepInput {
                    action_index,
                    action: &action,
                    reward,
                    observation: &r.observation,
                    sim_state: &r.sim_state,
                    frames: &frames,
                    terminated,
                    truncated,
                })
                .map(|()| None)
            }
            Call::Commit { success } => {
                let answer = ep.commit(success).map(|record| Some(record.episode_id));
                let _ = answers.send(answer.map_err(|e| Failure::of(&e)));
                return;
            }
        };
        if answers.send(answer.map_err(|e| Failure::of(&e))).is_err() {
            return;
        }
    }
}

/// Stores `rewards` (`(episode id, one reward per transition)` each, computed in Python by a
/// user's reward function) as reward version `name` of the dataset at `path`, under reward
/// function `function` with parameters `params_json`: `hbl reshape`'s checks and crash-safe
/// writes (`hbl::record::reshape::store_rewards`), with the GIL released. With `url` (an
/// s3:// dataset, `path` its mirror) they are stored in the mirror under its lock and pushed
/// (`hbl::remote::update_in_place`, as `hbl reshape s3://…`). Returns the episodes given, those
/// written and those already holding exactly these rewards.
#[pyfunction]
#[pyo3(signature = (path, name, function, params_json, rewards, force, url=None))]
#[allow(clippy::too_many_arguments)] // reason: one Python call's arguments, passed through
pub fn write_reward_version(
    py: Python<'_>,
    path: PathBuf,
    name: &str,
    function: &str,
    params_json: &str,
    rewards: Vec<(u64, Vec<f64>)>,
    force: bool,
    url: Option<String>,
) -> PyResult<(usize, usize, usize)> {
    let context = format!("Dataset.reshape(name={name:?})");
    let params: serde_json::Value = serde_json::from_str(params_json)
        .map_err(|e| value_error(&context, format!("params: {e}")))?;
    let version = RewardVersion::new(name, function, params);
    if let Some(url) = url {
        if force {
            return Err(value_error(
                &context,
                format!(
                    "force=True would overwrite reward tables that {url}'s commit records name, and hbl never overwrites an object a commit record names; choose another name"
                ),
            ));
        }
        let url = match hbl::remote::RemoteUrl::parse(&url) {
            Some(Ok(u)) => u,
            Some(Err(e)) => return Err(value_error(&context, e)),
            None => return Err(value_error(&context, format!("{url} is not an s3:// URL"))),
        };
        let pushed = py.detach(|| -> Result<_, RemoteReshapeError> {
            let remote =
                hbl::remote::Remote::connect(&url, &hbl::remote::RemoteOptions::default())?;
            hbl::remote::update_in_place(
                &remote,
                &path,
                |writer| {
                    hbl::record::reshape::store_rewards_with(
                        writer,
                        version,
                        &rewards,
                        false,
                        &|_, _| {},
                    )
                    .map_err(RemoteReshapeError::Record)
                },
                &|| {},
            )
        });
        let (summary, _) = pushed.map_err(|e| match e {
            RemoteReshapeError::Record(e) => reward_error(&context, e),
            RemoteReshapeError::Remote(e) => HblError::new_err(format!("{context}: {e}")),
        })?;
        return Ok((summary.episodes, summary.written, summary.unchanged));
    }
    let summary = py
        .detach(|| hbl::record::reshape::store_rewards(&path, version, &rewards, force, &|_, _| {}))
        .map_err(|e| reward_error(&context, e))?;
    Ok((summary.episodes, summary.written, summary.unchanged))
}

/// What can stop a reshape of an s3:// dataset: the store's refusal, or object storage's.
enum RemoteReshapeError {
    Record(hbl::record::RecordError),
    Remote(hbl::remote::RemoteError),
}

impl From<hbl::remote::RemoteError> for RemoteReshapeError {
    fn from(e: hbl::remote::RemoteError) -> Self {
        Self::Remote(e)
    }
}

/// A refusal of a reward write: `ValueError` where the rewards, name or episodes given are at
/// fault, else `HblError`.
fn reward_error(context: &str, e: hbl::record::RecordError) -> PyErr {
    use hbl::record::RecordError;
    let message = format!("{context}: {e}");
    match &e {
        RecordError::RewardName { .. }
        | RecordError::RewardParamsDiffer { .. }
        | RecordError::LiveRewardFixed { .. }
        | RecordError::Plan(_)
        | RecordError::Store(
            StoreError::RewardsDiffer { .. }
            | StoreError::BadEpisode { .. }
            | StoreError::BadStep { .. }
            | StoreError::NoSuchEpisode { .. },
        ) => PyValueError::new_err(message),
        _ => HblError::new_err(message),
    }
}
