//! The surgery simulator-state record: the typed row stored each step, holding everything the
//! rewards and the episode-end rule use (tip and needle-end positions, targets, phase, in
//! view, grasped, inserted, penetration, damage), so that `hbl reshape` recomputes any reward
//! version exactly from stored records.
//!
//! This file owns the layout (`fields`), the flat `f64` encoding and the checked decoding.
//! Positions are in the world frame (mm, `z` up, tissue rest surface at `z = 0`). It computes
//! neither records (the env does) nor rewards (`reward`).

use crate::env::EnvError;
use crate::spec::{DType, FieldSpec};

/// Suture phase codes (reach stays in `PHASE_OUTSIDE`).
pub const PHASE_OUTSIDE: i32 = 1;
/// The tip entered through the ingress and has not left.
pub const PHASE_INSERTED: i32 = 2;
/// The tip left through the egress: the suture task is solved.
pub const PHASE_EXITED: i32 = 3;

/// One simulator state, decoded.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Record {
    /// Steps since the reset (0 in the reset record).
    pub step: i32,
    /// 1 outside, 2 inserted, 3 exited through the egress.
    pub phase: i32,
    pub tip_world_mm: [f64; 3],
    /// The needle's back end.
    pub end_world_mm: [f64; 3],
    pub needle_centre_world_mm: [f64; 3],
    /// Unit arc axis of the needle.
    pub needle_axis_world: [f64; 3],
    /// The tool's grasp point (between the jaws).
    pub tool_world_mm: [f64; 3],
    /// Wrist roll about the needle's arc axis, from the start pose.
    pub tool_roll_rad: f64,
    /// Reach: the target; suture: the ingress target.
    pub target_in_world_mm: [f64; 3],
    /// Suture: the egress target; reach: equal to `target_in_world_mm`.
    pub target_out_world_mm: [f64; 3],
    /// The needle tip is inside the endoscope image.
    pub in_view: bool,
    /// The needle is held by the jaws (false once dropped).
    pub grasped: bool,
    /// The tip is inside the tissue (after a pierce).
    pub inserted: bool,
    /// Reach: the needle pierced the tissue; both: the jaws pressed into the tissue; suture:
    /// the tip pierced away from the ingress target.
    pub penetration: bool,
    /// Suture: the tip came out of the tissue away from the egress target.
    pub exit_missed: bool,
    /// The task is solved in this state (reach: tip within the radius; suture: phase 3).
    pub success: bool,
    /// Tissue torn by sideways motion of the inserted needle, over the episode, mm.
    pub damage_mm: f64,
    /// Damage done by this step, mm.
    pub new_damage_mm: f64,
    /// Deepest dent of the tissue surface, mm.
    pub max_dent_mm: f64,
    /// Largest force the grasp carried during the step, mN.
    pub grip_force_mn: f64,
    /// Largest torque the grasp carried during the step, mN·mm.
    pub grip_torque_mn_mm: f64,
    /// The physics produced a non-finite state; positions are the last finite ones.
    pub physics_fault: bool,
}

/// Number of flat `f64` slots of a record.
pub const RECORD_LEN: usize = 36;

fn f3(name: &str) -> FieldSpec {
    FieldSpec::new(name, DType::F64, 3)
}

impl Record {
    /// The record layout, in flat order.
    pub fn fields() -> Vec<FieldSpec> {
        let f = |n: &str| FieldSpec::new(n, DType::F64, 1);
        let b = |n: &str| FieldSpec::new(n, DType::Bool, 1);
        vec![
            FieldSpec::new("step", DType::I32, 1),
            FieldSpec::new("phase", DType::I32, 1),
            f3("tip_world_mm"),
            f3("end_world_mm"),
            f3("needle_centre_world_mm"),
            f3("needle_axis_world"),
            f3("tool_world_mm"),
            f("tool_roll_rad"),
            f3("target_in_world_mm"),
            f3("target_out_world_mm"),
            b("in_view"),
            b("grasped"),
            b("inserted"),
            b("penetration"),
            b("exit_missed"),
            b("success"),
            f("damage_mm"),
            f("new_damage_mm"),
            f("max_dent_mm"),
            f("grip_force_mn"),
            f("grip_torque_mn_mm"),
            b("physics_fault"),
        ]
    }

    /// Appends the flat encoding (`fields()` order) to `out`.
    pub fn write_values(&self, out: &mut Vec<f64>) {
        let b = |v: bool| if v { 1.0 } else { 0.0 };
        out.push(f64::from(self.step));
        out.push(f64::from(self.phase));
        for a in [
            self.tip_world_mm,
            self.end_world_mm,
            self.needle_centre_world_mm,
            self.needle_axis_world,
            self.tool_world_mm,
        ] {
            out.extend_from_slice(&a);
        }
        out.push(self.tool_roll_rad);
        out.extend_from_slice(&self.target_in_world_mm);
        out.extend_from_slice(&self.target_out_world_mm);
        out.extend_from_slice(&[
            b(self.in_view),
            b(self.grasped),
            b(self.inserted),
            b(self.penetration),
            b(self.exit_missed),
            b(self.success),
            self.damage_mm,
            self.new_damage_mm,
            self.max_dent_mm,
            self.grip_force_mn,
            self.grip_torque_mn_mm,
            b(self.physics_fault),
        ]);
    }

    /// Decodes a stored flat record, checking length, integrality, flags and the phase code.
    pub fn from_values(values: &[f64]) -> Result<Record, EnvError> {
        if values.len() != RECORD_LEN {
            return Err(EnvError::RecordLength {
                got: values.len(),
                want: RECORD_LEN,
            });
        }
        let bad = |field: &str, value: f64, expected: &str| EnvError::RecordValue {
            field: field.into(),
            value,
            expected: expected.into(),
        };
        let int = |i: usize, field: &str| -> Result<i32, EnvError> {
            let v = values[i];
            if DType::I32.holds(v) {
                Ok(v as i32)
            } else {
                Err(bad(field, v, "i32"))
            }
        };
        let flag = |i: usize, field: &str| -> Result<bool, EnvError> {
            match values[i] {
                0.0 => Ok(false),
                1.0 => Ok(true),
                v => Err(bad(field, v, "bool (0 or 1)")),
            }
        };
        let v3 = |i: usize| [values[i], values[i + 1], values[i + 2]];
        let phase = int(1, "phase")?;
        if !(PHASE_OUTSIDE..=PHASE_EXITED).contains(&phase) {
            return Err(bad("phase", values[1], "phase code 1..=3"));
        }
        Ok(Record {
            step: int(0, "step")?,
            phase,
            tip_world_mm: v3(2),
            end_world_mm: v3(5),
            needle_centre_world_mm: v3(8),
            needle_axis_world: v3(11),
            tool_world_mm: v3(14),
            tool_roll_rad: values[17],
            target_in_world_mm: v3(18),
            target_out_world_mm: v3(21),
            in_view: flag(24, "in_view")?,
            grasped: flag(25, "grasped")?,
            inserted: flag(26, "inserted")?,
            penetration: flag(27, "penetration")?,
            exit_missed: flag(28, "exit_missed")?,
            success: flag(29, "success")?,
            damage_mm: values[30],
            new_damage_mm: values[31],
            max_dent_mm: values[32],
            grip_force_mn: values[33],
            grip_torque_mn_mm: values[34],
            physics_fault: flag(35, "physics_fault")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Record {
        Record {
            step: 4,
            phase: PHASE_INSERTED,
            tip_world_mm: [1.0, 2.0, -0.5],
            end_world_mm: [3.0, 0.25, 4.0],
            needle_centre_world_mm: [0.0, 0.0, 3.0],
            needle_axis_world: [0.0, 1.0, 0.0],
            tool_world_mm: [-2.0, 0.0, 6.0],
            tool_roll_rad: 0.3,
            target_in_world_mm: [4.0, 0.0, 0.0],
            target_out_world_mm: [-4.0, 0.0, 0.0],
            in_view: true,
            grasped: true,
            inserted: true,
            penetration: false,
            exit_missed: false,
            success: false,
            damage_mm: 0.75,
            new_damage_mm: 0.125,
            max_dent_mm: 1.0 / 3.0,
            grip_force_mn: 310.5,
            grip_torque_mn_mm: 1200.0,
            physics_fault: false,
        }
    }

    #[test]
    fn values_round_trip_and_match_the_layout() {
        let r = sample();
        let mut v = Vec::new();
        r.write_values(&mut v);
        let total: u32 = Record::fields().iter().map(|f| f.len).sum();
        assert_eq!((v.len(), total as usize), (RECORD_LEN, RECORD_LEN));
        assert_eq!(Record::from_values(&v).expect("decodes"), r);
        let mut offset = 0;
        for f in Record::fields() {
            for k in 0..f.len as usize {
                assert!(f.dtype.holds(v[offset + k]), "{} slot {k}", f.name);
            }
            offset += f.len as usize;
        }
    }

    #[test]
    fn bad_values_are_rejected_with_the_field_name() {
        let mut v = Vec::new();
        sample().write_values(&mut v);
        let mut w = v.clone();
        w[1] = 7.0;
        assert!(
            Record::from_values(&w)
                .expect_err("phase")
                .to_string()
                .contains("phase")
        );
        let mut w = v.clone();
        w[25] = 0.5;
        assert!(
            Record::from_values(&w)
                .expect_err("flag")
                .to_string()
                .contains("grasped")
        );
        assert!(Record::from_values(&v[1..]).is_err());
    }
}
