//! Built-in simulators: each owns its dynamics, its simulator-state record and its reward
//! functions. Simulators know the `env` vocabulary, never the store or the learner.
//!
//! This module also holds the registries that turn names into things: environments
//! (`make_env("needle:two-gates", mode)`), behaviour policies (`make_policy("ou:expert", ..)`)
//! and reward functions over stored flat records (`resolve_reward("needle:…", "v1",
//! Some(&params))`, read from each simulator's one reward table, `needle::reward::REWARDS`
//! and `surgery::reward::rewards(task)`). Names are `task:variant`; the tasks are `needle`
//! and `surgery`.

pub mod needle;
pub mod params;
pub mod surgery;

use std::path::Path;
use std::sync::Arc;

use crate::env::{
    ConstantPolicy, Env, EnvError, ImageInput, ObsMode, OuConfig, OuNoisePolicy, Policy,
    UniformRandomPolicy,
};
use crate::spec::EnvSpec;

use needle::{LevelSource, NeedleEnv, NeedleOptions};

/// Construction options for any registered environment.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvOptions {
    pub mode: ObsMode,
    /// Side of the square RGB camera, px (even, 16..=8192; default 224).
    pub image_size_px: u32,
    /// Cameras stacked into image observations (default mono; needle has only `rgb`, so it
    /// refuses the others in image and mixed mode).
    pub image_input: ImageInput,
    /// Reward function version (default `v1`).
    pub reward_version: String,
    /// Surgery: translation per unit action, mm (finite, positive; default 1).
    pub step_size_mm: f64,
    /// Surgery: wall-clock sleep per step, ms (default 0; the paper's simulator took 600).
    pub sim_latency_ms: u64,
    /// Surgery: wall-clock sleep per reset, ms (default 0; the paper's simulator took 1500).
    pub reset_latency_ms: u64,
}

impl Default for EnvOptions {
    fn default() -> Self {
        let n = NeedleOptions::default();
        Self {
            mode: n.mode,
            image_size_px: n.image_size_px,
            image_input: n.image_input,
            reward_version: n.reward_version,
            step_size_mm: 1.0,
            sim_latency_ms: 0,
            reset_latency_ms: 0,
        }
    }
}

/// One registry entry, for `hbl env list`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EnvEntry {
    pub name: &'static str,
    pub summary: &'static str,
}

/// Every environment name pattern the registry accepts.
pub const ENVIRONMENTS: &[EnvEntry] = &[
    EnvEntry {
        name: "needle:two-gates",
        summary: "Needle Master, the paper's fixed layout: two vertical gates in a light-tissue band",
    },
    EnvEntry {
        name: "needle:random",
        summary: "Needle Master, three random gates per episode (drawn from the episode seed)",
    },
    EnvEntry {
        name: "needle:file=PATH",
        summary: "Needle Master on a level file: hbl's JSON format or the original game's environment_N.txt",
    },
    EnvEntry {
        name: "surgery:reach",
        summary: "3D surgery (rapier3d): bring the held needle's tip within 2 mm of a random tissue target; 27 actions",
    },
    EnvEntry {
        name: "surgery:suture",
        summary: "3D surgery (rapier3d): pierce at the ingress target and exit through the egress 8 mm away; 81 actions",
    },
];

/// `options` with what makes environment `spec.name` produce the spec a dataset recorded: a
/// surgery dataset's translation range is its step size (`surgery::action_spec`), so live
/// environments beside its playback move as its episodes did. (Datasets recorded before the
/// range carried the step size say ±1 mm whatever it was.)
pub fn options_for_recorded(spec: &EnvSpec, options: EnvOptions) -> EnvOptions {
    match spec.action.dims.first() {
        Some(d) if spec.name.starts_with("surgery:") => EnvOptions {
            step_size_mm: d.high,
            ..options
        },
        _ => options,
    }
}

/// Every behaviour-policy name pattern `make_policy` accepts.
pub const POLICIES: &[EnvEntry] = &[
    EnvEntry {
        name: "random",
        summary: "uniform over all action indices",
    },
    EnvEntry {
        name: "straight",
        summary: "always the action nearest to zero (needle: no steering)",
    },
    EnvEntry {
        name: "constant=K",
        summary: "always action index K",
    },
    EnvEntry {
        name: "expert",
        summary: "scripted controller (needle: heading; surgery: reach and suture scripts)",
    },
    EnvEntry {
        name: "ou[:BASE][:theta=T,sigma=S]",
        summary: "quantized Ornstein-Uhlenbeck noise around BASE (default straight; theta 0.15, sigma 0.5)",
    },
    EnvEntry {
        name: "noisy-expert",
        summary: "ou:expert at the task's sigma (needle 0.2, surgery:reach 0.5, surgery:suture 0.1), so a recording holds successes to learn from; hbl record's default",
    },
];

/// The OU σ `noisy-expert` puts around the expert of the environment `env_name`: the largest of
/// 0.5 (the paper's), 0.2 and 0.1 whose recordings still pass the task in a fair share of the
/// episodes (40 episodes, seed 3: needle:two-gates 0% at 0.5, 28% at 0.2; needle:random 35%,
/// 75%; surgery:reach 92% at 0.5; surgery:suture 0% at 0.5, 12% at 0.2, 80% at 0.1).
pub fn noisy_expert_sigma(env_name: &str) -> f64 {
    if env_name == "surgery:suture" {
        0.1
    } else if env_name.starts_with("surgery:") {
        0.5
    } else {
        0.2
    }
}

fn known_envs() -> String {
    ENVIRONMENTS
        .iter()
        .map(|e| e.name)
        .collect::<Vec<_>>()
        .join(", ")
}

fn known_policies() -> String {
    POLICIES
        .iter()
        .map(|e| e.name)
        .collect::<Vec<_>>()
        .join(", ")
}

/// The level source a needle environment name designates.
fn needle_source(name: &str) -> Result<LevelSource, EnvError> {
    let unknown = || EnvError::UnknownEnv {
        name: name.into(),
        known: known_envs(),
    };
    let variant = name.strip_prefix("needle:").ok_or_else(unknown)?;
    match variant {
        "two-gates" => Ok(LevelSource::Fixed(Arc::new(needle::Level::two_gates()?))),
        "random" => Ok(LevelSource::Random(needle::RandomLevelConfig::default())),
        _ => match variant.strip_prefix("file=") {
            Some("") => Err(EnvError::InvalidOption(format!(
                "{name}: the file= form needs a path"
            ))),
            Some(path) => Ok(LevelSource::Fixed(Arc::new(needle::Level::load(
                Path::new(path),
            )?))),
            None => Err(unknown()),
        },
    }
}

/// Builds a registered environment with default options besides `mode`.
pub fn make_env(name: &str, mode: ObsMode) -> Result<Box<dyn Env>, EnvError> {
    make_env_with(
        name,
        &EnvOptions {
            mode,
            ..EnvOptions::default()
        },
    )
}

/// Builds a registered environment. Call `reset` before stepping it.
pub fn make_env_with(name: &str, options: &EnvOptions) -> Result<Box<dyn Env>, EnvError> {
    if name.starts_with("surgery:") {
        return Ok(Box::new(make_surgery_env(name, options)?));
    }
    let source = needle_source(name)?;
    let needle_options = NeedleOptions {
        mode: options.mode,
        image_size_px: options.image_size_px,
        image_input: options.image_input,
        reward_version: options.reward_version.clone(),
    };
    let env: Box<dyn Env> = Box::new(NeedleEnv::new(name, source, &needle_options)?);
    // Needle is fast; the latency options make it as slow as a real simulator for HBL
    // experiments (surgery sleeps inside its own step).
    if options.sim_latency_ms > 0 || options.reset_latency_ms > 0 {
        return Ok(Box::new(crate::env::Latency::new(
            env,
            options.sim_latency_ms,
            options.reset_latency_ms,
        )));
    }
    Ok(env)
}

/// The surgery options of registry options (the rest at their defaults).
pub fn surgery_options(options: &EnvOptions) -> surgery::SurgeryOptions {
    surgery::SurgeryOptions {
        mode: options.mode,
        image_size_px: options.image_size_px,
        image_input: options.image_input,
        reward_version: options.reward_version.clone(),
        step_mm: options.step_size_mm,
        sim_latency_ms: options.sim_latency_ms,
        reset_latency_ms: options.reset_latency_ms,
        ..surgery::SurgeryOptions::default()
    }
}

/// Builds a surgery environment by name, as its concrete type (for the auxiliary target and
/// other surgery-specific access).
pub fn make_surgery_env(name: &str, options: &EnvOptions) -> Result<surgery::SurgeryEnv, EnvError> {
    let task = surgery::Task::from_env_name(name).map_err(|_| EnvError::UnknownEnv {
        name: name.into(),
        known: known_envs(),
    })?;
    surgery::SurgeryEnv::new(task, &surgery_options(options))
}

/// Builds a needle environment by name, as its concrete type (for needle-specific access).
pub fn make_needle_env(name: &str, options: &EnvOptions) -> Result<NeedleEnv, EnvError> {
    let source = needle_source(name)?;
    let needle_options = NeedleOptions {
        mode: options.mode,
        image_size_px: options.image_size_px,
        image_input: options.image_input,
        reward_version: options.reward_version.clone(),
    };
    NeedleEnv::new(name, source, &needle_options)
}

fn parse_ou_params(text: &str, policy: &str) -> Result<OuConfig, EnvError> {
    let mut config = OuConfig::default();
    for part in text.split(',') {
        let bad = || {
            EnvError::InvalidOption(format!(
                "policy {policy:?}: cannot read OU parameter {part:?}"
            ))
        };
        let (key, value) = part.split_once('=').ok_or_else(bad)?;
        let value: f64 = value.trim().parse().map_err(|_| bad())?;
        match key.trim() {
            "theta" => config.theta = value,
            "sigma" => config.sigma = value,
            _ => return Err(bad()),
        }
    }
    config.validate()?;
    Ok(config)
}

/// Builds a behaviour policy for the environment registered as `env_name` with `spec`.
/// Policies are reset by the caller at each episode start (`Policy::reset(policy_seed)`).
pub fn make_policy(
    policy: &str,
    env_name: &str,
    spec: &EnvSpec,
) -> Result<Box<dyn Policy>, EnvError> {
    let unknown = || EnvError::UnknownPolicy {
        name: policy.into(),
        known: known_policies(),
    };
    if policy == "ou" || policy.starts_with("ou:") {
        let rest = policy
            .strip_prefix("ou")
            .unwrap_or_default()
            .trim_start_matches(':');
        // The last `:`-part holds parameters when it contains `=` and names no base.
        let (base, params) = match rest.rsplit_once(':') {
            Some((base, params)) if params.contains("theta=") || params.contains("sigma=") => {
                (base, Some(params))
            }
            _ if rest.contains("theta=") || rest.contains("sigma=") => ("", Some(rest)),
            _ => (rest, None),
        };
        let config = match params {
            Some(p) => parse_ou_params(p, policy)?,
            None => OuConfig::default(),
        };
        let base = if base.is_empty() { "straight" } else { base };
        if base == "ou" || base.starts_with("ou:") {
            return Err(EnvError::InvalidOption(format!(
                "policy {policy:?}: OU noise cannot wrap OU noise"
            )));
        }
        let base = make_policy(base, env_name, spec)?;
        return Ok(Box::new(OuNoisePolicy::new(base, &spec.action, config)?));
    }
    match policy {
        "noisy-expert" => {
            let sigma = noisy_expert_sigma(env_name);
            make_policy(&format!("ou:expert:sigma={sigma}"), env_name, spec)
        }
        "random" => Ok(Box::new(UniformRandomPolicy::new(&spec.action))),
        "straight" => Ok(Box::new(ConstantPolicy::neutral(&spec.action))),
        "expert" if env_name.starts_with("surgery:") => {
            let task = surgery::Task::from_env_name(env_name)?;
            Ok(Box::new(surgery::SurgeryExpert::new(
                task,
                &spec.action,
                surgery::SurgeryExpertConfig::default(),
            )))
        }
        "expert" => {
            let level = needle_source(env_name)?.template();
            Ok(Box::new(needle::NeedleExpert::new(
                level,
                &spec.action,
                needle::ExpertConfig::default(),
            )))
        }
        _ => match policy.strip_prefix("constant=") {
            Some(k) => {
                let index: u32 = k.parse().map_err(|_| {
                    EnvError::InvalidOption(format!(
                        "policy {policy:?}: {k:?} is not an action index"
                    ))
                })?;
                Ok(Box::new(ConstantPolicy::index(&spec.action, index)?))
            }
            None => Err(unknown()),
        },
    }
}

/// A reward version resolved for stored records, as `hbl reshape` uses it.
pub struct ResolvedReward {
    /// `task/version`, e.g. `needle/v1`.
    pub function: String,
    /// The parameters in force that differ from the function's defaults (`{}` for none).
    pub params: serde_json::Value,
    /// `reward(previous record, record, executed action)` over flat sim-state records.
    pub reward: params::BoundFlatReward,
}

impl std::fmt::Debug for ResolvedReward {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ResolvedReward")
            .field("function", &self.function)
            .field("params", &self.params)
            .finish()
    }
}

/// Resolves reward `version` of the task of `env_name`, with optional parameter overrides (a
/// JSON object; for needle `v1` the fields of `needle::reward::V1Params`, unknown keys being
/// errors). Without overrides the function is exactly the live environment's, so stored
/// episodes reproduce their live rewards bit for bit.
pub fn resolve_reward(
    env_name: &str,
    version: &str,
    params: Option<&serde_json::Value>,
) -> Result<ResolvedReward, EnvError> {
    let (function, (params, reward)) = match env_name.split(':').next().unwrap_or_default() {
        "surgery" => {
            let task = surgery::Task::from_env_name(env_name)?;
            (
                format!("{}/{version}", env_name.replace(':', "-")),
                surgery::reward::resolve(task, version, params)?,
            )
        }
        "needle" => (
            format!("needle/{version}"),
            needle::reward::resolve(version, params)?,
        ),
        _ => {
            return Err(EnvError::UnknownEnv {
                name: env_name.into(),
                known: known_envs(),
            });
        }
    };
    Ok(ResolvedReward {
        function,
        params,
        reward,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registry_parses_names_and_rejects_unknown_ones() {
        assert!(make_env("needle:two-gates", ObsMode::State).is_ok());
        assert!(make_env("needle:random", ObsMode::Image).is_ok());
        for bad in ["needle:three-gates", "cartpole", "", "needle:file="] {
            let err = make_env(bad, ObsMode::State)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(!err.is_empty(), "{bad:?} must fail");
        }
        let err = make_env("needle:file=/nonexistent/level.txt", ObsMode::State)
            .err()
            .map(|e| e.to_string());
        assert!(err.unwrap_or_default().contains("/nonexistent/level.txt"));
        let odd = EnvOptions {
            image_size_px: 85,
            ..EnvOptions::default()
        };
        assert!(make_env_with("needle:two-gates", &odd).is_err());
    }

    /// `noisy-expert` is `ou:expert` at the task's σ: the same policy, action for action.
    #[test]
    fn noisy_expert_is_ou_expert_at_the_tasks_sigma() {
        for (env, sigma) in [
            ("needle:two-gates", "0.2"),
            ("needle:random", "0.2"),
            ("surgery:reach", "0.5"),
            ("surgery:suture", "0.1"),
        ] {
            let mut e = make_env(env, ObsMode::State).unwrap();
            let spec = e.spec().clone();
            let mut noisy = make_policy("noisy-expert", env, &spec).unwrap();
            let mut ou = make_policy(&format!("ou:expert:sigma={sigma}"), env, &spec).unwrap();
            assert_eq!(noisy.name(), ou.name(), "{env}");
            noisy.reset(7);
            ou.reset(7);
            let obs = e.reset(3);
            for _ in 0..20 {
                assert_eq!(noisy.act(&obs), ou.act(&obs), "{env}");
            }
        }
    }

    #[test]
    fn policy_names_parse() {
        let spec = needle::env_spec("needle:two-gates");
        for ok in [
            "random",
            "straight",
            "expert",
            "constant=3",
            "ou",
            "ou:expert",
            "ou:random:sigma=0.2",
            "ou:theta=0.3",
            "noisy-expert",
        ] {
            assert!(make_policy(ok, "needle:two-gates", &spec).is_ok(), "{ok}");
        }
        for bad in [
            "greedy",
            "constant=51",
            "ou:expert:sigma=-1",
            "ou:ou",
            "ou:expert:gamma=1",
        ] {
            assert!(
                make_policy(bad, "needle:two-gates", &spec).is_err(),
                "{bad}"
            );
        }
        assert!(make_policy("ou:expert:theta=0.2,sigma=0.3", "needle:two-gates", &spec).is_ok());
    }

    #[test]
    fn reward_registry() {
        let resolved = resolve_reward("needle:two-gates", "v1", None).expect("v1");
        assert_eq!(
            (resolved.function.as_str(), &resolved.params),
            ("needle/v1", &serde_json::json!({}))
        );
        assert!(resolve_reward("reach:x", "v1", None).is_err());
        assert!(
            resolve_reward("needle:random", "v1", Some(&serde_json::json!({"nope": 1}))).is_err()
        );
        assert!(resolve_reward("needle:random", "v7", None).is_err());
        assert!(resolve_reward("needle:random", "v2", None).is_ok());
    }
}
