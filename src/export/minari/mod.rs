//! Minari export and import: sharing datasets with the offline-RL world through Farama's
//! Minari format (the successor of D4RL), as the `minari` 0.5 release reads and writes it.
//!
//! Export writes a local Minari dataset — `data/metadata.json` (serialised spaces, the
//! Gymnasium env spec, totals, `jpeg_encoding: false`, and an `hbl` section) and one
//! `data/<episode>/` per episode with its `metadata.json` and one Arrow IPC (or Parquet) file
//! of `T + 1` rows — that `minari.load_dataset` opens. Import reads such a dataset (one hbl
//! wrote, restored exactly, or one it did not, mapped to a new spec) into a new hbl dataset,
//! keeping what hbl has no place for beside it in `minari/`.
//!
//! Layout: `space` (Gymnasium spaces in Minari's JSON), `storage` (the per-episode Arrow and
//! Parquet files and each space's column), `meta` (the metadata files, the observation layout
//! and the sidecars both directions share), `export`, `import`.

mod export;
mod import;
mod meta;
mod space;
mod storage;

pub use export::{MinariOptions, MinariSummary, ObservationMode, export_minari};
pub use import::{MinariImportOptions, MinariImportSummary, import_minari};
pub use meta::{ENTRY_POINT, MINARI_VERSION};
pub use storage::DataFormat;
