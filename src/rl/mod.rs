//! The learner: the paper's DDQN variant on burn, from state, images or both.
//!
//! Parts, each usable alone so that the Hybrid Batch Learning loop can put playback
//! environments where live ones stand:
//! - `config`: every hyperparameter in one burn `Config` (`DdqnConfig`), saved as
//!   `config.json` in a run directory;
//! - `nets`: the Q-networks (`QNet`): a state MLP, a CNN (8 layers by default) with a width
//!   cap, and the mixed image + state network, with LayerNorm (default) or BatchNorm and an
//!   auxiliary head that regresses the true state;
//! - `replay`: a ring that keeps each observation once (frames as `u8`, no copy for s′), with
//!   n-step returns and one transition queue per Q-network;
//! - `augment`: DrQ's random shifts of frames (`augment_shift_px`), for encoder pre-training
//!   and end-to-end image Q-learning;
//! - `explore`: quantized Ornstein–Uhlenbeck noise with nearest-bin snapping, ε-greedy, greedy;
//! - `ddqn`: two online Q-networks, their two targets and optimisers (`Ddqn`): `act` (one
//!   batched greedy forward), `add_transition`, `update`, checkpoints;
//! - `driver`: what every training loop shares (`Driver`): the run directory, the update and
//!   evaluation schedules, the stats window, metrics rows, first-success-90 and `best/`;
//! - `train`: the `hbl train` lockstep loop over any `Vec<Box<dyn Env>>` on the driver
//!   (checkpoints, exact resume);
//! - `metrics`, `plot`: the metrics table (`metrics.csv`) and PNG learning curves;
//! - `policy`: a checkpoint as an `env::Policy` (`CheckpointPolicy::load(run_dir, &spec)`).
//!
//! The module uses `spec` and `env` only; environments come in as `Box<dyn Env>`. The compute
//! backend and device are chosen in one place, [`backend`] (the CPU, or a CUDA GPU with the
//! `cuda` feature).

pub mod augment;
pub mod backend;
pub mod config;
pub mod ddqn;
pub mod driver;
pub mod encoder;
pub mod explore;
pub mod metrics;
pub mod nets;
pub mod plot;
pub mod policy;
pub mod replay;
pub mod train;

pub use config::{
    DdqnConfig, ExplorationKind, GreedyNet, LossKind, NetConfig, NormKind, OptimizerKind,
    TargetKind,
};
pub use ddqn::{Ddqn, UpdateStats, assign_net};
pub use explore::{Explorer, OuNoise};
pub use metrics::MetricsRow;
pub use nets::{NetKind, QNet};
pub use policy::CheckpointPolicy;
pub use replay::ReplayBuffer;
pub use train::{RunInfo, TrainPlan, TrainProgress, TrainSummary, train};

/// Errors of the learner; messages name the file, field or value at fault.
#[derive(Debug, thiserror::Error)]
pub enum RlError {
    #[error("invalid learner configuration: {0}")]
    Config(String),
    #[error("observation does not fit the network: {0}")]
    Observation(String),
    #[error("{source} ({path})")]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{message} ({path})")]
    Format {
        path: std::path::PathBuf,
        message: String,
    },
    #[error("cannot save or load burn record: {message} ({path})")]
    Record {
        path: std::path::PathBuf,
        message: String,
    },
    /// A new run's directory already holds something.
    #[error("the run directory exists and is not empty: {}", path.display())]
    RunDirNotEmpty { path: std::path::PathBuf },
    #[error("run directory: {message} ({path})")]
    Run {
        path: std::path::PathBuf,
        message: String,
    },
    /// The compute device asked for cannot be used (`backend::select`).
    #[error("device: {0}")]
    Device(String),
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
}

impl RlError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        RlError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
