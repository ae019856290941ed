//! Minari import: a local Minari dataset (Arrow or Parquet storage) as a new hbl dataset.
//!
//! A dataset hbl wrote is restored from the `hbl` section of its metadata (spec, layout,
//! discrete action indices from `hbl_action_index`). Any other becomes a new spec: the
//! observation's `Box`, `Discrete`, `MultiDiscrete` and `MultiBinary` parts concatenated into
//! the state vector, its RGB image parts (`uint8` `(h, w, 3)`) cameras stored losslessly
//! (FFV1); `Discrete` / `MultiDiscrete` / `MultiBinary` actions one action dimension per
//! component over its integer values, a `Box` action binned over its bounds (the values kept
//! exactly); numeric infos simulator-state fields (after `minari_step`, each row's step
//! index); every other info kept beside the dataset
//! in `minari/infos/<episode>.arrow`, and the source's metadata in `minari/source.json`.
//! Everything that can be checked without reading episodes is checked before the output is
//! created; a failure later (a truncated storage file) removes the output.

use std::path::{Path, PathBuf};
use std::time::Instant;

use arrow_array::{Array, RecordBatch, StructArray};
use arrow_schema::DataType;
use serde::Serialize;
use serde_json::{Value, json};

use super::meta::{self, HblSection, Layout, Part, SourceMeta, SourceSidecar};
use super::space::Space;
use super::storage::{self, DataFormat};
use crate::export::{ExportError, FieldNote, Result, field_name};
use crate::spec::{ActionDim, ActionSpec, CameraSpec, DType, EnvSpec, FieldSpec};
use crate::store::video::CodecProfile;
use crate::store::{
    CameraConfig, DatasetConfig, DatasetWriter, EpisodeMeta, Frame, RewardVersion, Shard, StepInput,
};

/// The sim-state field of a dataset hbl did not write that holds each row's step index.
pub const STEP_FIELD: &str = "minari_step";

/// How to import.
#[derive(Debug, Clone)]
pub struct MinariImportOptions {
    /// Bins per dimension of a `Box` action (fewer when the product would not fit in 32 bits).
    pub action_bins: u32,
    /// The frame rate (and so the control period) of a dataset hbl did not write: Minari
    /// stores no time base.
    pub fps: u32,
}

impl Default for MinariImportOptions {
    fn default() -> Self {
        MinariImportOptions {
            action_bins: 21,
            fps: 30,
        }
    }
}

/// What an import did.
#[derive(Debug, Clone, Serialize)]
pub struct MinariImportSummary {
    pub out: PathBuf,
    /// `hbl` (restored from its hbl section) or `minari`.
    pub source: String,
    pub dataset_id: String,
    pub episodes: usize,
    pub steps: u64,
    pub cameras: Vec<String>,
    /// How Minari fields were mapped.
    pub notes: Vec<FieldNote>,
    /// Info keys with no place in hbl, kept in `minari/infos/`.
    pub kept_infos: Vec<String>,
    pub elapsed_s: f64,
}

/// Imports the Minari dataset at `src` (its directory, holding `data/`, or `data/` itself)
/// into a new hbl dataset at `out`.
pub fn import_minari(
    src: &Path,
    out: &Path,
    opts: &MinariImportOptions,
) -> Result<MinariImportSummary> {
    let started = Instant::now();
    let data = if src.join("data").is_dir() {
        src.join("data")
    } else {
        src.to_path_buf()
    };
    let source = meta::read_metadata(&data)?;
    let plan = plan_import(&data, &source, opts)?;
    let existed = out.exists();
    let writer = DatasetWriter::create(out, plan.config.clone())?;
    let result = plan.write(&writer, out);
    drop(writer);
    match result {
        Ok(steps) => {
            if let Err(e) = crate::store::write_card(out) {
                tracing::warn!(error = %e, "could not write the dataset card");
            }
            Ok(MinariImportSummary {
                out: out.to_path_buf(),
                source: if source.hbl.is_some() {
                    "hbl"
                } else {
                    "minari"
                }
                .into(),
                dataset_id: source.dataset_id.clone(),
                episodes: plan.episodes.len(),
                steps,
                cameras: plan
                    .config
                    .cameras
                    .iter()
                    .map(|c| c.spec.name.clone())
                    .collect(),
                notes: plan.notes,
                kept_infos: plan.kept_infos,
                elapsed_s: started.elapsed().as_secs_f64(),
            })
        }
        Err(e) => {
            crate::export::clean_output_dir(out, !existed);
            Err(e)
        }
    }
}

/// An import decided before anything is written.
struct ImportPlan<'a> {
    source: &'a SourceMeta,
    format: DataFormat,
    /// `(episode directory, its metadata)` in Minari id order.
    episodes: Vec<(PathBuf, Value)>,
    layout: Layout,
    config: DatasetConfig,
    /// `(info key, index of its sim-state field)`.
    info_fields: Vec<(String, usize)>,
    kept_infos: Vec<String>,
    notes: Vec<FieldNote>,
}

fn plan_import<'a>(
    data: &Path,
    source: &'a SourceMeta,
    opts: &MinariImportOptions,
) -> Result<ImportPlan<'a>> {
    let mut episodes = Vec::new();
    for i in 0..source.total_episodes {
        let dir = data.join(i.to_string());
        if !dir.is_dir() {
            return Err(ExportError::bad(
                &dir,
                format!(
                    "metadata.json lists {} episodes; episode {i} has no directory",
                    source.total_episodes
                ),
            ));
        }
        let m = meta::read_episode_metadata(&dir)?;
        episodes.push((dir, m));
    }
    let mut notes = Vec::new();
    let (layout, config) = match &source.hbl {
        Some(h) => restored_config(source, h)?,
        None => new_config(source, &episodes, opts, &mut notes)?,
    };
    // The infos of the first episode decide the sim-state fields of a dataset hbl did not write.
    let (info_fields, kept_infos, config) = match (&source.hbl, episodes.first()) {
        (Some(_), _) => {
            let fields = config
                .env
                .sim_state_fields
                .iter()
                .enumerate()
                .map(|(i, f)| (f.name.clone(), i))
                .collect();
            (fields, Vec::new(), config)
        }
        (None, Some((dir, _))) => {
            let (_, batch) = storage::read_episode(dir, source.format)?;
            info_mapping(batch.column_by_name("infos"), config, &mut notes)
        }
        (None, None) => (Vec::new(), Vec::new(), config),
    };
    Ok(ImportPlan {
        source,
        format: source.format,
        episodes,
        layout,
        config,
        info_fields,
        kept_infos,
        notes,
    })
}

/// The spec and layout of a dataset hbl wrote, from its hbl section.
fn restored_config(source: &SourceMeta, h: &HblSection) -> Result<(Layout, DatasetConfig)> {
    let layout = Layout::from_value(&h.layout)
        .ok_or_else(|| ExportError::bad(&source.path, "the hbl section's layout does not parse"))?;
    let cameras = layout_cameras(&layout);
    let config = DatasetConfig {
        env: h.env.clone(),
        cameras,
        fps: h.fps,
        shard: Shard::default(),
        live_reward: RewardVersion::new(&h.reward_version, "minari/rewards", json!({})),
    };
    Ok((layout, config))
}

/// One camera per image part of the layout, stored losslessly.
fn layout_cameras(layout: &Layout) -> Vec<CameraConfig> {
    layout
        .parts
        .iter()
        .enumerate()
        .filter_map(|(i, (_, p))| match p {
            Part::Camera { name } => {
                let (h, w) = layout.part_space(i).rgb_image()?;
                Some(CameraConfig {
                    spec: CameraSpec::rgb(name, w, h),
                    profile: CodecProfile::ffv1(),
                })
            }
            Part::State { .. } => None,
        })
        .collect()
}

/// The layout of an observation space hbl did not write: RGB images (even sizes hbl stores)
/// become cameras, every other part a slice of the state vector.
fn new_layout(space: &Space, path: &Path) -> Result<Layout> {
    let is_camera = |s: &Space| {
        s.rgb_image()
            .is_some_and(|(h, w)| CameraSpec::rgb("c", w, h).validate().is_ok())
    };
    let mut parts = Vec::new();
    let mut from = 0;
    let entries: Vec<(Option<String>, &Space)> = match space {
        Space::Dict(subs) => subs.iter().map(|(k, s)| (Some(k.clone()), s)).collect(),
        s => vec![(None, s)],
    };
    for (key, s) in entries {
        if is_camera(s) {
            let name = key
                .as_deref()
                .map_or_else(|| "image".to_string(), field_name);
            parts.push((key, Part::Camera { name }));
        } else {
            if matches!(s, Space::Box { dtype, .. } if *dtype == super::space::NumType::U64) {
                return Err(ExportError::bad(
                    path,
                    "observation_space has a uint64 Box, which hbl's float32 state cannot hold",
                ));
            }
            let len = s.flat_len();
            parts.push((key, Part::State { from, len }));
            from += len;
        }
    }
    Ok(Layout {
        space: space.clone(),
        parts,
    })
}

/// The action dimensions of an action space: integer components one bin per value, a
/// bounded `Box` `bins` bins per dimension.
fn action_dims(space: &Space, bins: u32, path: &Path) -> Result<Vec<ActionDim>> {
    let int_dim = |name: String, start: i64, n: i64| -> Result<ActionDim> {
        let bins = u32::try_from(n).ok().filter(|&b| b > 0).ok_or_else(|| {
            ExportError::bad(path, format!("action_space has a component of {n} values"))
        })?;
        Ok(ActionDim {
            name,
            bins,
            low: start as f64,
            high: (start + n - 1) as f64,
        })
    };
    match space {
        Space::Discrete { n, start } => Ok(vec![int_dim("action".into(), *start, *n)?]),
        Space::MultiDiscrete { nvec, start, .. } => nvec
            .iter()
            .zip(start)
            .enumerate()
            .map(|(i, (&n, &s))| int_dim(format!("a{i}"), s, n))
            .collect(),
        Space::MultiBinary { n } => (0..*n).map(|i| int_dim(format!("a{i}"), 0, 2)).collect(),
        Space::Box { low, high, .. } => low
            .iter()
            .zip(high)
            .enumerate()
            .map(|(i, (&lo, &hi))| {
                if !(lo.is_finite() && hi.is_finite()) {
                    return Err(ExportError::bad(path, format!(
                        "action_space is a Box unbounded in dimension {i}, which hbl cannot bin (it needs finite low and high)"
                    )));
                }
                Ok(ActionDim { name: format!("a{i}"), bins, low: lo, high: hi })
            })
            .collect(),
        Space::Dict(subs) => {
            let mut dims = Vec::new();
            for (k, s) in subs {
                for mut d in action_dims(s, bins, path)? {
                    d.name = format!("{}_{}", field_name(k), d.name);
                    dims.push(d);
                }
            }
            Ok(dims)
        }
    }
}

/// The largest bins per dimension for which `dims` dimensions flatten into 32 bits.
fn bins_cap(dims: usize) -> u32 {
    let cap = (f64::from(u32::MAX)).powf(1.0 / dims.max(1) as f64).floor() as u32;
    (1..=cap.max(1))
        .rev()
        .find(|&b| {
            u64::from(b)
                .checked_pow(dims as u32)
                .is_some_and(|n| n <= u64::from(u32::MAX))
        })
        .unwrap_or(1)
}

/// The spec of a dataset hbl did not write.
fn new_config(
    source: &SourceMeta,
    episodes: &[(PathBuf, Value)],
    opts: &MinariImportOptions,
    notes: &mut Vec<FieldNote>,
) -> Result<(Layout, DatasetConfig)> {
    let path = &source.path;
    let layout = new_layout(&source.observation_space, path)?;
    let mut state_names = Vec::new();
    for (key, part) in &layout.parts {
        if let Part::State { len, .. } = part {
            let base = key.as_deref().map_or_else(|| "s".to_string(), field_name);
            state_names.extend((0..*len).map(|i| {
                if *len == 1 && key.is_some() {
                    base.clone()
                } else {
                    format!("{base}{i}")
                }
            }));
        }
    }
    if state_names.is_empty() {
        state_names.push("none".into());
        notes.push(FieldNote {
            field: "state".into(),
            placement: "the observations are images only: a state of one 0".into(),
        });
    }
    let box_action = matches!(&source.action_space, Space::Box { .. })
        || matches!(&source.action_space, Space::Dict(s) if s.iter().any(|(_, s)| matches!(s, Space::Box { .. })));
    let mut dims = action_dims(&source.action_space, opts.action_bins.max(1), path)?;
    let cap = bins_cap(dims.len());
    for d in dims.iter_mut().filter(|d| d.bins > cap) {
        d.bins = cap;
    }
    if box_action {
        notes.push(FieldNote {
            field: "actions (Box)".into(),
            placement: format!("stored exactly; action_index = the nearest of {} bins per dimension over the space's bounds", opts.action_bins.min(cap)),
        });
    }
    let longest = episodes
        .iter()
        .filter_map(|(_, m)| m.get("total_steps").and_then(Value::as_u64))
        .max()
        .unwrap_or(0);
    let env_spec: Option<Value> = source
        .raw
        .get("env_spec")
        .and_then(Value::as_str)
        .and_then(|s| serde_json::from_str(s).ok());
    let max_steps = env_spec
        .as_ref()
        .and_then(|v| v.get("max_episode_steps"))
        .and_then(Value::as_u64)
        .unwrap_or(longest)
        .max(longest);
    let fps = opts.fps.max(1);
    notes.push(FieldNote {
        field: "time".into(),
        placement: format!("Minari stores none: one step every 1/{fps} s"),
    });
    if let Space::Dict(_)
    | Space::Box {
        dtype: super::space::NumType::F64,
        ..
    } = &source.observation_space
    {
        notes.push(FieldNote {
            field: "observations".into(),
            placement: "concatenated into the float32 state vector (float64 values rounded)".into(),
        });
    }
    let env = EnvSpec {
        name: format!("minari:{}", source.dataset_id),
        version: 1,
        state_dim: state_names.len() as u32,
        state_names,
        action: ActionSpec { dims },
        control_period_ns: 1_000_000_000 / u64::from(fps),
        max_steps: u32::try_from(max_steps).unwrap_or(u32::MAX),
        // The store's step table needs a sim-state record; the row's step index is one.
        sim_state_fields: vec![FieldSpec::new(STEP_FIELD, DType::I32, 1)],
    };
    env.validate().map_err(|m| ExportError::bad(path, m))?;
    let config = DatasetConfig {
        env,
        cameras: layout_cameras(&layout),
        fps: (fps, 1),
        shard: Shard::default(),
        live_reward: RewardVersion::new("minari", "minari/rewards", json!({})),
    };
    Ok((layout, config))
}

/// Numeric infos (scalars and fixed-size lists) as sim-state fields, the rest kept.
fn info_mapping(
    infos: Option<&std::sync::Arc<dyn Array>>,
    mut config: DatasetConfig,
    notes: &mut Vec<FieldNote>,
) -> (Vec<(String, usize)>, Vec<String>, DatasetConfig) {
    let Some(s) = infos.and_then(|a| a.as_any().downcast_ref::<StructArray>()) else {
        return (Vec::new(), Vec::new(), config);
    };
    let mut mapped = Vec::new();
    let mut kept = Vec::new();
    for field in s.fields() {
        let (dtype, len) = match field.data_type() {
            DataType::FixedSizeList(item, n) => (item.data_type().clone(), *n as u32),
            t => (t.clone(), 1),
        };
        let hbl_type = match dtype {
            DataType::Boolean => Some(DType::Bool),
            DataType::Float32 => Some(DType::F32),
            DataType::Int8
            | DataType::Int16
            | DataType::Int32
            | DataType::UInt8
            | DataType::UInt16 => Some(DType::I32),
            DataType::Float64 | DataType::Int64 | DataType::UInt32 => Some(DType::F64),
            _ => None,
        };
        let mut name = format!("info_{}", field_name(field.name()));
        while config.env.sim_state_fields.iter().any(|f| f.name == name) {
            name.push('_');
        }
        match hbl_type {
            Some(t) if len > 0 => {
                notes.push(FieldNote {
                    field: format!("infos[{:?}]", field.name()),
                    placement: format!("sim_state.{name}"),
                });
                mapped.push((field.name().clone(), config.env.sim_state_fields.len()));
                config
                    .env
                    .sim_state_fields
                    .push(FieldSpec::new(&name, t, len));
            }
            _ => kept.push(field.name().clone()),
        }
    }
    if !kept.is_empty() {
        notes.push(FieldNote {
            field: format!("infos {}", kept.join(", ")),
            placement: format!(
                "no place in hbl: kept in {}/infos/<episode>.arrow",
                meta::SIDECAR_DIR
            ),
        });
    }
    (mapped, kept, config)
}

/// One source episode, decoded.
struct SrcEpisode {
    /// `T + 1` rows of the state vector.
    state: Vec<f32>,
    /// Per camera, `T + 1` frames.
    frames: Vec<Vec<u8>>,
    actions: Vec<f64>,
    rewards: Vec<f64>,
    terminated: bool,
    /// `T + 1` rows of the sim-state record.
    sim: Vec<f64>,
    action_index: Option<Vec<f64>>,
    transitions: usize,
}

impl ImportPlan<'_> {
    /// Writes every episode and the sidecar; returns the steps written.
    fn write(&self, writer: &DatasetWriter, out: &Path) -> Result<u64> {
        let spec = &self.config.env;
        let mut steps = 0u64;
        for (i, (dir, m)) in self.episodes.iter().enumerate() {
            let (path, batch) = storage::read_episode(dir, self.format)?;
            let ep = self
                .decode(&batch)
                .map_err(|e| ExportError::bad(&path, format!("episode {i}: {e}")))?;
            let id = m
                .get("hbl_episode_id")
                .and_then(Value::as_u64)
                .filter(|_| self.source.hbl.is_some())
                .unwrap_or(i as u64);
            let meta = EpisodeMeta {
                seed: m.get("seed").and_then(Value::as_u64).unwrap_or(i as u64),
                policy: m
                    .get("hbl_policy")
                    .and_then(Value::as_str)
                    .unwrap_or("minari")
                    .to_string(),
            };
            let (s, w) = (spec.state_dim as usize, spec.sim_state_len());
            let frames_at = |r: usize| -> Vec<Frame<'_>> {
                ep.frames
                    .iter()
                    .map(|f| {
                        let n = f.len() / (ep.transitions + 1);
                        Frame::Rgb(&f[r * n..(r + 1) * n])
                    })
                    .collect()
            };
            let mut ew = writer.begin_episode(meta, Some(id))?;
            ew.reset(&ep.state[..s], &ep.sim[..w], &frames_at(0))?;
            let a = spec.action.dim();
            for k in 0..ep.transitions {
                let action = &ep.actions[k * a..(k + 1) * a];
                let action_index = match &ep.action_index {
                    Some(ix) => ix[k] as u32,
                    None => {
                        let bins: Vec<u32> = spec
                            .action
                            .dims
                            .iter()
                            .zip(action)
                            .map(|(d, &v)| d.nearest_bin(v))
                            .collect();
                        spec.action.flatten(&bins).unwrap_or(0)
                    }
                };
                let last = k + 1 == ep.transitions;
                ew.step(StepInput {
                    action_index,
                    action,
                    reward: ep.rewards[k],
                    observation: &ep.state[(k + 1) * s..(k + 2) * s],
                    sim_state: &ep.sim[(k + 1) * w..(k + 2) * w],
                    frames: &frames_at(k + 1),
                    terminated: last && ep.terminated,
                    truncated: last && !ep.terminated,
                })?;
            }
            let success = m
                .get("hbl_success")
                .and_then(Value::as_bool)
                .unwrap_or(ep.terminated);
            ew.commit(success)?;
            self.keep_infos(&batch, i, out)?;
            steps += ep.transitions as u64;
        }
        if steps != self.source.total_steps {
            return Err(ExportError::bad(
                &self.source.path,
                format!(
                    "total_steps is {}, the episodes hold {steps}",
                    self.source.total_steps
                ),
            ));
        }
        if self.source.hbl.is_none() {
            self.write_sidecar(out)?;
        }
        Ok(steps)
    }

    /// Decodes one episode's batch.
    fn decode(&self, batch: &RecordBatch) -> Result<SrcEpisode, String> {
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .ok_or_else(|| format!("no {name} column"))
        };
        let rows = batch.num_rows();
        if rows < 2 {
            return Err(format!("{rows} rows: an episode needs at least one step"));
        }
        let t = rows - 1;
        let spec = &self.config.env;
        let (obs_col, act_col) = (col("observations")?, col("actions")?);
        let mut state = vec![0f32; rows * spec.state_dim as usize];
        let mut frames = Vec::new();
        let sdim = spec.state_dim as usize;
        for (i, (key, part)) in self.layout.parts.iter().enumerate() {
            let array = match key {
                None => obs_col.clone(),
                Some(k) => obs_col
                    .as_any()
                    .downcast_ref::<StructArray>()
                    .and_then(|s| s.column_by_name(k).cloned())
                    .ok_or_else(|| format!("observations have no key {k:?}"))?,
            };
            let space = self.layout.part_space(i);
            match part {
                Part::State { from, len } => {
                    let v = storage::decode(space, array.as_ref())
                        .map_err(|e| format!("observations: {e}"))?;
                    for r in 0..rows {
                        for j in 0..*len {
                            state[r * sdim + from + j] = v[r * len + j] as f32;
                        }
                    }
                }
                Part::Camera { .. } => {
                    let bytes = space.flat_len();
                    frames.push(
                        storage::decode_image(array.as_ref(), bytes)
                            .map_err(|e| format!("observations: {e}"))?,
                    );
                }
            }
        }
        let mut actions = storage::decode(&self.source.action_space, act_col.as_ref())
            .map_err(|e| format!("actions: {e}"))?;
        actions.truncate(t * spec.action.dim());
        let flat = |name: &str| -> Result<Vec<f64>, String> {
            storage::to_f64(col(name)?.as_ref()).ok_or_else(|| {
                format!(
                    "{name} of type {} hbl cannot read",
                    col(name)
                        .map(|c| c.data_type().to_string())
                        .unwrap_or_default()
                )
            })
        };
        let mut rewards = flat("rewards")?;
        rewards.truncate(t);
        let (term, trunc) = (flat("terminations")?, flat("truncations")?);
        if let Some(k) = (0..t - 1).find(|&k| term[k] != 0.0 || trunc[k] != 0.0) {
            return Err(format!("the episode ends at step {k} of {t}"));
        }
        let infos = batch
            .column_by_name("infos")
            .and_then(|a| a.as_any().downcast_ref::<StructArray>().cloned());
        let (sim, action_index) = self.sim_rows(infos.as_ref(), rows)?;
        Ok(SrcEpisode {
            state,
            frames,
            actions,
            rewards,
            terminated: term[t - 1] != 0.0,
            sim,
            action_index,
            transitions: t,
        })
    }

    /// The sim-state rows from the mapped infos, and hbl's own action indices when present.
    fn sim_rows(
        &self,
        infos: Option<&StructArray>,
        rows: usize,
    ) -> Result<(Vec<f64>, Option<Vec<f64>>), String> {
        let fields = &self.config.env.sim_state_fields;
        let w: usize = fields.iter().map(|f| f.len as usize).sum();
        let mut sim = vec![0.0; rows * w];
        let offsets: Vec<usize> = fields
            .iter()
            .scan(0, |o, f| {
                let at = *o;
                *o += f.len as usize;
                Some(at)
            })
            .collect();
        if self.source.hbl.is_none() {
            for r in 0..rows {
                sim[r * w] = r as f64;
            }
        }
        for (key, fi) in &self.info_fields {
            let col = infos
                .and_then(|s| s.column_by_name(key))
                .ok_or_else(|| format!("infos have no key {key:?}"))?;
            let len = fields[*fi].len as usize;
            let v = storage::decode_rows(col.as_ref(), len).ok_or_else(|| {
                format!("infos[{key:?}] of type {} hbl cannot read", col.data_type())
            })?;
            if v.len() != rows * len {
                return Err(format!(
                    "infos[{key:?}] has {} values for {rows} rows",
                    v.len()
                ));
            }
            for r in 0..rows {
                sim[r * w + offsets[*fi]..r * w + offsets[*fi] + len]
                    .copy_from_slice(&v[r * len..(r + 1) * len]);
            }
        }
        let action_index = match (
            self.source.hbl.is_some(),
            infos.and_then(|s| s.column_by_name("hbl_action_index")),
        ) {
            (true, Some(c)) => Some(
                storage::to_f64(c.as_ref()).ok_or("hbl_action_index is not an integer column")?,
            ),
            _ => None,
        };
        Ok((sim, action_index))
    }

    /// Writes the infos hbl has no place for of episode `i` beside the dataset.
    fn keep_infos(&self, batch: &RecordBatch, i: usize, out: &Path) -> Result<()> {
        if self.kept_infos.is_empty() {
            return Ok(());
        }
        let Some(s) = batch
            .column_by_name("infos")
            .and_then(|a| a.as_any().downcast_ref::<StructArray>())
        else {
            return Ok(());
        };
        let mut columns = Vec::new();
        for k in &self.kept_infos {
            if let Some(c) = s.column_by_name(k) {
                columns.push((k.as_str(), c));
            }
        }
        let arrays: Vec<_> = columns.iter().map(|(_, c)| (*c).clone()).collect();
        let kept = RecordBatch::try_new(storage::schema_of(&columns), arrays)
            .map_err(|e| ExportError::bad(out, e.to_string()))?;
        let dir = out.join(meta::SIDECAR_DIR).join("infos");
        let path = storage::write_batch(&dir, DataFormat::Arrow, &kept)?;
        let named = dir.join(format!("{i}.arrow"));
        std::fs::rename(&path, &named).map_err(|e| ExportError::io("naming kept infos", &named, e))
    }

    fn write_sidecar(&self, out: &Path) -> Result<()> {
        let fields = &self.config.env.sim_state_fields;
        let sidecar = SourceSidecar {
            dataset_id: self.source.dataset_id.clone(),
            metadata: self.source.raw.clone(),
            layout: self.layout.to_value(),
            info_fields: self
                .info_fields
                .iter()
                .map(|(k, i)| (k.clone(), fields[*i].name.clone()))
                .collect(),
            kept_infos: self.kept_infos.clone(),
        };
        let dir = out.join(meta::SIDECAR_DIR);
        std::fs::create_dir_all(&dir)
            .map_err(|e| ExportError::io("creating the Minari sidecar", &dir, e))?;
        let value =
            serde_json::to_value(&sidecar).map_err(|e| ExportError::bad(&dir, e.to_string()))?;
        meta::write_json(&dir.join(meta::SOURCE_FILE), &value)
    }
}
