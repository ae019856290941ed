//! Needle Master reward functions (`v1`, the reference reward; `v2`, potential-based
//! shaping) with their overridable constants, and the episode-end rule, as pure functions of
//! decoded sim-state records, and their registry by version.
//!
//! The live environment calls exactly these functions on the records it also hands to the
//! store, so `hbl reshape` recomputes identical rewards (bit for bit) from stored records.
//! This file does not simulate, store or decode anything (see `record`).

use crate::env::EnvError;
use crate::sim::params::{self, FlatRecord, RewardEntry, RewardParams};

use super::record::{GateEvent, Record};

/// A reward over (previous record, record, executed action).
pub type RewardFn = fn(&Record, &Record, &[f64]) -> f64;

/// The reward versions of Needle Master, oldest first: the one table the live environment,
/// `hbl reshape` and the recorder read.
pub const REWARDS: &[RewardEntry<Record>] = &[
    RewardEntry {
        version: "v1",
        description: "the reference: gate bonuses, progress to the gate, time and tissue penalties",
        live: reward_v1,
        resolve: params::bind::<V1Params>,
    },
    RewardEntry {
        version: "v2",
        description: "sparse gate, tissue and time terms with potential-based shaping",
        live: reward_v2,
        resolve: params::bind::<V2Params>,
    },
];

/// The table entry of a version, or an error listing the known versions.
pub fn entry(version: &str) -> Result<&'static RewardEntry<Record>, EnvError> {
    params::find(REWARDS, "needle", version)
}

impl FlatRecord for Record {
    fn decode(values: &[f64]) -> Result<Record, EnvError> {
        Record::from_values(values)
    }
}

/// Whether the episode ends in the state of `record` (spec §2.7 with live tissue): no gate
/// was left at the start of the step, or the tip is in deep tissue, or damage exceeds 100.
/// The time limit is not part of it: that truncates.
pub fn terminated(record: &Record) -> bool {
    record.gate_event == GateEvent::Done || record.in_deep_tissue || record.damage > 100.0
}

/// The constants of reward `v1`, all overridable by `hbl reshape` parameters. The defaults
/// are the reference's; each term is added (penalties are negative) and the sum divided by
/// `divisor`, so the defaults give the reference's rewards bit for bit.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct V1Params {
    /// Added when the next gate is passed.
    pub pass_bonus: f64,
    /// Added when the next gate is failed ("encourage getting there").
    pub fail_bonus: f64,
    /// Distance progress toward the next gate is divided by this, px.
    pub progress_divisor_px: f64,
    /// Replaces the progress term when the needle moved away from the gate.
    pub away_penalty: f64,
    /// Replaces the progress term when the distance did not change.
    pub still_penalty: f64,
    /// Added every step that does not end the episode by finding no gate left.
    pub time_penalty: f64,
    /// Added when the tip ends the step in deep tissue.
    pub deep_tissue_penalty: f64,
    /// The step's new damage is divided by this and subtracted.
    pub damage_divisor: f64,
    /// Added when the accumulated damage exceeds 100 (the episode then ends).
    pub damage_limit_penalty: f64,
    /// The sum of the terms is divided by this.
    pub divisor: f64,
}

impl V1Params {
    /// The reference's constants.
    pub const REFERENCE: V1Params = V1Params {
        pass_bonus: 100.0,
        fail_bonus: 20.0,
        progress_divisor_px: 1000.0,
        away_penalty: -0.8,
        still_penalty: -0.5,
        time_penalty: -0.01,
        deep_tissue_penalty: -20.0,
        damage_divisor: 100.0,
        damage_limit_penalty: -20.0,
        divisor: 10.0,
    };
}

impl RewardParams for V1Params {
    type Record = Record;
    const DEFAULTS: Self = V1Params::REFERENCE;

    fn reward(&self, prev: &Record, record: &Record, action: &[f64]) -> f64 {
        reward_v1_with(self, prev, record, action)
    }

    /// Rejects non-finite constants and zero divisors.
    fn validate(&self) -> Result<(), EnvError> {
        let all = [
            ("pass_bonus", self.pass_bonus),
            ("fail_bonus", self.fail_bonus),
            ("progress_divisor_px", self.progress_divisor_px),
            ("away_penalty", self.away_penalty),
            ("still_penalty", self.still_penalty),
            ("time_penalty", self.time_penalty),
            ("deep_tissue_penalty", self.deep_tissue_penalty),
            ("damage_divisor", self.damage_divisor),
            ("damage_limit_penalty", self.damage_limit_penalty),
            ("divisor", self.divisor),
        ];
        for (name, v) in all {
            if !v.is_finite() {
                return Err(EnvError::InvalidOption(format!(
                    "reward v1 parameter {name} = {v} is not finite"
                )));
            }
        }
        for (name, v) in [
            ("progress_divisor_px", self.progress_divisor_px),
            ("damage_divisor", self.damage_divisor),
            ("divisor", self.divisor),
        ] {
            if v == 0.0 {
                return Err(EnvError::InvalidOption(format!(
                    "reward v1 parameter {name} must not be 0"
                )));
            }
        }
        Ok(())
    }
}

impl Default for V1Params {
    fn default() -> Self {
        V1Params::REFERENCE
    }
}

/// The reference reward (spec §2.6), with the tissue terms live:
///
/// - gate event: passed +100, failed +20; no distance term on an event step or on the first
///   step of an episode;
/// - otherwise, toward the next gate's centre, `delta = (last_dist − dist)/1000`, replaced by
///   −0.8 when negative and −0.5 when zero;
/// - −0.01 unless the step found no gate left;
/// - deep tissue −20; −new_damage/100; damage over 100 −20;
/// - the sum divided by 10.
pub fn reward_v1(prev: &Record, record: &Record, action: &[f64]) -> f64 {
    reward_v1_with(&V1Params::REFERENCE, prev, record, action)
}

/// Reward `v1` with other constants.
pub fn reward_v1_with(p: &V1Params, prev: &Record, record: &Record, _action: &[f64]) -> f64 {
    let mut reward = 0.0;
    match record.gate_event {
        GateEvent::Passed => reward += p.pass_bonus,
        GateEvent::Failed => reward += p.fail_bonus,
        GateEvent::None | GateEvent::Done => {}
    }
    let has_next_gate = record.next_gate < record.gate_count;
    if record.gate_event == GateEvent::None && has_next_gate && prev.step >= 1 {
        let delta = (prev.next_gate_dist_px - record.next_gate_dist_px) / p.progress_divisor_px;
        reward += if delta < 0.0 {
            p.away_penalty
        } else if delta == 0.0 {
            p.still_penalty
        } else {
            delta
        };
    }
    if record.gate_event != GateEvent::Done {
        reward += p.time_penalty;
    }
    if record.in_deep_tissue {
        reward += p.deep_tissue_penalty;
    }
    reward -= record.new_damage / p.damage_divisor;
    if record.damage > 100.0 {
        reward += p.damage_limit_penalty;
    }
    reward / p.divisor
}

/// The constants of reward `v2`, all overridable by `hbl reshape` parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct V2Params {
    /// Added when the next gate is passed.
    pub gate_pass: f64,
    /// Added when the next gate is failed through a cap.
    pub gate_fail: f64,
    /// Added when the tip ends the step in deep tissue.
    pub deep_tissue: f64,
    /// Multiplies the step's new tissue damage.
    pub damage_per_unit: f64,
    /// Added when the accumulated damage exceeds 100.
    pub damage_limit: f64,
    /// Added every step.
    pub time_penalty: f64,
    /// The potential is −(distance to the next gate's centre)/this, px.
    pub potential_scale_px: f64,
    /// γ of the shaping term γ·Φ(s′) − Φ(s) (the learner's discount keeps the optimal policy).
    pub discount: f64,
    /// The sum of the terms is multiplied by this.
    pub scale: f64,
}

impl V2Params {
    pub const DEFAULT: V2Params = V2Params {
        gate_pass: 100.0,
        gate_fail: 0.0,
        deep_tissue: -100.0,
        damage_per_unit: -1.0,
        damage_limit: -100.0,
        time_penalty: -0.1,
        potential_scale_px: 100.0,
        discount: 0.99,
        scale: 0.1,
    };
}

impl RewardParams for V2Params {
    type Record = Record;
    const DEFAULTS: Self = V2Params::DEFAULT;

    fn reward(&self, prev: &Record, record: &Record, action: &[f64]) -> f64 {
        reward_v2_with(self, prev, record, action)
    }

    /// Rejects non-finite constants, a non-positive potential scale and γ outside [0, 1].
    fn validate(&self) -> Result<(), EnvError> {
        let all = [
            ("gate_pass", self.gate_pass),
            ("gate_fail", self.gate_fail),
            ("deep_tissue", self.deep_tissue),
            ("damage_per_unit", self.damage_per_unit),
            ("damage_limit", self.damage_limit),
            ("time_penalty", self.time_penalty),
            ("potential_scale_px", self.potential_scale_px),
            ("discount", self.discount),
            ("scale", self.scale),
        ];
        for (name, v) in all {
            if !v.is_finite() {
                return Err(EnvError::InvalidOption(format!(
                    "reward v2 parameter {name} = {v} is not finite"
                )));
            }
        }
        if self.potential_scale_px <= 0.0 {
            return Err(EnvError::InvalidOption(
                "reward v2 parameter potential_scale_px must be positive".into(),
            ));
        }
        if !(0.0..=1.0).contains(&self.discount) {
            return Err(EnvError::InvalidOption(format!(
                "reward v2 parameter discount {} is outside [0, 1]",
                self.discount
            )));
        }
        Ok(())
    }
}

impl Default for V2Params {
    fn default() -> Self {
        V2Params::DEFAULT
    }
}

/// The potential of v2: minus the distance to the next gate's centre, 0 with no gate left.
fn potential_v2(p: &V2Params, record: &Record) -> f64 {
    if record.next_gate < record.gate_count {
        -record.next_gate_dist_px / p.potential_scale_px
    } else {
        0.0
    }
}

/// Reward `v2`: sparse gate, tissue and time terms plus potential-based shaping toward the
/// next gate (Ng et al. 1999), `γ·Φ(s′) − Φ(s)` with `Φ = −distance/100 px` and `Φ = 0` in
/// terminal states, so the shaping cannot change which policy is optimal. Defaults: pass
/// +100, fail 0, deep tissue −100, −1 per unit of damage, damage over 100 −100, −0.1 per
/// step, γ = 0.99, everything scaled by 0.1 (a pass is worth +10, as in v1).
pub fn reward_v2(prev: &Record, record: &Record, action: &[f64]) -> f64 {
    reward_v2_with(&V2Params::DEFAULT, prev, record, action)
}

/// Reward `v2` with other constants.
pub fn reward_v2_with(p: &V2Params, prev: &Record, record: &Record, _action: &[f64]) -> f64 {
    let mut reward = 0.0;
    match record.gate_event {
        GateEvent::Passed => reward += p.gate_pass,
        GateEvent::Failed => reward += p.gate_fail,
        GateEvent::None | GateEvent::Done => {}
    }
    if record.in_deep_tissue {
        reward += p.deep_tissue;
    }
    reward += p.damage_per_unit * record.new_damage;
    if record.damage > 100.0 {
        reward += p.damage_limit;
    }
    reward += p.time_penalty;
    let next = if terminated(record) {
        0.0
    } else {
        potential_v2(p, record)
    };
    reward += p.discount * next - potential_v2(p, prev);
    reward * p.scale
}

/// Reward `version` with parameter overrides (a JSON object of `V1Params` or `V2Params`
/// fields; unknown keys are errors), bound over flat records. Also returns the overrides that
/// differ from the defaults, canonically (`{}` when none), so that equal functions hash
/// equally. Without overrides the function is bit-identical to the live one.
pub fn resolve(
    version: &str,
    params: Option<&serde_json::Value>,
) -> Result<params::Resolved, EnvError> {
    (entry(version)?.resolve)(version, params)
}

#[cfg(test)]
mod tests {
    use super::super::level::MAX_GATES;
    use super::super::record::GateStatus;
    use super::*;

    fn rec(step: i32, dist: f64, event: GateEvent) -> Record {
        Record {
            step,
            tip_x_px: 0.0,
            tip_y_up_px: 0.0,
            heading_rad: 0.0,
            heading_change_rad: 0.0,
            gate_count: 2,
            next_gate: 0,
            gate_event: event,
            gate_status: [GateStatus::Absent; MAX_GATES],
            gates_passed: 0,
            next_gate_dist_px: dist,
            in_tissue: false,
            tissue_index: -1,
            in_deep_tissue: false,
            damage: 0.0,
            new_damage: 0.0,
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn measured_reference_examples() {
        // Full speed toward the gate: +0.004; away: −0.081; a pass: +9.999.
        assert!(close(
            reward_v1(
                &rec(1, 500.0, GateEvent::None),
                &rec(2, 450.0, GateEvent::None),
                &[0.0]
            ),
            0.004
        ));
        assert!(close(
            reward_v1(
                &rec(1, 450.0, GateEvent::None),
                &rec(2, 500.0, GateEvent::None),
                &[0.0]
            ),
            -0.081
        ));
        assert!(close(
            reward_v1(
                &rec(1, 500.0, GateEvent::None),
                &rec(2, 500.0, GateEvent::None),
                &[0.0]
            ),
            -0.051
        ));
        assert!(close(
            reward_v1(
                &rec(1, 50.0, GateEvent::None),
                &rec(2, 300.0, GateEvent::Passed),
                &[0.0]
            ),
            9.999
        ));
        assert!(close(
            reward_v1(
                &rec(1, 50.0, GateEvent::None),
                &rec(2, 300.0, GateEvent::Failed),
                &[0.0]
            ),
            1.999
        ));
        assert!(close(
            reward_v1(
                &rec(5, 0.0, GateEvent::Passed),
                &rec(6, 0.0, GateEvent::Done),
                &[0.0]
            ),
            0.0
        ));
    }

    #[test]
    fn first_step_has_no_distance_term_and_tissue_terms_count() {
        assert!(close(
            reward_v1(
                &rec(0, 500.0, GateEvent::None),
                &rec(1, 900.0, GateEvent::None),
                &[0.0]
            ),
            -0.001
        ));
        let mut r = rec(2, 450.0, GateEvent::None);
        r.new_damage = 38.0;
        r.damage = 101.0;
        r.in_deep_tissue = true;
        let want = (0.05 - 0.01 - 20.0 - 0.38 - 20.0) / 10.0;
        assert!(close(
            reward_v1(&rec(1, 500.0, GateEvent::None), &r, &[0.0]),
            want
        ));
        assert!(terminated(&r));
        assert!(!terminated(&rec(2, 1.0, GateEvent::Passed)));
        assert!(terminated(&rec(2, 1.0, GateEvent::Done)));
    }

    #[test]
    fn parameters_override_constants_and_defaults_are_bit_identical() {
        let prev = rec(1, 500.0, GateEvent::None);
        let mut r = rec(2, 451.3, GateEvent::None);
        r.new_damage = 0.57;
        let (overrides, default) = resolve("v1", None).expect("v1");
        assert_eq!(overrides, serde_json::json!({}));
        let (overrides, _) =
            resolve("v1", Some(&serde_json::json!({"pass_bonus": 100.0}))).expect("v1");
        assert_eq!(
            overrides,
            serde_json::json!({}),
            "a default given explicitly is no override"
        );
        let mut a = Vec::new();
        let mut b = Vec::new();
        prev.write_values(&mut a);
        r.write_values(&mut b);
        let live = reward_v1(&prev, &r, &[0.0]);
        assert_eq!(
            default(&a, &b, &[0.0]).expect("decodes").to_bits(),
            live.to_bits()
        );
        let (overrides, scaled) =
            resolve("v1", Some(&serde_json::json!({"time_penalty": -1.0}))).expect("params");
        assert_eq!(overrides, serde_json::json!({"time_penalty": -1.0}));
        assert!(close(
            scaled(&a, &b, &[0.0]).expect("decodes"),
            live + (-1.0 + 0.01) / 10.0
        ));
        let err = resolve("v1", Some(&serde_json::json!({"gamma": 1.0})))
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("gamma"), "{err}");
        assert!(resolve("v1", Some(&serde_json::json!({"divisor": 0.0}))).is_err());
        assert!(resolve("v3", None).is_err());
    }

    #[test]
    fn v2_is_potential_based() {
        let p = V2Params::DEFAULT;
        // Moving 50 px closer: 0.99·(−4.5) − (−5) − 0.1, scaled by 0.1.
        let r = reward_v2(
            &rec(1, 500.0, GateEvent::None),
            &rec(2, 450.0, GateEvent::None),
            &[0.0],
        );
        assert!(close(r, (0.99 * -4.5 + 5.0 - 0.1) * 0.1));
        // Terminal states have potential 0; a pass earns the bonus.
        let r = reward_v2(
            &rec(5, 10.0, GateEvent::Passed),
            &rec(6, 0.0, GateEvent::Done),
            &[0.0],
        );
        assert!(close(r, (-0.1 + 0.1) * 0.1));
        let r = reward_v2(
            &rec(1, 40.0, GateEvent::None),
            &rec(2, 300.0, GateEvent::Passed),
            &[0.0],
        );
        assert!(close(r, (100.0 - 0.1 + 0.99 * -3.0 + 0.4) * p.scale));
        let (changed, _) =
            resolve("v2", Some(&serde_json::json!({"gate_pass": 50.0}))).expect("v2");
        assert_eq!(changed, serde_json::json!({"gate_pass": 50.0}));
        assert!(resolve("v2", Some(&serde_json::json!({"discount": 2.0}))).is_err());
    }

    #[test]
    fn registry_knows_v1_and_v2() {
        let versions: Vec<&str> = REWARDS.iter().map(|e| e.version).collect();
        assert_eq!(versions, ["v1", "v2"]);
        assert!(entry("v1").is_ok() && entry("v2").is_ok());
        assert!(
            entry("v9")
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default()
                .contains("v1")
        );
    }
}
