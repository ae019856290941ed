//! Needle Master kinematics and game rules (spec §2.4, with the §9 fixes): constant-speed
//! steering, tissue damping and damage, deep tissue, gate pass/fail through caps, the thread
//! trail, and the sim-state `Record` of the current state.
//!
//! One step with a steering value `a ∈ [−1, 1]`:
//! 1. `dw = clamp(a·π/4, −π, π)`; the tissue (first surface containing the tip *before* the
//!    move) damps it: `dw ← dw/2`, then `±0.02` if `|dw| > 0.01`.
//! 2. Damage, when in tissue and `|a·π/4| > 0.02`: `(|a·π/4|/2 − 0.01)·100`.
//! 3. `w ← w + dw` (wrapped only beyond ±2π); the tip moves 50 px along the new heading,
//!    `(−cos w, +sin w)` with y up, clamped to the canvas. (The reference moves along the
//!    undamped heading; with tissue live, the damped heading is the one that acts.)
//! 4. The next gate only: the segment from the old tip to the new one touching a cap fails
//!    it (unless already passed); else a tip strictly inside the frame passes it.
//!
//! This file owns no rendering, no reward and no RNG.

use std::f64::consts::{FRAC_PI_4, PI, TAU};
use std::sync::Arc;

use super::geometry::Point;
use super::level::{Level, MAX_GATES};
use super::record::{GateEvent, GateStatus, Record};

/// Needle speed: canvas pixels per step.
pub const VELOCITY_PX_PER_STEP: f64 = 50.0;

/// Heading change of a full-scale steering action (a = ±1).
pub const MAX_TURN_RAD_PER_STEP: f64 = FRAC_PI_4;

/// Heading change per step in tissue when the damped turn exceeds `TISSUE_DEADBAND_RAD`.
pub const TISSUE_TURN_RAD: f64 = 0.02;
/// Damped turns up to this size are applied as they are.
pub const TISSUE_DEADBAND_RAD: f64 = 0.01;
/// Damage is done by commanded turns larger than this, in tissue.
pub const DAMAGE_THRESHOLD_RAD: f64 = 0.02;

/// The state of one Needle Master episode.
#[derive(Debug, Clone)]
pub struct NeedleSim {
    level: Arc<Level>,
    /// Bumped at every reset, so renderers can tell a new episode (and level) apart.
    episode_generation: u64,
    x_px: f64,
    y_up_px: f64,
    heading_rad: f64,
    heading_change_rad: f64,
    tip: Point,
    last_tip: Point,
    step: u32,
    next_gate: usize,
    gate_status: [GateStatus; MAX_GATES],
    gate_event: GateEvent,
    gates_passed: u32,
    damage: f64,
    new_damage: f64,
    surface_damage: Vec<f64>,
    tissue_index: Option<usize>,
    in_deep_tissue: bool,
    /// Tip positions (screen px) since the reset, the start included.
    thread: Vec<Point>,
}

impl NeedleSim {
    /// A simulator at the level's start state.
    pub fn new(level: Arc<Level>) -> Self {
        let mut sim = Self {
            level: level.clone(),
            episode_generation: 0,
            x_px: 0.0,
            y_up_px: 0.0,
            heading_rad: 0.0,
            heading_change_rad: 0.0,
            tip: Point::default(),
            last_tip: Point::default(),
            step: 0,
            next_gate: 0,
            gate_status: [GateStatus::Absent; MAX_GATES],
            gate_event: GateEvent::None,
            gates_passed: 0,
            damage: 0.0,
            new_damage: 0.0,
            surface_damage: Vec::new(),
            tissue_index: None,
            in_deep_tissue: false,
            thread: Vec::with_capacity(256),
        };
        sim.reset(level);
        sim
    }

    /// Back to the start state of `level`.
    pub fn reset(&mut self, level: Arc<Level>) {
        self.level = level;
        self.episode_generation += 1;
        let start = self.level.start;
        self.x_px = start.x_px;
        self.y_up_px = start.y_up_px;
        self.heading_rad = start.heading_rad;
        self.heading_change_rad = 0.0;
        self.tip = self.screen_tip();
        self.last_tip = self.tip;
        self.step = 0;
        self.next_gate = 0;
        let n = self.level.gates.len().min(MAX_GATES);
        for (i, s) in self.gate_status.iter_mut().enumerate() {
            *s = if i >= n {
                GateStatus::Absent
            } else if i == 0 {
                GateStatus::Next
            } else {
                GateStatus::Pending
            };
        }
        self.gate_event = GateEvent::None;
        self.gates_passed = 0;
        self.damage = 0.0;
        self.new_damage = 0.0;
        self.surface_damage.clear();
        self.surface_damage.resize(self.level.surfaces.len(), 0.0);
        self.tissue_index = None;
        self.in_deep_tissue = self.deep_tissue_at(self.tip);
        self.thread.clear();
        self.thread.push(self.tip);
    }

    fn screen_tip(&self) -> Point {
        Point::new(self.x_px, self.level.height() - self.y_up_px)
    }

    fn surface_at(&self, p: Point) -> Option<usize> {
        self.level
            .surfaces
            .iter()
            .position(|s| s.outline.contains(p))
    }

    fn deep_tissue_at(&self, p: Point) -> bool {
        self.level
            .surfaces
            .iter()
            .any(|s| s.deep && s.outline.contains(p))
    }

    /// Advances one step with steering value `steer` (the executed action, in [−1, 1]).
    pub fn advance(&mut self, steer: f64) {
        let commanded_rad = (steer * MAX_TURN_RAD_PER_STEP).clamp(-PI, PI);
        self.tissue_index = self.surface_at(self.tip);
        let mut dw = commanded_rad;
        self.new_damage = 0.0;
        if let Some(k) = self.tissue_index {
            dw *= 0.5;
            if dw.abs() > TISSUE_DEADBAND_RAD {
                dw = TISSUE_TURN_RAD.copysign(dw);
            }
            if commanded_rad.abs() > DAMAGE_THRESHOLD_RAD {
                self.new_damage = (commanded_rad.abs() / 2.0 - 0.01) * 100.0;
                self.surface_damage[k] = (self.surface_damage[k] + self.new_damage).min(100.0);
            }
        }
        self.damage += self.new_damage;

        let heading = self.heading_rad + dw;
        let width = self.level.width();
        let height = self.level.height();
        let old = (self.x_px, self.y_up_px);
        self.x_px = (self.x_px - VELOCITY_PX_PER_STEP * heading.cos()).clamp(0.0, width);
        self.y_up_px = (self.y_up_px + VELOCITY_PX_PER_STEP * heading.sin()).clamp(0.0, height);
        self.heading_rad = if heading.abs() > TAU {
            heading - TAU.copysign(heading)
        } else {
            heading
        };
        self.heading_change_rad = dw;
        self.last_tip = self.tip;
        self.tip = self.screen_tip();
        if (self.x_px, self.y_up_px) != old {
            self.thread.push(self.tip);
        }
        self.in_deep_tissue = self.deep_tissue_at(self.tip);
        self.update_gates();
        self.step += 1;
    }

    fn update_gates(&mut self) {
        let n = self.gate_count();
        if self.next_gate >= n {
            self.gate_event = GateEvent::Done;
            return;
        }
        let gate = &self.level.gates[self.next_gate];
        let status = self.gate_status[self.next_gate];
        self.gate_event = if status != GateStatus::Passed
            && (gate.top_cap.intersects_segment(self.last_tip, self.tip)
                || gate.bottom_cap.intersects_segment(self.last_tip, self.tip))
        {
            GateEvent::Failed
        } else if status == GateStatus::Next && gate.frame.contains(self.tip) {
            GateEvent::Passed
        } else {
            GateEvent::None
        };
        let resolved = match self.gate_event {
            GateEvent::Passed => GateStatus::Passed,
            GateEvent::Failed => GateStatus::Failed,
            GateEvent::None | GateEvent::Done => return,
        };
        if resolved == GateStatus::Passed {
            self.gates_passed += 1;
        }
        self.gate_status[self.next_gate] = resolved;
        self.next_gate += 1;
        if self.next_gate < n {
            self.gate_status[self.next_gate] = GateStatus::Next;
        }
    }

    pub fn level(&self) -> &Arc<Level> {
        &self.level
    }

    pub fn episode_generation(&self) -> u64 {
        self.episode_generation
    }

    pub fn gate_count(&self) -> usize {
        self.level.gates.len().min(MAX_GATES)
    }

    pub fn step_index(&self) -> u32 {
        self.step
    }

    pub fn gate_status(&self) -> &[GateStatus] {
        &self.gate_status[..self.gate_count()]
    }

    pub fn next_gate(&self) -> usize {
        self.next_gate
    }

    /// Damage per surface, capped at 100 (drives the tissue colour).
    pub fn surface_damage(&self) -> &[f64] {
        &self.surface_damage
    }

    /// Tip positions (screen px) since the reset.
    pub fn thread(&self) -> &[Point] {
        &self.thread
    }

    /// Needle pose: (x px, y px from the bottom, heading rad).
    pub fn pose(&self) -> (f64, f64, f64) {
        (self.x_px, self.y_up_px, self.heading_rad)
    }

    /// Distance from the tip to the next gate's centre, 0 when none is left.
    fn next_gate_dist_px(&self) -> f64 {
        match self
            .level
            .gates
            .get(self.next_gate)
            .filter(|_| self.next_gate < self.gate_count())
        {
            Some(g) => {
                let dx = self.x_px - g.centre_x_px;
                let dy = self.y_up_px - g.centre_y_up_px;
                (dx * dx + dy * dy).sqrt()
            }
            None => 0.0,
        }
    }

    /// The record of the current state.
    pub fn record(&self) -> Record {
        Record {
            step: self.step as i32,
            tip_x_px: self.x_px,
            tip_y_up_px: self.y_up_px,
            heading_rad: self.heading_rad,
            heading_change_rad: self.heading_change_rad,
            gate_count: self.gate_count() as i32,
            next_gate: self.next_gate as i32,
            gate_event: self.gate_event,
            gate_status: self.gate_status,
            gates_passed: self.gates_passed as i32,
            next_gate_dist_px: self.next_gate_dist_px(),
            in_tissue: self.tissue_index.is_some(),
            tissue_index: self.tissue_index.map_or(-1, |k| k as i32),
            in_deep_tissue: self.in_deep_tissue,
            damage: self.damage,
            new_damage: self.new_damage,
        }
    }

    /// The state observation: `[x/W, y/H, w/2π, gate_x/W, gate_y/H, gate_w/2π]`, y from the
    /// bottom, gate fields 0 when no gate is left.
    pub fn write_state(&self, out: &mut Vec<f32>) {
        let width = self.level.width();
        let height = self.level.height();
        let (gx, gy, gw) = match self
            .level
            .gates
            .get(self.next_gate)
            .filter(|_| self.next_gate < self.gate_count())
        {
            Some(g) => (
                g.centre_x_px / width,
                g.centre_y_up_px / height,
                g.angle_rad / TAU,
            ),
            None => (0.0, 0.0, 0.0),
        };
        out.clear();
        out.extend_from_slice(&[
            (self.x_px / width) as f32,
            (self.y_up_px / height) as f32,
            (self.heading_rad / TAU) as f32,
            gx as f32,
            gy as f32,
            gw as f32,
        ]);
    }
}
