//! The metrics table of a run, `metrics.csv`: one row per evaluation, appended as training
//! goes, readable by any CSV tool and by `hbl plot`.
//!
//! Columns, in order: `env_steps`, `episodes` (finished training episodes), `updates`
//! (gradient steps, both networks), `wall_s`, `eval_episodes`, `eval_return_mean`,
//! `eval_success_rate`, `train_return_mean` and `train_success_rate` (over the last
//! `train_stats_window` finished training episodes), `loss`, `aux_loss`, `q_mean`, `q_max`
//! (means over the updates since the previous row), `env_steps_per_s`, `updates_per_s` (since
//! the previous row), `replay_observations`. Everything but the wall-clock columns is a
//! function of the seed.

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::RlError;

pub const FILE_NAME: &str = "metrics.csv";

pub const HEADER: &str = "env_steps,episodes,updates,wall_s,eval_episodes,eval_return_mean,eval_success_rate,train_return_mean,train_success_rate,loss,aux_loss,q_mean,q_max,env_steps_per_s,updates_per_s,replay_observations";

/// An `f64` that JSON may hold as `null`: serde_json writes NaN (a metric with nothing to
/// average yet, e.g. the auxiliary loss of a state network) as `null`, and reads it back as NaN.
fn f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// One row of `metrics.csv` (also kept in checkpoints as JSON, NaN as `null`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MetricsRow {
    pub env_steps: u64,
    pub episodes: u64,
    pub updates: u64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub wall_s: f64,
    pub eval_episodes: u64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub eval_return_mean: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub eval_success_rate: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub train_return_mean: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub train_success_rate: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub loss: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub aux_loss: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub q_mean: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub q_max: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub env_steps_per_s: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub updates_per_s: f64,
    pub replay_observations: u64,
}

impl MetricsRow {
    pub fn to_csv(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            self.env_steps,
            self.episodes,
            self.updates,
            self.wall_s,
            self.eval_episodes,
            self.eval_return_mean,
            self.eval_success_rate,
            self.train_return_mean,
            self.train_success_rate,
            self.loss,
            self.aux_loss,
            self.q_mean,
            self.q_max,
            self.env_steps_per_s,
            self.updates_per_s,
            self.replay_observations
        )
    }

    pub fn from_csv(line: &str) -> Option<Self> {
        let f: Vec<&str> = line.trim().split(',').collect();
        if f.len() != 16 {
            return None;
        }
        let u = |i: usize| f[i].parse::<u64>().ok();
        let x = |i: usize| f[i].parse::<f64>().ok();
        Some(Self {
            env_steps: u(0)?,
            episodes: u(1)?,
            updates: u(2)?,
            wall_s: x(3)?,
            eval_episodes: u(4)?,
            eval_return_mean: x(5)?,
            eval_success_rate: x(6)?,
            train_return_mean: x(7)?,
            train_success_rate: x(8)?,
            loss: x(9)?,
            aux_loss: x(10)?,
            q_mean: x(11)?,
            q_max: x(12)?,
            env_steps_per_s: x(13)?,
            updates_per_s: x(14)?,
            replay_observations: u(15)?,
        })
    }

    /// The row without its wall-clock columns (what a resumed run must reproduce).
    pub fn without_timing(&self) -> Self {
        Self {
            wall_s: 0.0,
            env_steps_per_s: 0.0,
            updates_per_s: 0.0,
            ..self.clone()
        }
    }
}

/// Creates `path` holding only the header.
pub fn create(path: &Path) -> Result<(), RlError> {
    std::fs::write(path, format!("{HEADER}\n")).map_err(|e| RlError::io(path, e))
}

/// Appends one row (and flushes it to disk).
pub fn append(path: &Path, row: &MetricsRow) -> Result<(), RlError> {
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(|e| RlError::io(path, e))?;
    writeln!(f, "{}", row.to_csv()).map_err(|e| RlError::io(path, e))?;
    f.sync_data().map_err(|e| RlError::io(path, e))
}

/// Reads every row; a header that is not ours or a malformed line is an error naming it.
pub fn read(path: &Path) -> Result<Vec<MetricsRow>, RlError> {
    let text = std::fs::read_to_string(path).map_err(|e| RlError::io(path, e))?;
    let mut lines = text.lines();
    if lines.next().map(str::trim) != Some(HEADER) {
        return Err(RlError::Format {
            path: path.to_path_buf(),
            message: "not an hbl metrics table (header differs)".into(),
        });
    }
    lines
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            MetricsRow::from_csv(l).ok_or_else(|| RlError::Format {
                path: path.to_path_buf(),
                message: format!("line {}: cannot read {l:?}", i + 2),
            })
        })
        .collect()
}

/// Rewrites `path` keeping only rows with `env_steps <= max_env_steps` (a resumed run drops
/// rows written after its checkpoint).
pub fn truncate_after(path: &Path, max_env_steps: u64) -> Result<(), RlError> {
    let rows = read(path)?;
    let mut text = format!("{HEADER}\n");
    for r in rows.iter().filter(|r| r.env_steps <= max_env_steps) {
        text.push_str(&r.to_csv());
        text.push('\n');
    }
    let tmp = path.with_extension("csv.tmp");
    std::fs::write(&tmp, text).map_err(|e| RlError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| RlError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_with_nan_round_trip_through_json() {
        let row = MetricsRow {
            env_steps: 7,
            aux_loss: f64::NAN,
            q_max: f64::NAN,
            loss: 0.5,
            ..MetricsRow::default()
        };
        let json = serde_json::to_string(&row).unwrap();
        assert!(json.contains("\"aux_loss\":null"), "{json}");
        let back: MetricsRow = serde_json::from_str(&json).unwrap();
        assert!(back.aux_loss.is_nan() && back.q_max.is_nan());
        assert_eq!((back.env_steps, back.loss), (7, 0.5));
    }

    #[test]
    fn rows_round_trip_through_the_file() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join(FILE_NAME);
        create(&p).expect("create");
        let a = MetricsRow {
            env_steps: 10,
            eval_return_mean: 0.1 + 0.2,
            q_max: f64::NAN,
            ..Default::default()
        };
        let b = MetricsRow {
            env_steps: 20,
            eval_success_rate: 1.0,
            ..Default::default()
        };
        append(&p, &a).expect("a");
        append(&p, &b).expect("b");
        let rows = read(&p).expect("read");
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].eval_return_mean, 0.1 + 0.2);
        assert!(rows[0].q_max.is_nan());
        assert_eq!(rows[1], b);
        truncate_after(&p, 15).expect("truncate");
        assert_eq!(read(&p).expect("read").len(), 1);
    }
}
