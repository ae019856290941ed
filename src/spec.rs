//! The shared vocabulary of environments and the store: what an environment's spaces look
//! like, which typed simulator-state fields a step record holds, and which cameras it renders.
//!
//! These are plain serialisable data types with no behaviour beyond validation. `env`, `sim`
//! and `store` all speak them; this module uses nothing else of hbl, so the store never has to
//! know a simulator and a simulator never has to know the store.

use serde::{Deserialize, Serialize};

/// Everything the store and the learner need to know about an environment's interface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Registry name, e.g. `needle:two-gates`.
    pub name: String,
    /// Version of the environment's dynamics and record layout; bumped when either changes.
    pub version: u32,
    /// Length of the state observation vector (the `state` mode observation).
    pub state_dim: u32,
    /// Optional names of the state observation entries, in order.
    #[serde(default)]
    pub state_names: Vec<String>,
    /// The discrete action space: one or more dimensions, flattened in mixed radix with the
    /// first dimension most significant.
    pub action: ActionSpec,
    /// Simulated time between two steps, in nanoseconds (integer time, never float seconds).
    pub control_period_ns: u64,
    /// Time limit in steps; reaching it truncates (never terminates) an episode.
    pub max_steps: u32,
    /// The typed simulator-state record saved each step, enough to recompute any reward.
    pub sim_state_fields: Vec<FieldSpec>,
}

/// The longest simulated step a spec may declare, ns (one hour): a step's timestamp is
/// `row · control_period_ns` in i64 nanoseconds, and a frame rate below one frame an hour is
/// no robot's.
pub const MAX_CONTROL_PERIOD_NS: u64 = 3_600_000_000_000;

impl EnvSpec {
    /// Number of `f64` slots a flat simulator-state record of this spec occupies.
    pub fn sim_state_len(&self) -> usize {
        self.sim_state_fields.iter().map(|f| f.len as usize).sum()
    }

    /// Checks internal consistency; returns a message naming the offending field.
    pub fn validate(&self) -> Result<(), String> {
        if self.name.is_empty() {
            return Err("environment name is empty".into());
        }
        if self.state_dim == 0 {
            return Err(format!("environment {}: state_dim is 0", self.name));
        }
        if self.control_period_ns == 0 {
            return Err(format!(
                "environment {}: control_period_ns is 0 (a step must take time)",
                self.name
            ));
        }
        if self.control_period_ns > MAX_CONTROL_PERIOD_NS {
            return Err(format!(
                "environment {}: control_period_ns {} is over an hour ({MAX_CONTROL_PERIOD_NS})",
                self.name, self.control_period_ns
            ));
        }
        if !self.state_names.is_empty() && self.state_names.len() != self.state_dim as usize {
            return Err(format!(
                "environment {}: {} state names for state_dim {}",
                self.name,
                self.state_names.len(),
                self.state_dim
            ));
        }
        self.action
            .validate()
            .map_err(|e| format!("environment {}: {e}", self.name))?;
        let mut seen = std::collections::BTreeSet::new();
        for f in &self.sim_state_fields {
            if f.len == 0 {
                return Err(format!(
                    "environment {}: sim-state field {} has length 0",
                    self.name, f.name
                ));
            }
            if !is_identifier(&f.name) {
                return Err(format!(
                    "environment {}: sim-state field name {:?} is not [a-z0-9_]+",
                    self.name, f.name
                ));
            }
            if !seen.insert(f.name.as_str()) {
                return Err(format!(
                    "environment {}: sim-state field {} appears twice",
                    self.name, f.name
                ));
            }
        }
        Ok(())
    }
}

fn is_identifier(s: &str) -> bool {
    !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_')
}

/// A discrete action space over continuous representatives in `[low, high]` per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionSpec {
    pub dims: Vec<ActionDim>,
}

/// One action dimension: `bins` evenly spaced values from `low` to `high` inclusive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionDim {
    pub name: String,
    pub bins: u32,
    pub low: f64,
    pub high: f64,
}

impl ActionDim {
    /// The continuous representative of bin `k` (the value actually executed).
    pub fn value(&self, k: u32) -> f64 {
        if self.bins <= 1 {
            return 0.5 * (self.low + self.high);
        }
        self.low + (self.high - self.low) * f64::from(k) / f64::from(self.bins - 1)
    }

    /// The nearest bin to a continuous value (ties go to the lower bin); clamps to the range.
    pub fn nearest_bin(&self, value: f64) -> u32 {
        if self.bins <= 1 || !value.is_finite() {
            return 0;
        }
        let t = ((value - self.low) / (self.high - self.low)).clamp(0.0, 1.0);
        let k = (t * f64::from(self.bins - 1)).round();
        (k as u32).min(self.bins - 1)
    }
}

impl ActionSpec {
    /// Total number of discrete actions (product of the bins of every dimension).
    pub fn n_actions(&self) -> u32 {
        self.dims.iter().map(|d| d.bins).product()
    }

    /// Number of action dimensions (length of the executed action vector).
    pub fn dim(&self) -> usize {
        self.dims.len()
    }

    /// Splits a flat action index into per-dimension bins (first dimension most significant).
    pub fn unflatten(&self, index: u32) -> Option<Vec<u32>> {
        if index >= self.n_actions() {
            return None;
        }
        let mut bins = vec![0; self.dims.len()];
        let mut rest = index;
        for (slot, d) in bins.iter_mut().zip(&self.dims).rev() {
            *slot = rest % d.bins;
            rest /= d.bins;
        }
        Some(bins)
    }

    /// Joins per-dimension bins into a flat action index.
    pub fn flatten(&self, bins: &[u32]) -> Option<u32> {
        if bins.len() != self.dims.len() {
            return None;
        }
        let mut index = 0u32;
        for (&k, d) in bins.iter().zip(&self.dims) {
            if k >= d.bins {
                return None;
            }
            index = index * d.bins + k;
        }
        Some(index)
    }

    /// The executed action vector of a flat index, or `None` when out of range.
    pub fn values(&self, index: u32) -> Option<Vec<f64>> {
        let bins = self.unflatten(index)?;
        Some(
            bins.iter()
                .zip(&self.dims)
                .map(|(&k, d)| d.value(k))
                .collect(),
        )
    }

    fn validate(&self) -> Result<(), String> {
        if self.dims.is_empty() {
            return Err("action space has no dimension".into());
        }
        for d in &self.dims {
            if d.bins == 0 {
                return Err(format!("action dimension {} has 0 bins", d.name));
            }
            if !(d.low.is_finite() && d.high.is_finite() && d.low <= d.high) {
                return Err(format!(
                    "action dimension {} has range [{}, {}]",
                    d.name, d.low, d.high
                ));
            }
        }
        if self
            .dims
            .iter()
            .try_fold(1u64, |acc, d| acc.checked_mul(u64::from(d.bins)))
            .is_none_or(|n| n > u64::from(u32::MAX))
        {
            return Err("action space has too many actions".into());
        }
        Ok(())
    }
}

/// One typed column of the simulator-state record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldSpec {
    /// Column name, `[a-z0-9_]+`, with its unit in the name where it has one (`tip_x_px`).
    pub name: String,
    pub dtype: DType,
    /// Number of values; 1 is a scalar column, more is a fixed-size list.
    pub len: u32,
}

impl FieldSpec {
    pub fn new(name: &str, dtype: DType, len: u32) -> Self {
        Self {
            name: name.to_string(),
            dtype,
            len,
        }
    }
}

/// Storage type of a simulator-state field. Records travel as flat `f64` slices; every value
/// of these types round-trips through `f64` exactly, and the store checks that it does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F64,
    F32,
    I32,
    Bool,
}

impl DType {
    /// Whether `v` is exactly representable in this type.
    pub fn holds(self, v: f64) -> bool {
        match self {
            DType::F64 => true,
            DType::F32 => v.is_nan() || f64::from(v as f32) == v,
            DType::I32 => v.fract() == 0.0 && v >= f64::from(i32::MIN) && v <= f64::from(i32::MAX),
            DType::Bool => v == 0.0 || v == 1.0,
        }
    }
}

/// What a camera stream holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraKind {
    /// 8-bit RGB, 3 channels.
    Rgb,
    /// Metric depth, one `f32` per pixel in millimetres.
    Depth,
}

/// A camera rendered each step (stereo is two cameras, `left` and `right`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraSpec {
    /// Stream name, `[a-z0-9_]+` (e.g. `rgb`, `left`, `right`, `depth`).
    pub name: String,
    pub kind: CameraKind,
    pub width_px: u32,
    pub height_px: u32,
    /// Depth cameras: the range an image observation clips depth to before scaling it to
    /// `0..=255` (`env::depth_to_u8`), chosen by the simulator for its scene and stored with
    /// the dataset so that playback quantises exactly as the live environment. `None` for RGB
    /// cameras (and for depth cameras of datasets recorded before it was stored).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_range_mm: Option<DepthRange>,
}

/// A depth interval in whole millimetres, `near_mm < far_mm`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct DepthRange {
    pub near_mm: u32,
    pub far_mm: u32,
}

impl CameraSpec {
    /// Whether both describe the same frames (name, kind, size), whatever depth range either
    /// carries: datasets recorded before the range was stored hold depth cameras without one.
    pub fn same_frames(&self, other: &CameraSpec) -> bool {
        self.name == other.name
            && self.kind == other.kind
            && self.width_px == other.width_px
            && self.height_px == other.height_px
    }

    pub fn rgb(name: &str, width_px: u32, height_px: u32) -> Self {
        Self {
            name: name.into(),
            kind: CameraKind::Rgb,
            width_px,
            height_px,
            depth_range_mm: None,
        }
    }

    /// A depth camera whose image-observation range is `range`.
    pub fn depth(name: &str, width_px: u32, height_px: u32, range: DepthRange) -> Self {
        Self {
            name: name.into(),
            kind: CameraKind::Depth,
            width_px,
            height_px,
            depth_range_mm: Some(range),
        }
    }

    /// Bytes of one raw frame in memory (RGB: 3 per pixel; depth: 4 per pixel).
    pub fn frame_bytes(&self) -> usize {
        let px = self.width_px as usize * self.height_px as usize;
        match self.kind {
            CameraKind::Rgb => px * 3,
            CameraKind::Depth => px * 4,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if !is_identifier(&self.name) {
            return Err(format!("camera name {:?} is not [a-z0-9_]+", self.name));
        }
        if self.width_px < 16
            || self.height_px < 16
            || self.width_px > 8192
            || self.height_px > 8192
        {
            return Err(format!(
                "camera {}: size {}x{} is outside 16..8192",
                self.name, self.width_px, self.height_px
            ));
        }
        if self.width_px % 2 != 0 || self.height_px % 2 != 0 {
            return Err(format!(
                "camera {}: size {}x{} must be even (4:2:0 video)",
                self.name, self.width_px, self.height_px
            ));
        }
        match (self.kind, self.depth_range_mm) {
            (CameraKind::Rgb, Some(_)) => {
                return Err(format!(
                    "camera {}: an RGB camera has no depth range",
                    self.name
                ));
            }
            (CameraKind::Depth, Some(r)) if r.near_mm >= r.far_mm => {
                return Err(format!(
                    "camera {}: depth range {}..{} mm is empty",
                    self.name, r.near_mm, r.far_mm
                ));
            }
            _ => {}
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn space() -> ActionSpec {
        ActionSpec {
            dims: ["x", "y", "z"]
                .iter()
                .map(|n| ActionDim {
                    name: n.to_string(),
                    bins: 3,
                    low: -1.0,
                    high: 1.0,
                })
                .collect(),
        }
    }

    #[test]
    fn flatten_is_mixed_radix_first_dimension_most_significant() {
        let s = space();
        assert_eq!(s.n_actions(), 27);
        assert_eq!(s.flatten(&[1, 0, 2]), Some(11));
        assert_eq!(s.unflatten(11), Some(vec![1, 0, 2]));
        for i in 0..27 {
            assert_eq!(s.flatten(&s.unflatten(i).unwrap()), Some(i));
        }
        assert_eq!(s.unflatten(27), None);
        assert_eq!(s.values(0), Some(vec![-1.0, -1.0, -1.0]));
    }

    #[test]
    fn nearest_bin_rounds_and_clamps() {
        let d = ActionDim {
            name: "steer".into(),
            bins: 51,
            low: -1.0,
            high: 1.0,
        };
        assert_eq!(d.nearest_bin(0.0), 25);
        assert_eq!(d.nearest_bin(0.039), 26);
        assert_eq!(d.nearest_bin(0.019), 25);
        assert_eq!(d.nearest_bin(7.0), 50);
        assert_eq!(d.nearest_bin(-7.0), 0);
        for k in 0..51 {
            assert_eq!(d.nearest_bin(d.value(k)), k);
        }
    }

    #[test]
    fn a_zero_or_absurd_control_period_is_refused() {
        let mut spec = EnvSpec {
            name: "test:spec".into(),
            version: 1,
            state_dim: 2,
            state_names: vec![],
            action: space(),
            control_period_ns: 1,
            max_steps: 10,
            sim_state_fields: vec![FieldSpec::new("x", DType::F64, 1)],
        };
        assert_eq!(spec.validate(), Ok(()));
        spec.control_period_ns = 0;
        assert_eq!(
            spec.validate(),
            Err("environment test:spec: control_period_ns is 0 (a step must take time)".into())
        );
        spec.control_period_ns = MAX_CONTROL_PERIOD_NS;
        assert_eq!(spec.validate(), Ok(()));
        spec.control_period_ns = u64::MAX;
        assert_eq!(
            spec.validate(),
            Err(format!(
                "environment test:spec: control_period_ns {} is over an hour (3600000000000)",
                u64::MAX
            ))
        );
    }

    #[test]
    fn dtype_holds_checks_exactness() {
        assert!(DType::I32.holds(3.0));
        assert!(!DType::I32.holds(3.5));
        assert!(DType::Bool.holds(1.0));
        assert!(!DType::Bool.holds(2.0));
        assert!(DType::F32.holds(0.5));
        assert!(!DType::F32.holds(0.1));
    }
}
