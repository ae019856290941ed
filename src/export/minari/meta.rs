//! The metadata both directions share: Minari's `data/metadata.json` (totals, storage format,
//! serialised spaces, the Gymnasium env spec, dataset id, Minari version) and each episode's
//! `data/<episode>/metadata.json`; the observation layout (which part of an observation is
//! the state vector and which a camera); and the sidecars — `hbl` in the dataset metadata of an
//! export (spec and layout, so that an import restores the dataset exactly), `minari/` in an
//! imported hbl dataset (the source's metadata, layout and infos, so that an export gives back
//! the source's spaces and env spec).

use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::space::Space;
use super::storage::DataFormat;
use crate::export::{ExportError, Result};
use crate::spec::EnvSpec;
use crate::store::manifest::{MAX_JSON_BYTES, read_limited};

pub const METADATA_FILE: &str = "metadata.json";
/// The Minari release whose layout this module writes (and whose datasets it was checked on).
pub const MINARI_VERSION: &str = "0.5.4";
/// The directory of an imported hbl dataset that keeps what hbl has no place for.
pub const SIDECAR_DIR: &str = "minari";
pub const SOURCE_FILE: &str = "source.json";
/// The Python entry point an exported env spec names: `make` in hbl's Python package
/// (`python/hbl/minari_env.py`), which builds the environment with the export's spaces.
pub const ENTRY_POINT: &str = "hbl.minari_env:make";

/// Which part of an observation a layout entry is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Part {
    /// `len` values of the state vector from `from`, as the part's (sub)space holds them.
    State { from: usize, len: usize },
    /// A camera's decoded RGB frame.
    Camera { name: String },
}

/// An observation space and where each of its parts lives in hbl.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub space: Space,
    /// One entry without a key (a plain space), or one per `Dict` key in the space's order.
    pub parts: Vec<(Option<String>, Part)>,
}

#[derive(Serialize, Deserialize)]
struct LayoutText {
    space: String,
    parts: Vec<(Option<String>, Part)>,
}

impl Layout {
    /// The (sub)space of part `i`.
    pub fn part_space(&self, i: usize) -> &Space {
        match &self.space {
            Space::Dict(subs) => &subs[i].1,
            s => s,
        }
    }

    pub fn to_value(&self) -> Value {
        serde_json::to_value(LayoutText {
            space: self.space.to_json(),
            parts: self.parts.clone(),
        })
        .unwrap_or(Value::Null)
    }

    pub fn from_value(v: &Value) -> Option<Self> {
        let t: LayoutText = serde_json::from_value(v.clone()).ok()?;
        Some(Layout {
            space: Space::parse(&t.space).ok()?,
            parts: t.parts,
        })
    }
}

/// What an export records of hbl in the dataset metadata (key `hbl`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HblSection {
    pub env: EnvSpec,
    pub fps: (u32, u32),
    pub reward_version: String,
    pub layout: Value,
    /// The dataset id of the hbl dataset exported.
    pub source_dataset_id: String,
}

/// What an import keeps of its source (`minari/source.json` in the hbl dataset).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SourceSidecar {
    pub dataset_id: String,
    /// The source's `metadata.json`, whole.
    pub metadata: Value,
    pub layout: Value,
    /// Numeric infos kept as simulator-state fields: `(info key, field name)`.
    pub info_fields: Vec<(String, String)>,
    /// Infos with no place in hbl, kept in `minari/infos/<episode>.arrow`.
    pub kept_infos: Vec<String>,
}

/// The Gymnasium environment id an hbl environment gets: `hbl/<name>-v<version>`, the name's
/// characters outside `[A-Za-z0-9_.-]` as `-` (`needle:two-gates` → `hbl/needle-two-gates-v1`).
pub fn gym_env_id(env: &EnvSpec) -> String {
    let name: String = env
        .name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "_.-".contains(c) {
                c
            } else {
                '-'
            }
        })
        .collect();
    format!("hbl/{name}-v{}", env.version)
}

/// The `env_spec` text of an exported hbl dataset (Gymnasium's `EnvSpec.to_json`); its kwargs
/// are `ENTRY_POINT`'s: the environment, the observation mode, the reward version, the
/// exported cameras with their side in px, and a surgery environment's step size.
pub fn env_spec_json(
    env: &EnvSpec,
    observations: &str,
    reward: &str,
    cameras: &[&str],
    size_px: u32,
) -> String {
    let mut kwargs = json!({
        "env": env.name,
        "observations": observations,
        "reward": reward,
        "cameras": cameras,
        "size": size_px,
    });
    // A surgery environment's translation range is its step size in mm.
    if env.name.starts_with("surgery:")
        && let Some(d) = env.action.dims.first()
    {
        kwargs["step_mm"] = json!(d.high);
    }
    json!({
        "id": gym_env_id(env),
        "entry_point": ENTRY_POINT,
        "reward_threshold": null,
        "nondeterministic": false,
        "max_episode_steps": env.max_steps,
        "order_enforce": true,
        "disable_env_checker": false,
        "kwargs": kwargs,
        "additional_wrappers": [],
        "vector_entry_point": null,
    })
    .to_string()
}

/// A Minari dataset id for an export to `out` (`hbl/<directory name>`, `-v0` added unless the
/// name ends in a version), or the error naming what is wrong with `id`.
pub fn dataset_id(id: Option<&str>, out: &Path) -> Result<String> {
    let id = match id {
        Some(id) => id.to_string(),
        None => {
            let name: String = out
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "dataset".into())
                .chars()
                .map(|c| {
                    if c.is_alphanumeric() || c == '_' || c == '-' {
                        c
                    } else {
                        '-'
                    }
                })
                .collect();
            if has_version(&name) {
                format!("hbl/{name}")
            } else {
                format!("hbl/{name}-v0")
            }
        }
    };
    let ok_chars = id.chars().all(|c| c.is_alphanumeric() || "_-/".contains(c));
    if !ok_chars || !has_version(&id) || id.starts_with('/') || id.ends_with('/') {
        return Err(ExportError::Plan(format!(
            "Minari dataset id {id:?} is not of the form (namespace/)name-vN"
        )));
    }
    Ok(id)
}

fn has_version(name: &str) -> bool {
    name.rsplit_once("-v").is_some_and(|(head, v)| {
        !head.is_empty() && !v.is_empty() && v.bytes().all(|b| b.is_ascii_digit())
    })
}

/// Writes a JSON value to `path` (compact, as Python's `json.dump` leaves it).
pub fn write_json(path: &Path, value: &Value) -> Result<()> {
    fs::write(path, value.to_string()).map_err(|e| ExportError::io("writing", path, e))
}

/// A Minari dataset's `data/metadata.json`, read and checked.
#[derive(Debug, Clone)]
pub struct SourceMeta {
    pub path: PathBuf,
    pub raw: Value,
    pub format: DataFormat,
    pub dataset_id: String,
    pub total_episodes: u64,
    pub total_steps: u64,
    pub observation_space: Space,
    pub action_space: Space,
    /// Present when hbl wrote the dataset.
    pub hbl: Option<HblSection>,
}

/// Reads `data_dir/metadata.json`: a storage hbl reads, images not JPEG-encoded, both spaces
/// serialised and of kinds hbl has a place for.
pub fn read_metadata(data_dir: &Path) -> Result<SourceMeta> {
    let path = data_dir.join(METADATA_FILE);
    let bytes = read_limited(&path, "the Minari dataset's metadata", MAX_JSON_BYTES)?;
    let raw: Value =
        serde_json::from_slice(&bytes).map_err(|e| ExportError::bad(&path, e.to_string()))?;
    let bad = |m: String| ExportError::bad(&path, m);
    let text = |key: &str| raw.get(key).and_then(Value::as_str);
    let count = |key: &str| {
        raw.get(key)
            .and_then(Value::as_u64)
            .ok_or_else(|| bad(format!("metadata has no {key}")))
    };
    let format_name = text("data_format").unwrap_or("");
    let format = DataFormat::parse(format_name).ok_or_else(|| {
        bad(format!(
            "data_format {format_name:?}: hbl reads Minari's arrow and parquet storage (not hdf5)"
        ))
    })?;
    let space = |key: &str| -> Result<Space> {
        let s = text(key).ok_or_else(|| {
            bad(format!(
                "metadata has no {key} (Minari would make the environment to learn it; hbl cannot)"
            ))
        })?;
        Space::parse(s).map_err(|m| {
            bad(format!(
                "{key} is {m}, which hbl cannot represent (it takes Box, Discrete, MultiDiscrete, MultiBinary and a Dict of them)"
            ))
        })
    };
    let observation_space = space("observation_space")?;
    let action_space = space("action_space")?;
    let jpeg = raw
        .get("jpeg_encoding")
        .and_then(Value::as_bool)
        .unwrap_or(true);
    let has_image = |s: &Space| match s {
        Space::Dict(subs) => subs.iter().any(|(_, s)| is_minari_image(s)),
        s => is_minari_image(s),
    };
    if jpeg && has_image(&observation_space) {
        return Err(bad(
            "images are JPEG-encoded (jpeg_encoding true), which hbl does not decode; write the dataset with jpeg_encoding=False".into(),
        ));
    }
    let hbl = match raw.get("hbl") {
        Some(v) => Some(
            serde_json::from_value(v.clone())
                .map_err(|e| bad(format!("its hbl section does not parse: {e}")))?,
        ),
        None => None,
    };
    Ok(SourceMeta {
        dataset_id: text("dataset_id").unwrap_or("").to_string(),
        total_episodes: count("total_episodes")?,
        total_steps: count("total_steps")?,
        observation_space,
        action_space,
        format,
        hbl,
        raw,
        path,
    })
}

/// Minari's own image test (`is_image_space`): a `uint8` Box of 2 or 3 dimensions, at least
/// 32×32, over `0..=255` — what it JPEG-encodes by default.
fn is_minari_image(s: &Space) -> bool {
    matches!(s, Space::Box { dtype: super::space::NumType::U8, shape, low, high }
        if (shape.len() == 2 || shape.len() == 3) && shape[0] >= 32 && shape[1] >= 32
            && low.iter().all(|&v| v == 0.0) && high.iter().all(|&v| v == 255.0))
}

/// One episode's `metadata.json` (`{}` when it has none).
pub fn read_episode_metadata(dir: &Path) -> Result<Value> {
    let path = dir.join(METADATA_FILE);
    if fs::symlink_metadata(&path).is_err() {
        return Ok(json!({}));
    }
    let bytes = read_limited(&path, "an episode's metadata", MAX_JSON_BYTES)?;
    serde_json::from_slice(&bytes).map_err(|e| ExportError::bad(&path, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_follow_minaris_form() {
        let out = Path::new("/x/needle-two-gates");
        assert_eq!(dataset_id(None, out).unwrap(), "hbl/needle-two-gates-v0");
        assert_eq!(
            dataset_id(None, Path::new("/x/run-v3")).unwrap(),
            "hbl/run-v3"
        );
        assert_eq!(dataset_id(Some("a/b/c-v1"), out).unwrap(), "a/b/c-v1");
        assert!(dataset_id(Some("no version"), out).is_err());
        let env = crate::spec::EnvSpec {
            name: "needle:two-gates".into(),
            version: 1,
            state_dim: 1,
            state_names: vec![],
            action: crate::spec::ActionSpec { dims: vec![] },
            control_period_ns: 1,
            max_steps: 5,
            sim_state_fields: vec![],
        };
        assert_eq!(gym_env_id(&env), "hbl/needle-two-gates-v1");
    }
}
