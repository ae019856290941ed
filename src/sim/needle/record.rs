//! The Needle Master simulator-state record: the compact, typed row the store saves per step
//! (spec §9.4), holding everything the reward functions and the episode-end rule need, so that
//! stored episodes reproduce live rewards bit for bit.
//!
//! This file owns the record's layout (`fields`), its flat `f64` encoding and the checked
//! decoding of stored values. It does not compute records (the simulator does) nor rewards
//! (`reward`).

use crate::env::EnvError;
use crate::spec::{DType, FieldSpec};

use super::level::MAX_GATES;

/// Status of one gate slot of a level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(i32)]
pub enum GateStatus {
    /// The level has no gate in this slot.
    Absent = -1,
    /// Not yet the next gate.
    Pending = 0,
    /// The gate the needle must pass now.
    Next = 1,
    Passed = 2,
    /// The needle's path touched a cap.
    Failed = 3,
}

impl GateStatus {
    pub fn code(self) -> i32 {
        self as i32
    }

    pub fn from_code(code: i32) -> Option<Self> {
        Some(match code {
            -1 => GateStatus::Absent,
            0 => GateStatus::Pending,
            1 => GateStatus::Next,
            2 => GateStatus::Passed,
            3 => GateStatus::Failed,
            _ => return None,
        })
    }
}

/// What happened to the next gate during the step that led to this record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(i32)]
pub enum GateEvent {
    /// Nothing (also the reset record).
    None = 0,
    Passed = 1,
    Failed = 2,
    /// No gate was left at the start of the step: the episode ends (the reference's `done`).
    Done = 3,
}

impl GateEvent {
    pub fn code(self) -> i32 {
        self as i32
    }

    pub fn from_code(code: i32) -> Option<Self> {
        Some(match code {
            0 => GateEvent::None,
            1 => GateEvent::Passed,
            2 => GateEvent::Failed,
            3 => GateEvent::Done,
            _ => return None,
        })
    }
}

/// One simulator state, decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// Steps taken since the reset (0 in the reset record).
    pub step: i32,
    pub tip_x_px: f64,
    /// Measured from the bottom of the canvas.
    pub tip_y_up_px: f64,
    /// Needle heading, reference convention (π faces right), in (−2π, 2π).
    pub heading_rad: f64,
    /// Heading change actually applied by the step, after tissue damping.
    pub heading_change_rad: f64,
    pub gate_count: i32,
    /// Index of the next gate; `gate_count` when none is left.
    pub next_gate: i32,
    pub gate_event: GateEvent,
    /// Per gate slot; `Absent` beyond `gate_count`.
    pub gate_status: [GateStatus; MAX_GATES],
    pub gates_passed: i32,
    /// Distance from the tip to the centre of the next gate after this step (0 when none).
    pub next_gate_dist_px: f64,
    /// The tip was in tissue before the step's move (so the step was damped and damaging).
    pub in_tissue: bool,
    /// Which surface that was, −1 for none.
    pub tissue_index: i32,
    /// The tip is in deep tissue after the move (fatal).
    pub in_deep_tissue: bool,
    /// Tissue damage accumulated over the episode (uncapped).
    pub damage: f64,
    /// Damage done by this step.
    pub new_damage: f64,
}

/// Number of flat `f64` slots of a record.
pub const RECORD_LEN: usize = 15 + MAX_GATES;

impl Record {
    /// The record layout, in flat order.
    pub fn fields() -> Vec<FieldSpec> {
        let max_gates = MAX_GATES as u32;
        vec![
            FieldSpec::new("step", DType::I32, 1),
            FieldSpec::new("tip_x_px", DType::F64, 1),
            FieldSpec::new("tip_y_up_px", DType::F64, 1),
            FieldSpec::new("heading_rad", DType::F64, 1),
            FieldSpec::new("heading_change_rad", DType::F64, 1),
            FieldSpec::new("gate_count", DType::I32, 1),
            FieldSpec::new("next_gate", DType::I32, 1),
            FieldSpec::new("gate_event", DType::I32, 1),
            FieldSpec::new("gate_status", DType::I32, max_gates),
            FieldSpec::new("gates_passed", DType::I32, 1),
            FieldSpec::new("next_gate_dist_px", DType::F64, 1),
            FieldSpec::new("in_tissue", DType::Bool, 1),
            FieldSpec::new("tissue_index", DType::I32, 1),
            FieldSpec::new("in_deep_tissue", DType::Bool, 1),
            FieldSpec::new("damage", DType::F64, 1),
            FieldSpec::new("new_damage", DType::F64, 1),
        ]
    }

    /// Whether every gate of the level has been passed (vacuously true without gates).
    pub fn all_gates_passed(&self) -> bool {
        self.next_gate >= self.gate_count && self.gates_passed == self.gate_count
    }

    /// Appends the flat encoding (`fields()` order) to `out`.
    pub fn write_values(&self, out: &mut Vec<f64>) {
        let b = |v: bool| if v { 1.0 } else { 0.0 };
        out.extend_from_slice(&[
            f64::from(self.step),
            self.tip_x_px,
            self.tip_y_up_px,
            self.heading_rad,
            self.heading_change_rad,
            f64::from(self.gate_count),
            f64::from(self.next_gate),
            f64::from(self.gate_event.code()),
        ]);
        out.extend(self.gate_status.iter().map(|s| f64::from(s.code())));
        out.extend_from_slice(&[
            f64::from(self.gates_passed),
            self.next_gate_dist_px,
            b(self.in_tissue),
            f64::from(self.tissue_index),
            b(self.in_deep_tissue),
            self.damage,
            self.new_damage,
        ]);
    }

    /// Decodes a stored flat record, checking length, integrality and codes.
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
        let event_code = int(7, "gate_event")?;
        let gate_event = GateEvent::from_code(event_code)
            .ok_or_else(|| bad("gate_event", values[7], "gate event code 0..=3"))?;
        let mut gate_status = [GateStatus::Absent; MAX_GATES];
        for (k, slot) in gate_status.iter_mut().enumerate() {
            let code = int(8 + k, "gate_status")?;
            *slot = GateStatus::from_code(code)
                .ok_or_else(|| bad("gate_status", values[8 + k], "gate status code -1..=3"))?;
        }
        let g = 8 + MAX_GATES;
        Ok(Record {
            step: int(0, "step")?,
            tip_x_px: values[1],
            tip_y_up_px: values[2],
            heading_rad: values[3],
            heading_change_rad: values[4],
            gate_count: int(5, "gate_count")?,
            next_gate: int(6, "next_gate")?,
            gate_event,
            gate_status,
            gates_passed: int(g, "gates_passed")?,
            next_gate_dist_px: values[g + 1],
            in_tissue: flag(g + 2, "in_tissue")?,
            tissue_index: int(g + 3, "tissue_index")?,
            in_deep_tissue: flag(g + 4, "in_deep_tissue")?,
            damage: values[g + 5],
            new_damage: values[g + 6],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Record {
        let mut gate_status = [GateStatus::Absent; MAX_GATES];
        gate_status[0] = GateStatus::Passed;
        gate_status[1] = GateStatus::Next;
        Record {
            step: 7,
            tip_x_px: 400.25,
            tip_y_up_px: 0.1,
            heading_rad: -3.0,
            heading_change_rad: 0.02,
            gate_count: 2,
            next_gate: 1,
            gate_event: GateEvent::Passed,
            gate_status,
            gates_passed: 1,
            next_gate_dist_px: 1.0 / 3.0,
            in_tissue: true,
            tissue_index: 0,
            in_deep_tissue: false,
            damage: 12.5,
            new_damage: 0.57,
        }
    }

    #[test]
    fn values_round_trip_and_match_the_layout() {
        let r = sample();
        let mut v = Vec::new();
        r.write_values(&mut v);
        let total: u32 = Record::fields().iter().map(|f| f.len).sum();
        assert_eq!(v.len(), total as usize);
        assert_eq!(v.len(), RECORD_LEN);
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
        w[0] = 1.5;
        assert!(
            Record::from_values(&w)
                .expect_err("non-integral")
                .to_string()
                .contains("step")
        );
        let mut w = v.clone();
        w[8] = 9.0;
        assert!(
            Record::from_values(&w)
                .expect_err("bad code")
                .to_string()
                .contains("gate_status")
        );
        let mut w = v.clone();
        w[8 + MAX_GATES + 2] = 0.5;
        assert!(
            Record::from_values(&w)
                .expect_err("bad flag")
                .to_string()
                .contains("in_tissue")
        );
        assert!(Record::from_values(&v[1..]).is_err());
    }
}
