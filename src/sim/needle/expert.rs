//! A scripted Needle Master expert: a heading controller that follows the line through the
//! next gate's centre along the gate's normal, turning toward it with a lookahead, and
//! steering as little and as gently as possible in tissue (where any turn is worth ±0.02 rad
//! but larger commands do more damage).
//!
//! It reads only the state observation and, for the tissue test, the level's surfaces and
//! canvas, which it is built with. It is a demonstrator and a test fixture, not a learner.

use std::f64::consts::{FRAC_PI_4, PI, TAU};
use std::sync::Arc;

use crate::env::{Observation, Policy};
use crate::spec::ActionSpec;

use super::geometry::Point;
use super::level::Level;

/// Tuning of the expert.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertConfig {
    /// Distance over which a cross-track error is corrected, canvas px.
    pub lookahead_px: f64,
    /// Largest approach angle to the gate line, rad.
    pub max_approach_rad: f64,
    /// Heading errors below this are left alone in tissue, rad.
    pub tissue_deadband_rad: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            lookahead_px: 60.0,
            max_approach_rad: 80f64.to_radians(),
            tissue_deadband_rad: 0.015,
        }
    }
}

/// The expert policy.
pub struct NeedleExpert {
    level: Arc<Level>,
    action: ActionSpec,
    config: ExpertConfig,
}

fn wrap_angle(a: f64) -> f64 {
    let mut a = a % TAU;
    if a > PI {
        a -= TAU;
    } else if a <= -PI {
        a += TAU;
    }
    a
}

impl NeedleExpert {
    /// An expert for levels with this canvas and tissue (gates come from observations).
    pub fn new(level: Arc<Level>, action: &ActionSpec, config: ExpertConfig) -> Self {
        Self {
            level,
            action: action.clone(),
            config,
        }
    }

    fn neutral(&self) -> u32 {
        self.action.dims.first().map_or(0, |d| d.nearest_bin(0.0))
    }

    /// The steering value in [−1, 1] for a pose (y up) and a gate (centre y up, angle).
    pub fn steer(&self, needle: (f64, f64, f64), gate: (f64, f64, f64)) -> f64 {
        let (x, y, w) = needle;
        let (gx, gy, gw) = gate;
        let (mut nx, mut ny) = (gw.cos(), gw.sin());
        if (gx - x) * nx + (gy - y) * ny < 0.0 {
            nx = -nx;
            ny = -ny;
        }
        // Signed distance of the tip from the gate line, positive on its left.
        let cross_track_px = nx * (y - gy) - ny * (x - gx);
        let correction = (cross_track_px / self.config.lookahead_px)
            .atan()
            .clamp(-self.config.max_approach_rad, self.config.max_approach_rad);
        let desired = ny.atan2(nx) - correction;
        // The tip moves along angle π − w (y up); raising w turns it clockwise.
        let error = wrap_angle(desired - (PI - w));
        let dw = -error;
        let tip = Point::new(x, self.level.height() - y);
        let in_tissue = self.level.surfaces.iter().any(|s| s.outline.contains(tip));
        if in_tissue {
            if error.abs() < self.config.tissue_deadband_rad {
                0.0
            } else {
                // The smallest non-zero command: the same ±0.02 rad turn, the least damage.
                self.action
                    .dims
                    .first()
                    .map_or(0.0, |d| (d.high - d.low) / f64::from(d.bins.max(2) - 1))
                    .copysign(dw)
            }
        } else {
            (dw / FRAC_PI_4).clamp(-1.0, 1.0)
        }
    }
}

impl Policy for NeedleExpert {
    fn name(&self) -> String {
        "expert".into()
    }

    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, observation: &Observation) -> u32 {
        let s = &observation.state;
        if s.len() < 6 || s[3..6].iter().all(|&v| v == 0.0) {
            return self.neutral();
        }
        let width = self.level.width();
        let height = self.level.height();
        let v = |i: usize| f64::from(s[i]);
        let needle = (v(0) * width, v(1) * height, v(2) * TAU);
        let gate = (v(3) * width, v(4) * height, v(5) * TAU);
        let steer = self.steer(needle, gate);
        match self.action.dims.first() {
            Some(d) => d.nearest_bin(steer),
            None => 0,
        }
    }
}
