//! Reward parameters shared by every task: parsing a JSON object of overrides into a task's
//! parameter struct, validating it, and listing the fields that differ from the defaults (the
//! canonical form the store hashes, so equal functions hash equally).

use crate::env::EnvError;

/// Parses overrides of a parameter struct, validates them, and lists those that differ from
/// the defaults.
pub fn overrides<P>(
    version: &str,
    params: Option<&serde_json::Value>,
    defaults: P,
    validate: fn(&P) -> Result<(), EnvError>,
) -> Result<(P, serde_json::Value), EnvError>
where
    P: serde::Serialize + serde::de::DeserializeOwned + Copy,
{
    let p: P = match params {
        Some(v) => serde_json::from_value(v.clone())
            .map_err(|e| EnvError::InvalidOption(format!("reward {version} parameters: {e}")))?,
        None => defaults,
    };
    validate(&p)?;
    let mut changed = serde_json::Map::new();
    if let (Ok(serde_json::Value::Object(given)), Ok(serde_json::Value::Object(defaults))) =
        (serde_json::to_value(p), serde_json::to_value(defaults))
    {
        for (k, v) in given {
            if defaults.get(&k) != Some(&v) {
                changed.insert(k, v);
            }
        }
    }
    Ok((p, serde_json::Value::Object(changed)))
}
