//! Surgery reward functions (`v1`, the paper's equations with its constants) for the reach
//! and suture tasks, with overridable parameters, and the episode-end rule, as pure functions
//! of decoded sim-state records, with their registry by task and version.
//!
//! Reach (paper eq. 1): `R = α·Δd(N, T) − β·N_out − γ·(N_dropped + N_dmg) − η`.
//! Suture (paper eq. 2): `R = φ·P_next − ψ·P_back + P1·R_P1 + P2·R_P2 − β·(N_out + N_dmg)
//! − γ·N_dropped − η` with `R_P1 = α·Δd(tip, T_in)` and `R_P2 = α·(b·Δd(tip, T_out) + (1 −
//! b)·Δd(end, T_in))`, `b = 0.8`. The paper's printed equation pairs tip with `T_in` in
//! `R_P2`, but its text and the reference code weight tip→egress by 0.8 and needle-end→
//! ingress by 0.2; the text is followed here. The paper gives no distance unit: distances are
//! divided by `distance_unit_mm` (default 10 mm), so one 1 mm step straight at the target is
//! worth +1. `Δd = d(previous) − d(now)`, both with the phase of the new record. `N_dmg`:
//! reach — penetration; suture — new tearing damage, a bad pierce, jaws in tissue, or an exit
//! away from the egress. The live environment calls exactly these functions on the records it
//! hands to the store, so `hbl reshape` reproduces live rewards bit for bit.

use crate::env::EnvError;
use crate::sim::params::{self, FlatRecord, RewardEntry, RewardParams};

use super::Task;
use super::record::{PHASE_EXITED, PHASE_INSERTED, PHASE_OUTSIDE, Record};

/// A reward over (previous record, record, executed action).
pub type RewardFn = fn(&Record, &Record, &[f64]) -> f64;

/// The reward versions of reach, oldest first.
pub const REACH_REWARDS: &[RewardEntry<Record>] = &[RewardEntry {
    version: "v1",
    description: "paper eq. 1: progress to the target, view, drop, penetration and time penalties",
    live: reach_v1,
    resolve: params::bind::<ReachV1Params>,
}];

/// The reward versions of suture, oldest first.
pub const SUTURE_REWARDS: &[RewardEntry<Record>] = &[RewardEntry {
    version: "v1",
    description: "paper eq. 2: phase bonuses, per-phase progress, view, damage, drop, time",
    live: suture_v1,
    resolve: params::bind::<SutureV1Params>,
}];

/// The one table of a task's reward versions that the live environment, `hbl reshape` and
/// the recorder read.
pub fn rewards(task: Task) -> &'static [RewardEntry<Record>] {
    match task {
        Task::Reach => REACH_REWARDS,
        Task::Suture => SUTURE_REWARDS,
    }
}

/// The table entry of a task's version, or an error listing the known versions.
pub fn entry(task: Task, version: &str) -> Result<&'static RewardEntry<Record>, EnvError> {
    params::find(rewards(task), "surgery", version)
}

impl FlatRecord for Record {
    fn decode(values: &[f64]) -> Result<Record, EnvError> {
        Record::from_values(values)
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn check_finite(version: &str, all: &[(&str, f64)]) -> Result<(), EnvError> {
    for &(name, v) in all {
        if !v.is_finite() {
            return Err(EnvError::InvalidOption(format!(
                "reward {version} parameter {name} = {v} is not finite"
            )));
        }
    }
    Ok(())
}

/// Constants of reach `v1` (defaults: the paper's α = 10, β = 10, γ = 5, η = 0.001).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReachV1Params {
    /// Scale of the distance progress.
    pub alpha: f64,
    /// Penalty when the needle tip is out of view.
    pub beta: f64,
    /// Penalty when the needle is dropped and when it penetrates the tissue (each).
    pub gamma: f64,
    /// Time penalty per step.
    pub eta: f64,
    /// Distances are divided by this, mm.
    pub distance_unit_mm: f64,
    /// Added when the tip reaches the target (not in the paper: 0).
    pub success_bonus: f64,
}

impl ReachV1Params {
    pub const PAPER: ReachV1Params = ReachV1Params {
        alpha: 10.0,
        beta: 10.0,
        gamma: 5.0,
        eta: 0.001,
        distance_unit_mm: 10.0,
        success_bonus: 0.0,
    };
}

impl RewardParams for ReachV1Params {
    type Record = Record;
    const DEFAULTS: Self = ReachV1Params::PAPER;

    fn reward(&self, prev: &Record, record: &Record, action: &[f64]) -> f64 {
        reach_v1_with(self, prev, record, action)
    }

    /// Rejects non-finite constants and a non-positive distance unit.
    fn validate(&self) -> Result<(), EnvError> {
        check_finite(
            "v1",
            &[
                ("alpha", self.alpha),
                ("beta", self.beta),
                ("gamma", self.gamma),
                ("eta", self.eta),
                ("distance_unit_mm", self.distance_unit_mm),
                ("success_bonus", self.success_bonus),
            ],
        )?;
        if self.distance_unit_mm <= 0.0 {
            return Err(EnvError::InvalidOption(
                "reward v1 parameter distance_unit_mm must be positive".into(),
            ));
        }
        Ok(())
    }
}

impl Default for ReachV1Params {
    fn default() -> Self {
        Self::PAPER
    }
}

/// Constants of suture `v1` (defaults: the paper's φ = ψ = 10, blend 0.8, α = 10, β = 10,
/// γ = 5, η = 0.001).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SutureV1Params {
    /// Scale of the distance progress in phases 1 and 2.
    pub alpha: f64,
    /// Phase-2 weight of tip→egress progress (needle end→ingress gets `1 − blend`).
    pub blend: f64,
    /// Bonus for advancing a phase.
    pub phi: f64,
    /// Penalty for regressing a phase (the episode then ends).
    pub psi: f64,
    /// Penalty when out of view and when damaging the tissue (each).
    pub beta: f64,
    /// Penalty when the needle is dropped.
    pub gamma: f64,
    /// Time penalty per step.
    pub eta: f64,
    /// Distances are divided by this, mm.
    pub distance_unit_mm: f64,
}

impl SutureV1Params {
    pub const PAPER: SutureV1Params = SutureV1Params {
        alpha: 10.0,
        blend: 0.8,
        phi: 10.0,
        psi: 10.0,
        beta: 10.0,
        gamma: 5.0,
        eta: 0.001,
        distance_unit_mm: 10.0,
    };
}

impl RewardParams for SutureV1Params {
    type Record = Record;
    const DEFAULTS: Self = SutureV1Params::PAPER;

    fn reward(&self, prev: &Record, record: &Record, action: &[f64]) -> f64 {
        suture_v1_with(self, prev, record, action)
    }

    /// Rejects non-finite constants, a non-positive distance unit and a blend outside [0, 1].
    fn validate(&self) -> Result<(), EnvError> {
        check_finite(
            "v1",
            &[
                ("alpha", self.alpha),
                ("blend", self.blend),
                ("phi", self.phi),
                ("psi", self.psi),
                ("beta", self.beta),
                ("gamma", self.gamma),
                ("eta", self.eta),
                ("distance_unit_mm", self.distance_unit_mm),
            ],
        )?;
        if self.distance_unit_mm <= 0.0 {
            return Err(EnvError::InvalidOption(
                "reward v1 parameter distance_unit_mm must be positive".into(),
            ));
        }
        if !(0.0..=1.0).contains(&self.blend) {
            return Err(EnvError::InvalidOption(format!(
                "reward v1 parameter blend {} is outside [0, 1]",
                self.blend
            )));
        }
        Ok(())
    }
}

impl Default for SutureV1Params {
    fn default() -> Self {
        Self::PAPER
    }
}

/// Reach `v1` with the paper's constants.
pub fn reach_v1(prev: &Record, record: &Record, action: &[f64]) -> f64 {
    reach_v1_with(&ReachV1Params::PAPER, prev, record, action)
}

/// Reach `v1` with other constants.
pub fn reach_v1_with(p: &ReachV1Params, prev: &Record, record: &Record, _action: &[f64]) -> f64 {
    let t = record.target_in_world_mm;
    let delta = (dist(prev.tip_world_mm, t) - dist(record.tip_world_mm, t)) / p.distance_unit_mm;
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    p.alpha * delta
        - p.beta * flag(!record.in_view)
        - p.gamma * (flag(!record.grasped) + flag(record.penetration))
        - p.eta
        + p.success_bonus * flag(record.success)
}

/// The phase-dependent distance of the suture reward (0 in phase 3), mm.
fn suture_distance(p: &SutureV1Params, phase: i32, r: &Record) -> f64 {
    match phase {
        PHASE_OUTSIDE => dist(r.tip_world_mm, r.target_in_world_mm),
        PHASE_INSERTED => {
            p.blend * dist(r.tip_world_mm, r.target_out_world_mm)
                + (1.0 - p.blend) * dist(r.end_world_mm, r.target_in_world_mm)
        }
        _ => 0.0,
    }
}

/// Suture `v1` with the paper's constants.
pub fn suture_v1(prev: &Record, record: &Record, action: &[f64]) -> f64 {
    suture_v1_with(&SutureV1Params::PAPER, prev, record, action)
}

/// Suture `v1` with other constants.
pub fn suture_v1_with(p: &SutureV1Params, prev: &Record, record: &Record, _action: &[f64]) -> f64 {
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    let next = record.phase > prev.phase;
    let back = record.phase < prev.phase;
    let progress = if record.phase < PHASE_EXITED {
        p.alpha
            * (suture_distance(p, record.phase, prev) - suture_distance(p, record.phase, record))
            / p.distance_unit_mm
    } else {
        0.0
    };
    let damage = record.new_damage_mm > 0.0 || record.penetration || record.exit_missed;
    p.phi * flag(next) - p.psi * flag(back) + progress
        - p.beta * (flag(!record.in_view) + flag(damage))
        - p.gamma * flag(!record.grasped)
        - p.eta
}

/// Whether the episode ends in the state of `record` reached from `prev`. Reach: success,
/// drop, out of view, penetration. Suture: exit through the egress, phase regression, drop,
/// out of view, penetration, exit away from the egress. The time limit truncates instead.
pub fn terminated(task: Task, prev: &Record, record: &Record) -> bool {
    let common = !record.grasped || !record.in_view || record.penetration;
    match task {
        Task::Reach => common || record.success,
        Task::Suture => {
            common
                || record.phase == PHASE_EXITED
                || record.phase < prev.phase
                || record.exit_missed
        }
    }
}

/// Reward `version` of `task` with parameter overrides (a JSON object of `ReachV1Params` or
/// `SutureV1Params` fields; unknown keys are errors), bound over flat records, and the
/// overrides that differ from the defaults (`{}` when none). Without overrides the function is
/// bit-identical to the live one.
pub fn resolve(
    task: Task,
    version: &str,
    params: Option<&serde_json::Value>,
) -> Result<params::Resolved, EnvError> {
    (entry(task, version)?.resolve)(version, params)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base() -> Record {
        Record {
            phase: PHASE_OUTSIDE,
            tip_world_mm: [10.0, 0.0, 10.0],
            end_world_mm: [0.0, 0.0, 12.0],
            needle_axis_world: [0.0, 1.0, 0.0],
            target_in_world_mm: [10.0, 0.0, 0.0],
            target_out_world_mm: [2.0, 0.0, 0.0],
            in_view: true,
            grasped: true,
            ..Record::default()
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn reach_terms() {
        let prev = base();
        let mut r = base();
        r.step = 1;
        r.tip_world_mm[2] = 9.0;
        assert!(close(reach_v1(&prev, &r, &[]), 10.0 * 0.1 - 0.001));
        let mut out = r;
        out.in_view = false;
        assert!(close(reach_v1(&prev, &out, &[]), 1.0 - 10.0 - 0.001));
        let mut drop = r;
        drop.grasped = false;
        assert!(close(reach_v1(&prev, &drop, &[]), 1.0 - 5.0 - 0.001));
        let mut pen = r;
        pen.penetration = true;
        assert!(close(reach_v1(&prev, &pen, &[]), 1.0 - 5.0 - 0.001));
        assert!(close(reach_v1(&prev, &prev, &[]), -0.001));
        for rec in [out, drop, pen] {
            assert!(terminated(Task::Reach, &prev, &rec));
        }
        assert!(!terminated(Task::Reach, &prev, &r));
    }

    #[test]
    fn suture_terms() {
        let prev = base();
        let mut r = base();
        r.tip_world_mm[2] = 9.0;
        assert!(close(suture_v1(&prev, &r, &[]), 1.0 - 0.001));
        // Advance to phase 2: φ plus the phase-2 progress from the same positions (0).
        let mut ins = prev;
        ins.phase = PHASE_INSERTED;
        assert!(close(suture_v1(&prev, &ins, &[]), 10.0 - 0.001));
        // Phase 2 progress: tip 1 mm closer to the egress, end 1 mm closer to the ingress.
        let mut ins2 = ins;
        ins2.tip_world_mm = [10.0 - 0.6, 0.0, 10.0 - 0.8];
        ins2.end_world_mm = [1.0, 0.0, 12.0];
        let want = 10.0
            * (0.8
                * (dist(ins.tip_world_mm, [2.0, 0.0, 0.0])
                    - dist(ins2.tip_world_mm, [2.0, 0.0, 0.0]))
                + 0.2
                    * (dist(ins.end_world_mm, [10.0, 0.0, 0.0])
                        - dist(ins2.end_world_mm, [10.0, 0.0, 0.0])))
            / 10.0
            - 0.001;
        assert!(close(suture_v1(&ins, &ins2, &[]), want));
        // Regression: −ψ and the end.
        assert!(close(suture_v1(&ins, &prev, &[]), -10.0 - 0.001));
        assert!(terminated(Task::Suture, &ins, &prev));
        // Damage, drop, out of view.
        let mut dmg = ins;
        dmg.new_damage_mm = 0.2;
        assert!(close(suture_v1(&ins, &dmg, &[]), -10.0 - 0.001));
        let mut drop = ins;
        drop.grasped = false;
        assert!(close(suture_v1(&ins, &drop, &[]), -5.0 - 0.001));
        let mut out = ins;
        out.in_view = false;
        assert!(close(suture_v1(&ins, &out, &[]), -10.0 - 0.001));
        // Exit: φ, no distance term, success ends the episode.
        let mut exit = ins;
        exit.phase = PHASE_EXITED;
        exit.tip_world_mm = [0.0, 0.0, 0.0];
        assert!(close(suture_v1(&ins, &exit, &[]), 10.0 - 0.001));
        assert!(terminated(Task::Suture, &ins, &exit));
    }

    #[test]
    fn parameters_override_and_defaults_are_bit_identical() {
        let prev = base();
        let mut r = base();
        r.tip_world_mm = [9.7, 0.1, 8.9];
        let (mut a, mut b) = (Vec::new(), Vec::new());
        prev.write_values(&mut a);
        r.write_values(&mut b);
        for task in [Task::Reach, Task::Suture] {
            let (changed, f) = resolve(task, "v1", None).expect("v1");
            assert_eq!(changed, serde_json::json!({}));
            let live = (entry(task, "v1").expect("live").live)(&prev, &r, &[]);
            assert_eq!(f(&a, &b, &[]).expect("decodes").to_bits(), live.to_bits());
            let (changed, f) =
                resolve(task, "v1", Some(&serde_json::json!({"eta": 1.0}))).expect("eta");
            assert_eq!(changed, serde_json::json!({"eta": 1.0}));
            assert!(close(f(&a, &b, &[]).expect("decodes"), live + 0.001 - 1.0));
            assert!(resolve(task, "v1", Some(&serde_json::json!({"nope": 1.0}))).is_err());
            assert!(
                resolve(
                    task,
                    "v1",
                    Some(&serde_json::json!({"distance_unit_mm": 0.0}))
                )
                .is_err()
            );
            assert!(resolve(task, "v2", None).is_err());
        }
        assert!(resolve(Task::Suture, "v1", Some(&serde_json::json!({"blend": 2.0}))).is_err());
        assert!(resolve(Task::Reach, "v1", Some(&serde_json::json!({"blend": 0.5}))).is_err());
    }
}
