//! Minari export: an hbl dataset as a local Minari dataset (`OUT/data/metadata.json`, one
//! `OUT/data/<i>/` per episode in id order) that `minari.load_dataset` opens.
//!
//! Observations by mode — the state vector (`Box` float32), one camera's decoded frames
//! (`Box` uint8 `(h, w, 3)`), or a `Dict` of the state and every RGB camera — or, for a dataset
//! hbl imported from Minari, the source's own spaces again; the executed action (`Box`
//! float64 over each dimension's range, or the source's action space); the chosen reward
//! version; `infos` carrying the simulator-state record (one key per field, in its dtype) and
//! `hbl_action_index` (the discrete action of row k, -1 on the last row).

use std::path::{Path, PathBuf};
use std::time::Instant;

use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::Field;
use serde::Serialize;
use serde_json::{Value, json};

use super::meta::{self, HblSection, Layout, Part, SourceSidecar};
use super::space::{NumType, Space};
use super::storage::{self, DataFormat};
use crate::export::{ExportError, FieldNote, Result};
use crate::spec::{CameraKind, DType};
use crate::store::{CommitRecord, Dataset, Manifest};

/// What the observations of an export are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ObservationMode {
    /// The state vector.
    State,
    /// One RGB camera's frames.
    Image,
    /// A `Dict` of `state` and every RGB camera by name.
    Dict,
}

/// What to export.
#[derive(Debug, Clone)]
pub struct MinariOptions {
    /// Reward version for `rewards`; the live version when `None`.
    pub reward_version: Option<String>,
    /// Only these episode ids (all when `None`).
    pub episodes: Option<crate::export::EpisodeList>,
    /// The observation mode; `None`: the source's spaces for a dataset imported from Minari,
    /// else the state.
    pub observations: Option<ObservationMode>,
    /// The camera of `Image` observations (the first RGB camera when `None`).
    pub camera: Option<String>,
    pub data_format: DataFormat,
    /// The Minari dataset id; `hbl/<output directory name>-v0` when `None`.
    pub dataset_id: Option<String>,
}

impl Default for MinariOptions {
    fn default() -> Self {
        MinariOptions {
            reward_version: None,
            episodes: None,
            observations: None,
            camera: None,
            data_format: DataFormat::Arrow,
            dataset_id: None,
        }
    }
}

/// What an export did.
#[derive(Debug, Clone, Serialize)]
pub struct MinariSummary {
    pub out: PathBuf,
    pub dataset_id: String,
    pub data_format: DataFormat,
    pub episodes: usize,
    pub steps: u64,
    pub reward_version: String,
    /// The observation and action spaces, described (`Box(float32, [6])`).
    pub observation_space: String,
    pub action_space: String,
    /// The Gymnasium environment id the env spec names.
    pub env_id: String,
    /// The env spec is the source's own (a dataset hbl imported from Minari): what
    /// `recover_environment()` makes is the source's environment. Otherwise it names
    /// `meta::ENTRY_POINT` over the hbl environment `env`.
    pub source_env_spec: bool,
    /// The hbl environment the episodes were recorded in.
    pub env: String,
    pub infos: Vec<String>,
    pub notes: Vec<FieldNote>,
    pub bytes: u64,
    /// The exported episodes' stored bytes in the hbl dataset.
    pub dataset_bytes: u64,
    pub elapsed_s: f64,
}

/// Exports the dataset at `src` to a new or empty directory `out`; on a failure removes what
/// it wrote.
pub fn export_minari(src: &Path, out: &Path, opts: &MinariOptions) -> Result<MinariSummary> {
    let started = Instant::now();
    let (ds, episodes) = crate::export::open_episodes(src, opts.episodes.as_ref())?;
    let m = ds.manifest().clone();
    let reward = opts
        .reward_version
        .clone()
        .unwrap_or_else(|| m.live_reward.clone());
    crate::export::require_reward(&episodes, &reward)?;
    let sidecar = read_sidecar(src)?;
    let mut notes = Vec::new();
    let (layout, mode) = plan_layout(&m, opts, sidecar.as_ref(), &mut notes)?;
    let action_space = match sidecar.as_ref().and_then(source_space("action_space")) {
        Some(s) if s.flat_len() == m.env.action.dim() => s,
        _ => Space::Box {
            dtype: NumType::F64,
            shape: vec![m.env.action.dim()],
            low: m.env.action.dims.iter().map(|d| d.low).collect(),
            high: m.env.action.dims.iter().map(|d| d.high).collect(),
        },
    };
    let dataset_id = meta::dataset_id(opts.dataset_id.as_deref(), out)?;
    let created = crate::export::create_output_dir(out)?;
    let plan = Plan {
        ds: &ds,
        layout,
        action_space,
        reward: &reward,
        format: opts.data_format,
        sidecar: sidecar.as_ref(),
    };
    match plan.write(&episodes, out, &dataset_id, mode) {
        Ok((steps, infos, env_id, source_env_spec)) => {
            let dataset_bytes = crate::export::exported_bytes(&ds, &episodes)?;
            Ok(MinariSummary {
                out: out.to_path_buf(),
                dataset_id,
                data_format: opts.data_format,
                episodes: episodes.len(),
                steps,
                reward_version: reward.clone(),
                observation_space: plan.layout.space.describe(),
                action_space: plan.action_space.describe(),
                env_id,
                source_env_spec,
                env: m.env.name.clone(),
                infos,
                notes,
                bytes: crate::export::lerobot::dir_size(out),
                dataset_bytes,
                elapsed_s: started.elapsed().as_secs_f64(),
            })
        }
        Err(e) => {
            crate::export::clean_output_dir(out, created);
            Err(e)
        }
    }
}

/// `minari/source.json` of a dataset hbl imported from Minari.
fn read_sidecar(src: &Path) -> Result<Option<SourceSidecar>> {
    let path = src.join(meta::SIDECAR_DIR).join(meta::SOURCE_FILE);
    match std::fs::read(&path) {
        Ok(b) => serde_json::from_slice(&b)
            .map(Some)
            .map_err(|e| ExportError::bad(&path, e.to_string())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(ExportError::io("reading the Minari sidecar", &path, e)),
    }
}

/// The source's space `key` (`observation_space`, `action_space`) kept in a sidecar.
fn source_space(key: &'static str) -> impl Fn(&SourceSidecar) -> Option<Space> {
    move |s| {
        s.metadata
            .get(key)
            .and_then(Value::as_str)
            .and_then(|t| Space::parse(t).ok())
    }
}

/// The observation layout of the export and the mode's word for the env spec.
fn plan_layout(
    m: &Manifest,
    opts: &MinariOptions,
    sidecar: Option<&SourceSidecar>,
    notes: &mut Vec<FieldNote>,
) -> Result<(Layout, &'static str)> {
    let dim = m.env.state_dim as usize;
    let state = Space::Box {
        dtype: NumType::F32,
        shape: vec![dim],
        low: vec![f64::NEG_INFINITY; dim],
        high: vec![f64::INFINITY; dim],
    };
    let rgb: Vec<_> = m
        .cameras
        .iter()
        .filter(|c| c.spec.kind == CameraKind::Rgb)
        .collect();
    for c in m
        .cameras
        .iter()
        .filter(|c| c.spec.kind == CameraKind::Depth)
    {
        if opts
            .observations
            .is_some_and(|o| o != ObservationMode::State)
        {
            notes.push(FieldNote {
                field: format!("camera {} (depth)", c.spec.name),
                placement: "not exported: Minari observations here are RGB images".into(),
            });
        }
    }
    let image = |c: &crate::store::CameraConfig| Space::image(c.spec.height_px, c.spec.width_px);
    let camera_part = |c: &crate::store::CameraConfig| Part::Camera {
        name: c.spec.name.clone(),
    };
    let state_only = |space| {
        let parts = vec![(None, Part::State { from: 0, len: dim })];
        (Layout { space, parts }, "state")
    };
    match opts.observations {
        None => match sidecar.and_then(|s| Layout::from_value(&s.layout)) {
            Some(layout) => Ok((layout, "source")),
            None => Ok(state_only(state)),
        },
        Some(ObservationMode::State) => Ok(state_only(state)),
        Some(ObservationMode::Image) => {
            let c = match &opts.camera {
                Some(name) => rgb.iter().find(|c| &c.spec.name == name).ok_or_else(|| {
                    ExportError::Plan(format!(
                        "no RGB camera {name:?} for image observations (RGB cameras: {})",
                        names(&rgb)
                    ))
                })?,
                None => rgb.first().ok_or_else(|| {
                    ExportError::Plan(
                        "image observations need an RGB camera; the dataset has none".into(),
                    )
                })?,
            };
            Ok((
                Layout {
                    space: image(c),
                    parts: vec![(None, camera_part(c))],
                },
                "image",
            ))
        }
        Some(ObservationMode::Dict) => {
            // Gymnasium sorts a Dict's keys; so does the layout.
            let mut entries: Vec<(String, Space, Part)> =
                vec![("state".into(), state, Part::State { from: 0, len: dim })];
            for c in &rgb {
                if c.spec.name == "state" {
                    return Err(ExportError::Plan(
                        "a camera named state clashes with the state key".into(),
                    ));
                }
                entries.push((c.spec.name.clone(), image(c), camera_part(c)));
            }
            entries.sort_by(|a, b| a.0.cmp(&b.0));
            let space = Space::Dict(
                entries
                    .iter()
                    .map(|(k, s, _)| (k.clone(), s.clone()))
                    .collect(),
            );
            let parts = entries.into_iter().map(|(k, _, p)| (Some(k), p)).collect();
            Ok((Layout { space, parts }, "dict"))
        }
    }
}

fn names(cams: &[&crate::store::CameraConfig]) -> String {
    let v: Vec<&str> = cams.iter().map(|c| c.spec.name.as_str()).collect();
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

/// An export decided: the dataset, the spaces and where values come from.
struct Plan<'a> {
    ds: &'a Dataset,
    layout: Layout,
    action_space: Space,
    reward: &'a str,
    format: DataFormat,
    sidecar: Option<&'a SourceSidecar>,
}

impl Plan<'_> {
    /// Writes every episode, then the dataset metadata. Returns the steps, the info keys, the
    /// env id and whether the env spec is the source's own.
    fn write(
        &self,
        episodes: &[CommitRecord],
        out: &Path,
        dataset_id: &str,
        mode: &str,
    ) -> Result<(u64, Vec<String>, String, bool)> {
        let data = out.join("data");
        let mut steps = 0u64;
        let mut info_keys = Vec::new();
        for (i, e) in episodes.iter().enumerate() {
            let dir = data.join(i.to_string());
            let rewards = self.ds.read_rewards(e.episode_id, self.reward)?;
            let (batch, keys) = self.episode_batch(e, &rewards)?;
            info_keys = keys;
            storage::write_batch(&dir, self.format, &batch)?;
            let metadata = episode_metadata(i, e, &rewards);
            meta::write_json(&dir.join(meta::METADATA_FILE), &metadata)?;
            steps += u64::from(e.length);
            tracing::debug!(episode = e.episode_id, minari_id = i, "exported");
        }
        let m = self.ds.manifest();
        let source_spec = self.sidecar.and_then(|s| {
            s.metadata
                .get("env_spec")
                .and_then(Value::as_str)
                .map(str::to_string)
        });
        let (env_spec, env_id, source_env_spec) = match source_spec {
            Some(spec) => {
                let id = serde_json::from_str::<Value>(&spec)
                    .ok()
                    .and_then(|v| v.get("id").and_then(Value::as_str).map(str::to_string))
                    .unwrap_or_default();
                (spec, id, true)
            }
            None => {
                let cameras: Vec<&str> = self
                    .layout
                    .parts
                    .iter()
                    .filter_map(|(_, p)| match p {
                        Part::Camera { name } => Some(name.as_str()),
                        Part::State { .. } => None,
                    })
                    .collect();
                let size_px = m
                    .cameras
                    .iter()
                    .find(|c| cameras.contains(&c.spec.name.as_str()))
                    .map_or(64, |c| c.spec.width_px);
                (
                    meta::env_spec_json(&m.env, mode, self.reward, &cameras, size_px),
                    meta::gym_env_id(&m.env),
                    false,
                )
            }
        };
        let policies: std::collections::BTreeSet<&str> =
            episodes.iter().map(|e| e.policy.as_str()).collect();
        let algorithm = policies.into_iter().collect::<Vec<_>>().join(",");
        let hbl = HblSection {
            env: m.env.clone(),
            fps: m.fps,
            reward_version: self.reward.to_string(),
            layout: self.layout.to_value(),
            source_dataset_id: m.dataset_id.clone(),
        };
        let size_mb = crate::export::lerobot::dir_size(out) as f64 / 1e6;
        let metadata = json!({
            "total_episodes": episodes.len(),
            "total_steps": steps,
            "data_format": self.format.name(),
            "jpeg_encoding": false,
            "observation_space": self.layout.space.to_json(),
            "action_space": self.action_space.to_json(),
            "env_spec": env_spec,
            "dataset_size": (size_mb * 10.0).round() / 10.0,
            "dataset_id": dataset_id,
            "algorithm_name": format!("hbl:{algorithm}"),
            "minari_version": meta::MINARI_VERSION,
            "hbl": hbl,
        });
        meta::write_json(&data.join(meta::METADATA_FILE), &metadata)?;
        Ok((steps, info_keys, env_id, source_env_spec))
    }

    /// One episode's record batch (`T + 1` rows) and its info keys.
    fn episode_batch(
        &self,
        e: &CommitRecord,
        rewards: &[f64],
    ) -> Result<(RecordBatch, Vec<String>)> {
        let id = e.episode_id;
        let cols = self.ds.read_step_columns(id)?;
        let rows = cols.rows();
        let t = rows - 1;
        let bad = |m: String| ExportError::Plan(format!("episode {id}: {m}"));
        let observations = self.observations(id, &cols).map_err(bad)?;
        let actions = storage::encode(&self.action_space, rows, &cols.action).map_err(bad)?;
        let mut r = rewards.to_vec();
        r.push(0.0);
        let flag = |on: bool| -> Vec<f64> {
            (0..rows)
                .map(|k| f64::from(u8::from(on && k + 1 == t)))
                .collect()
        };
        let rewards = storage::flat_array(NumType::F64, &r);
        let terminations = storage::flat_array(NumType::Bool, &flag(cols.terminated));
        let truncations = storage::flat_array(NumType::Bool, &flag(cols.truncated));
        let (infos, keys) = self.infos(&cols).map_err(bad)?;
        let mut columns: Vec<(&str, &ArrayRef)> = vec![
            ("observations", &observations),
            ("actions", &actions),
            ("rewards", &rewards),
            ("terminations", &terminations),
            ("truncations", &truncations),
        ];
        if !keys.is_empty() {
            columns.push(("infos", &infos));
        }
        let schema = storage::schema_of(&columns);
        let arrays = columns.iter().map(|(_, a)| (*a).clone()).collect();
        let batch = RecordBatch::try_new(schema, arrays).map_err(|e| bad(e.to_string()))?;
        Ok((batch, keys))
    }

    /// The observation column: each layout part from the state vector or a camera's frames.
    fn observations(&self, id: u64, cols: &crate::store::StepColumns) -> Result<ArrayRef, String> {
        let rows = cols.rows();
        let dim = self.ds.manifest().env.state_dim as usize;
        let mut arrays = Vec::new();
        let mut fields = Vec::new();
        for (i, (key, part)) in self.layout.parts.iter().enumerate() {
            let space = self.layout.part_space(i);
            let array = match part {
                Part::State { from, len } => {
                    let values: Vec<f64> = (0..rows)
                        .flat_map(|r| cols.observation[r * dim + from..r * dim + from + len].iter())
                        .map(|&v| f64::from(v))
                        .collect();
                    storage::encode(space, rows, &values)?
                }
                Part::Camera { name } => {
                    let mut reader = self.ds.frames(id, name).map_err(|e| e.to_string())?;
                    let bytes = reader.camera().spec.frame_bytes();
                    let mut all = vec![0u8; rows * bytes];
                    for r in 0..rows {
                        let got = reader
                            .next_rgb(&mut all[r * bytes..(r + 1) * bytes])
                            .map_err(|e| e.to_string())?;
                        if !got {
                            return Err(format!("camera {name} ends after {r} frames"));
                        }
                    }
                    storage::fixed_list(
                        std::sync::Arc::new(arrow_array::UInt8Array::from(all)),
                        bytes,
                    )?
                }
            };
            match key {
                None => return Ok(array),
                Some(k) => {
                    fields.push(Field::new(k, array.data_type().clone(), true));
                    arrays.push(array);
                }
            }
        }
        storage::struct_array(fields, arrays)
    }

    /// The infos column: every simulator-state field under its name (or the source's info key)
    /// and, for hbl's own datasets, `hbl_action_index`.
    fn infos(&self, cols: &crate::store::StepColumns) -> Result<(ArrayRef, Vec<String>), String> {
        let env = &self.ds.manifest().env;
        let rows = cols.rows();
        let w = env.sim_state_len();
        let mut fields = Vec::new();
        let mut arrays = Vec::new();
        let mut offset = 0;
        for f in &env.sim_state_fields {
            let len = f.len as usize;
            if self.sidecar.is_some() && f.name == super::import::STEP_FIELD {
                offset += len;
                continue;
            }
            let values: Vec<f64> = (0..rows)
                .flat_map(|r| {
                    cols.sim_state[r * w + offset..r * w + offset + len]
                        .iter()
                        .copied()
                })
                .collect();
            offset += len;
            let dtype = match f.dtype {
                DType::F64 => NumType::F64,
                DType::F32 => NumType::F32,
                DType::I32 => NumType::I32,
                DType::Bool => NumType::Bool,
            };
            let key = self
                .sidecar
                .and_then(|s| s.info_fields.iter().find(|(_, field)| field == &f.name))
                .map_or_else(|| f.name.clone(), |(k, _)| k.clone());
            let flat = storage::flat_array(dtype, &values);
            let (array, field) = if len == 1 {
                let field = Field::new(&key, flat.data_type().clone(), true);
                (flat, field)
            } else {
                let list = storage::fixed_list(flat, len)?;
                let shape: std::collections::HashMap<String, String> =
                    [("shape".to_string(), len.to_string())]
                        .into_iter()
                        .collect();
                let field = Field::new(&key, list.data_type().clone(), true).with_metadata(shape);
                (list, field)
            };
            fields.push(field);
            arrays.push(array);
        }
        if self.sidecar.is_none() {
            let index: Vec<f64> = cols
                .action_index
                .iter()
                .map(|a| a.map_or(-1.0, f64::from))
                .collect();
            let array = storage::flat_array(NumType::I64, &index);
            fields.push(Field::new(
                "hbl_action_index",
                array.data_type().clone(),
                true,
            ));
            arrays.push(array);
        }
        let keys: Vec<String> = fields.iter().map(|f| f.name().clone()).collect();
        if keys.is_empty() {
            return Ok((storage::flat_array(NumType::Bool, &[]), keys));
        }
        Ok((storage::struct_array(fields, arrays)?, keys))
    }
}

/// Minari's episode metadata (id, steps, seed, reward statistics) and hbl's own facts.
fn episode_metadata(i: usize, e: &CommitRecord, r: &[f64]) -> Value {
    let n = r.len().max(1) as f64;
    let sum: f64 = r.iter().sum();
    let mean = sum / n;
    let var = r.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    let fold = |f: fn(f64, f64) -> f64, init: f64| r.iter().copied().fold(init, f);
    json!({
        "id": i,
        "total_steps": e.length,
        "seed": e.seed,
        "rewards_sum": sum,
        "rewards_mean": mean,
        "rewards_std": var.sqrt(),
        "rewards_max": fold(f64::max, f64::NEG_INFINITY),
        "rewards_min": fold(f64::min, f64::INFINITY),
        "hbl_episode_id": e.episode_id,
        "hbl_policy": e.policy,
        "hbl_success": e.success,
    })
}
