//! Scripted experts for the surgery tasks, reading only the state observation (camera frame,
//! cm) and the fixed endoscope pose.
//!
//! Reach: step each world axis towards a point 1 mm above the target (so the tip ends within
//! the 2 mm radius without pressing the tissue). Suture: phase 1 — line the tip up over the
//! ingress target, then descend until the tip pierces; phase 2 — roll the needle about its arc
//! axis (no translation), so every inserted point follows the channel and the tip comes out
//! at the egress. A demonstrator and a test fixture, not a learner.

use rapier3d::glamx::DVec3;

use crate::env::{Observation, Policy};
use crate::spec::ActionSpec;

use super::geometry::{Camera, Eye};
use super::record::PHASE_OUTSIDE;
use super::{STATE_DIM, Task};

/// Tuning of the experts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurgeryExpertConfig {
    /// Translation per unit action the environment uses, mm.
    pub step_mm: f64,
    /// Reach: height above the target the tip aims at, mm.
    pub hover_mm: f64,
}

impl Default for SurgeryExpertConfig {
    fn default() -> Self {
        Self {
            step_mm: 1.0,
            hover_mm: 1.0,
        }
    }
}

/// The expert of one task.
pub struct SurgeryExpert {
    task: Task,
    action: ActionSpec,
    config: SurgeryExpertConfig,
    camera: Camera,
}

impl SurgeryExpert {
    pub fn new(task: Task, action: &ActionSpec, config: SurgeryExpertConfig) -> SurgeryExpert {
        SurgeryExpert {
            task,
            action: action.clone(),
            config,
            camera: Camera::endoscope(Eye::Centre, 224, 224),
        }
    }

    fn world(&self, s: &[f32], at: usize) -> DVec3 {
        let c = DVec3::new(f64::from(s[at]), f64::from(s[at + 1]), f64::from(s[at + 2])) * 10.0;
        self.camera.eye + self.camera.dir_to_world(c)
    }

    fn axis_step(&self, error_mm: f64) -> f64 {
        if error_mm > 0.5 * self.config.step_mm {
            1.0
        } else if error_mm < -0.5 * self.config.step_mm {
            -1.0
        } else {
            0.0
        }
    }

    /// The action values (−1, 0, +1 per dimension) for a state vector.
    pub fn values(&self, s: &[f32]) -> [f64; 4] {
        if s.len() < STATE_DIM {
            return [0.0; 4];
        }
        let tip = self.world(s, 5);
        let target_in = self.world(s, 14);
        match self.task {
            Task::Reach => {
                let e = target_in + DVec3::new(0.0, 0.0, self.config.hover_mm) - tip;
                [
                    self.axis_step(e.x),
                    self.axis_step(e.y),
                    self.axis_step(e.z),
                    0.0,
                ]
            }
            Task::Suture => {
                let phase = s[20].round() as i32;
                if phase == PHASE_OUTSIDE {
                    let e = target_in - tip;
                    let (ax, ay) = (self.axis_step(e.x), self.axis_step(e.y));
                    let az = if ax == 0.0 && ay == 0.0 {
                        -1.0
                    } else if tip.z < 2.0 {
                        1.0
                    } else {
                        0.0
                    };
                    [ax, ay, az, 0.0]
                } else {
                    [0.0, 0.0, 0.0, 1.0]
                }
            }
        }
    }
}

impl Policy for SurgeryExpert {
    fn name(&self) -> String {
        "expert".into()
    }

    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, observation: &Observation) -> u32 {
        let values = self.values(&observation.state);
        let bins: Vec<u32> = self
            .action
            .dims
            .iter()
            .zip(values)
            .map(|(d, x)| d.nearest_bin(x))
            .collect();
        self.action.flatten(&bins).unwrap_or(0)
    }
}
