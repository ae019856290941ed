//! Reward machinery shared by every task: the row type of each simulator's reward table
//! (`RewardEntry`: version, description, live function, constructor with parameters), the
//! `RewardParams` a parameterised reward implements, and parsing a JSON object of overrides
//! into a task's parameter struct, validating it, and listing the fields that differ from the
//! defaults (the canonical form the store hashes, so equal functions hash equally).

use crate::env::EnvError;

/// A reward over flat stored records with its parameters bound.
pub type BoundFlatReward =
    Box<dyn Fn(&[f64], &[f64], &[f64]) -> Result<f64, EnvError> + Send + Sync>;

/// Overrides in canonical form (`{}` when none) and the reward they parameterise.
pub type Resolved = (serde_json::Value, BoundFlatReward);

/// One version of a simulator's reward: every caller (the live environment, and through
/// `sim::resolve_reward` `hbl reshape` and the recorder's other versions) finds the version's
/// functions here.
#[derive(Debug, Clone, Copy)]
pub struct RewardEntry<R: 'static> {
    /// The version name, e.g. `v1`.
    pub version: &'static str,
    /// One line on what the version rewards.
    pub description: &'static str,
    /// The live reward over (previous record, record, executed action), default constants.
    pub live: fn(&R, &R, &[f64]) -> f64,
    /// The reward over flat stored records with overrides of its constants (a JSON object of
    /// its parameter struct's fields; unknown keys are errors).
    pub resolve: fn(&str, Option<&serde_json::Value>) -> Result<Resolved, EnvError>,
}

/// The entry of `version` in a simulator's table, or an error naming `task`'s known versions.
pub fn find<'a, R>(
    table: &'a [RewardEntry<R>],
    task: &str,
    version: &str,
) -> Result<&'a RewardEntry<R>, EnvError> {
    table
        .iter()
        .find(|e| e.version == version)
        .ok_or_else(|| EnvError::UnknownReward {
            task: task.into(),
            version: version.into(),
            known: table
                .iter()
                .map(|e| e.version)
                .collect::<Vec<_>>()
                .join(", "),
        })
}

/// A simulator-state record as the store keeps it: flat values in field order.
pub trait FlatRecord: Sized {
    /// Decodes a flat stored record.
    fn decode(values: &[f64]) -> Result<Self, EnvError>;
}

/// A reward's overridable constants: their defaults, their validation, the record they are
/// read from and the reward they parameterise.
pub trait RewardParams:
    serde::Serialize + serde::de::DeserializeOwned + Copy + Send + Sync + 'static
{
    /// The simulator-state record the reward reads.
    type Record: FlatRecord;
    /// The constants of the live reward.
    const DEFAULTS: Self;
    /// Rejects constants the reward cannot use.
    fn validate(&self) -> Result<(), EnvError>;
    /// The reward with these constants.
    fn reward(&self, prev: &Self::Record, record: &Self::Record, action: &[f64]) -> f64;
}

/// Reward `P` with `params` overriding its defaults, bound over flat records (the
/// `RewardEntry::resolve` of a parameterised reward). Without overrides the function is
/// bit-identical to the live one.
pub fn bind<P: RewardParams>(
    version: &str,
    params: Option<&serde_json::Value>,
) -> Result<Resolved, EnvError> {
    let (p, changed) = overrides::<P>(version, params)?;
    let reward: BoundFlatReward = Box::new(move |prev, record, action| {
        Ok(p.reward(
            &P::Record::decode(prev)?,
            &P::Record::decode(record)?,
            action,
        ))
    });
    Ok((changed, reward))
}

/// Parses overrides of a parameter struct, validates them, and lists those that differ from
/// the defaults.
fn overrides<P: RewardParams>(
    version: &str,
    params: Option<&serde_json::Value>,
) -> Result<(P, serde_json::Value), EnvError> {
    let p: P = match params {
        Some(v) => serde_json::from_value(v.clone())
            .map_err(|e| EnvError::InvalidOption(format!("reward {version} parameters: {e}")))?,
        None => P::DEFAULTS,
    };
    p.validate()?;
    let mut changed = serde_json::Map::new();
    if let (Ok(serde_json::Value::Object(given)), Ok(serde_json::Value::Object(defaults))) =
        (serde_json::to_value(p), serde_json::to_value(P::DEFAULTS))
    {
        for (k, v) in given {
            if defaults.get(&k) != Some(&v) {
                changed.insert(k, v);
            }
        }
    }
    Ok((p, serde_json::Value::Object(changed)))
}
