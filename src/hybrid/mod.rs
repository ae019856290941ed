//! Hybrid Batch Learning: playback environments over the store stand where live simulators
//! do, and a direct α controller decides how many of the transitions the learner sees come
//! from playback. Owns the playback environment and the mixing schedule; knows the learner
//! only through its public API and the command line not at all.

pub mod mix;
pub mod playback;
pub mod replay_train;

pub use mix::{AlphaMixer, MixMode};
pub use playback::{PlaybackEnv, PlaybackOptions};
pub use replay_train::{
    HybridError, HybridEvaluation, RecordJoin, RecordLive, ReplayTrainPlan, ReplayTrainSummary,
    SettingsError, replay_train,
};
