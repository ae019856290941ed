//! Per-feature statistics (count, mean, standard deviation, min, max) that merge exactly.
//!
//! Each episode's commit record carries the statistics of its own steps; a dataset's (or a
//! merged set of shards') statistics are the merge of the episodes' in id order. The merge is
//! the exact pairwise update of Chan et al. on (count, mean, M2), so merged results equal a
//! single pass over all values up to floating-point rounding — not an envelope or an
//! approximation — and merging in a fixed order makes them deterministic.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Running statistics of one scalar feature.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub count: u64,
    #[serde(with = "non_finite")]
    pub mean: f64,
    /// Sum of squared deviations from the mean.
    #[serde(with = "non_finite")]
    pub m2: f64,
    #[serde(with = "non_finite")]
    pub min: f64,
    #[serde(with = "non_finite")]
    pub max: f64,
}

/// JSON has no infinities: values that overflow (or the empty min/max) are written as the
/// strings `"inf"`, `"-inf"`, `"nan"` so a commit record always parses back to what it held.
pub(crate) mod non_finite {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else if v.is_nan() {
            s.serialize_str("nan")
        } else if *v > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Repr {
        Number(f64),
        Text(String),
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        match Repr::deserialize(d)? {
            Repr::Number(v) => Ok(v),
            Repr::Text(t) => match t.as_str() {
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                "nan" => Ok(f64::NAN),
                other => Err(serde::de::Error::custom(format!(
                    "{other:?} is not a number"
                ))),
            },
        }
    }
}

/// A number that may not be finite, in `non_finite`'s JSON form.
#[derive(Serialize, Deserialize)]
#[serde(transparent)]
struct AnyF64(#[serde(with = "non_finite")] f64);

/// `non_finite` for a map of numbers (an episode's returns: finite rewards may sum past
/// `f64::MAX`, and such a record must still parse back).
pub(crate) mod non_finite_map {
    use std::collections::BTreeMap;

    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    use super::AnyF64;

    pub fn serialize<S: Serializer>(m: &BTreeMap<String, f64>, s: S) -> Result<S::Ok, S::Error> {
        let wrapped: BTreeMap<&String, AnyF64> = m.iter().map(|(k, v)| (k, AnyF64(*v))).collect();
        wrapped.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<String, f64>, D::Error> {
        let wrapped = BTreeMap::<String, AnyF64>::deserialize(d)?;
        Ok(wrapped.into_iter().map(|(k, v)| (k, v.0)).collect())
    }
}

/// `non_finite` for a list of optional numbers (a shard's per-member returns).
pub(crate) mod non_finite_opt_vec {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    use super::AnyF64;

    pub fn serialize<S: Serializer>(v: &[Option<f64>], s: S) -> Result<S::Ok, S::Error> {
        let wrapped: Vec<Option<AnyF64>> = v.iter().map(|x| x.map(AnyF64)).collect();
        wrapped.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Option<f64>>, D::Error> {
        let wrapped = Vec::<Option<AnyF64>>::deserialize(d)?;
        Ok(wrapped.into_iter().map(|x| x.map(|v| v.0)).collect())
    }
}

impl Default for FeatureStats {
    fn default() -> Self {
        FeatureStats {
            count: 0,
            mean: 0.0,
            m2: 0.0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
        }
    }
}

impl FeatureStats {
    /// Adds one value (Welford's update).
    pub fn push(&mut self, x: f64) {
        self.count += 1;
        let delta = x - self.mean;
        self.mean += delta / self.count as f64;
        self.m2 += delta * (x - self.mean);
        self.min = self.min.min(x);
        self.max = self.max.max(x);
    }

    /// Combines two disjoint sets of values.
    pub fn merge(&mut self, other: &FeatureStats) {
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = *other;
            return;
        }
        let n_a = self.count as f64;
        let n_b = other.count as f64;
        let n = n_a + n_b;
        let delta = other.mean - self.mean;
        self.mean += delta * n_b / n;
        self.m2 += other.m2 + delta * delta * n_a * n_b / n;
        self.count += other.count;
        self.min = self.min.min(other.min);
        self.max = self.max.max(other.max);
    }

    /// Population standard deviation.
    pub fn std(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            (self.m2 / self.count as f64).sqrt()
        }
    }
}

/// Statistics of many named features.
pub type StatsMap = BTreeMap<String, FeatureStats>;

/// Merges `other` into `into`, feature by feature.
pub fn merge_maps(into: &mut StatsMap, other: &StatsMap) {
    for (name, s) in other {
        into.entry(name.clone()).or_default().merge(s);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn direct(xs: &[f64]) -> FeatureStats {
        let mut s = FeatureStats::default();
        for &x in xs {
            s.push(x);
        }
        s
    }

    proptest! {
        #[test]
        fn merging_parts_equals_one_pass(xs in proptest::collection::vec(-1e3f64..1e3, 1..200), cut in 0usize..200) {
            let cut = cut.min(xs.len());
            let mut a = direct(&xs[..cut]);
            a.merge(&direct(&xs[cut..]));
            let d = direct(&xs);
            prop_assert_eq!(a.count, d.count);
            prop_assert_eq!(a.min, d.min);
            prop_assert_eq!(a.max, d.max);
            prop_assert!((a.mean - d.mean).abs() <= 1e-9 * (1.0 + d.mean.abs()));
            prop_assert!((a.m2 - d.m2).abs() <= 1e-7 * (1.0 + d.m2.abs()));
        }
    }

    #[test]
    fn overflowing_stats_survive_json() {
        let mut s = direct(&[1e300, -1e300, 1e300]);
        assert!(s.m2.is_infinite());
        let back: FeatureStats = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
        assert_eq!(back.m2, s.m2);
        s = FeatureStats::default();
        let back: FeatureStats = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
        assert_eq!((back.min, back.max), (f64::INFINITY, f64::NEG_INFINITY));
    }

    #[test]
    fn known_values() {
        let s = direct(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.count, 4);
        assert_eq!(s.mean, 2.5);
        assert!((s.std() - 1.118_033_988_749_895).abs() < 1e-12);
        assert_eq!((s.min, s.max), (1.0, 4.0));
    }
}
