//! LeRobot v3.0 export and import.
//!
//! Export writes `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`,
//! `meta/episodes/chunk-000/file-000.parquet`, `data/chunk-XXX/file-XXX.parquet` (many episodes
//! per file, one row group per episode) and `videos/observation.images.<camera>/chunk-XXX/
//! file-XXX.mp4` (episodes concatenated by copying packets when the stored codec — H.264 or
//! AV1 — allows, else re-encoded to H.264; depth cameras as lossless 12-bit HEVC depth maps, see
//! `depth`). Each episode of `T` steps becomes `T + 1` LeRobot frames, so frame
//! counts and timestamps (`frame_index / fps`) agree with the store; what LeRobot has no place
//! for goes into declared extra columns and a sidecar (`meta/hbl/manifest.json`), listed in
//! the summary's `unmapped`.
//!
//! Import reads a v3.0 dataset — one hbl wrote (restored exactly from the sidecar and extra
//! columns) or one it did not (a new spec: continuous actions binned, the final observation
//! repeated, LeRobot's own columns kept as simulator-state fields; depth maps through LeRobot's
//! own dequantisation) — checking every data file and video against the episodes table before
//! the output is created.
//!
//! Layout: `export` (the plan and its executor), `import`, and `meta` (the layout both share
//! and the `meta/` file writers).

mod export;
mod import;
mod meta;

pub(crate) use export::dir_size;
pub use export::{CameraExport, LeRobotOptions, LeRobotSummary, export_lerobot};
pub use import::{ImportOptions, ImportSummary, import_lerobot};
pub use meta::{CODEBASE_VERSION, SIDECAR};
