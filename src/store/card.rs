//! The dataset card: `README.md` at a dataset's root, written from the manifest and the episode
//! table — environment and version, policies, seeds, counts, reward versions with mean returns,
//! cameras and codecs, a license field, and the command lines that made the dataset.
//!
//! `record`, `reshape` and `merge` call [`write_card`] when they finish, so the card follows the
//! data. It is not part of the format: no commit record lists it and `verify` does not look at
//! the dataset root, so a missing or edited card never makes a dataset invalid. A `license:`
//! line a person edited in the front matter is kept when the card is rewritten.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::error::Result;
use super::manifest;
use super::reader::Dataset;

pub const CARD_FILE: &str = "README.md";
const DEFAULT_LICENSE: &str = "unspecified";

/// Writes (atomically replaces) `dir/README.md` from the dataset's current state.
pub fn write_card(dir: &Path) -> Result<PathBuf> {
    let ds = Dataset::open(dir)?;
    let path = dir.join(CARD_FILE);
    let license = std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| existing_license(&t))
        .unwrap_or_else(|| DEFAULT_LICENSE.to_string());
    let text = render(&ds, &license);
    manifest::write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

fn existing_license(text: &str) -> Option<String> {
    let body = text.strip_prefix("---\n")?;
    let front = &body[..body.find("\n---")?];
    front
        .lines()
        .find_map(|l| l.strip_prefix("license:").map(|v| v.trim().to_string()))
        .filter(|v| !v.is_empty())
}

fn seeds_text(seeds: &[u64]) -> String {
    if seeds.is_empty() {
        return "-".into();
    }
    let mut sorted = seeds.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() <= 12 {
        sorted
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", ")
    } else {
        format!(
            "{} distinct, {} … {}",
            sorted.len(),
            sorted[0],
            sorted[sorted.len() - 1]
        )
    }
}

/// The card's text, section by section (writing into a `String` cannot fail, so the
/// `fmt::Result`s are dropped).
fn render(ds: &Dataset, license: &str) -> String {
    let mut s = String::new();
    front_matter(&mut s, ds.manifest(), license);
    environment(&mut s, ds.manifest());
    contents(&mut s, ds);
    rewards(&mut s, ds);
    cameras(&mut s, ds.manifest());
    provenance(&mut s, ds.manifest());
    s
}

/// The YAML front matter, the title and the paragraph on what the directory is.
fn front_matter(s: &mut String, m: &manifest::Manifest, license: &str) {
    let _ = writeln!(s, "---");
    let _ = writeln!(s, "license: {license}");
    let _ = writeln!(s, "tags: [hbl, reinforcement-learning, surgical-robotics]");
    let _ = writeln!(s, "hbl_format_version: {}", m.format_version);
    let _ = writeln!(s, "dataset_id: {}", m.dataset_id);
    let _ = writeln!(s, "---");
    let _ = writeln!(s);
    let _ = writeln!(s, "# {} — hbl dataset", m.env.name);
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "An hbl episode store (format v{}): per-step Parquet tables, one video per camera and",
        m.format_version
    );
    let _ = writeln!(
        s,
        "episode, checksummed commit records. Open it with `hbl store info .`, check it with"
    );
    let _ = writeln!(
        s,
        "`hbl store verify .`; this card is rewritten by `hbl record`, `hbl reshape`, `hbl store merge` and `hbl store compact`."
    );
}

/// `## Environment`: name, spaces, control period and simulator state.
fn environment(s: &mut String, m: &manifest::Manifest) {
    let env = &m.env;
    let _ = writeln!(s);
    let _ = writeln!(s, "## Environment");
    let _ = writeln!(s);
    let _ = writeln!(s, "- name: `{}`, version {}", env.name, env.version);
    let _ = writeln!(
        s,
        "- state: {} floats{}",
        env.state_dim,
        if env.state_names.is_empty() {
            String::new()
        } else {
            format!(" ({})", env.state_names.join(", "))
        }
    );
    let _ = writeln!(
        s,
        "- action: {} ({} discrete actions)",
        env.action
            .dims
            .iter()
            .map(|d| format!("{}[{} bins, {}..{}]", d.name, d.bins, d.low, d.high))
            .collect::<Vec<_>>()
            .join(" x "),
        env.action.n_actions()
    );
    let _ = writeln!(
        s,
        "- control period: {} ns ({} fps), time limit {} steps",
        env.control_period_ns,
        fps_text(m.fps),
        env.max_steps
    );
    let _ = writeln!(
        s,
        "- simulator state: {}",
        if env.sim_state_fields.is_empty() {
            "none".to_string()
        } else {
            env.sim_state_fields
                .iter()
                .map(|f| {
                    format!(
                        "{} ({:?}{})",
                        f.name,
                        f.dtype,
                        if f.len > 1 {
                            format!(" x {}", f.len)
                        } else {
                            String::new()
                        }
                    )
                })
                .collect::<Vec<_>>()
                .join(", ")
        }
    );
    if m.shard.count > 1 {
        let _ = writeln!(s, "- shard: {}/{}", m.shard.index, m.shard.count);
    }
}

/// `## Contents`: episode and step counts, bytes, policies, seeds and the episode-id range.
fn contents(s: &mut String, ds: &Dataset) {
    let eps = ds.episodes();
    let steps = ds.total_steps();
    let successes = eps.iter().filter(|e| e.success).count();
    let terminated = eps.iter().filter(|e| e.terminated).count();
    let truncated = eps.iter().filter(|e| e.truncated).count();
    let bytes: u64 = ds.stored_bytes().unwrap_or_else(|_| {
        eps.iter()
            .flat_map(|e| e.files.iter())
            .map(|f| f.size_bytes)
            .sum()
    });
    let mut policies: BTreeMap<&str, usize> = BTreeMap::new();
    for e in eps {
        *policies.entry(e.policy.as_str()).or_default() += 1;
    }
    let seeds: Vec<u64> = eps.iter().map(|e| e.seed).collect();
    let _ = writeln!(s);
    let _ = writeln!(s, "## Contents");
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "- episodes: {} ({} terminated, {} truncated, {} successful)",
        eps.len(),
        terminated,
        truncated,
        successes
    );
    let _ = writeln!(s, "- steps: {steps}; bytes: {bytes}");
    let _ = writeln!(
        s,
        "- policies: {}",
        if policies.is_empty() {
            "-".to_string()
        } else {
            policies
                .iter()
                .map(|(p, n)| format!("`{p}` ({n})"))
                .collect::<Vec<_>>()
                .join(", ")
        }
    );
    let _ = writeln!(s, "- seeds: {}", seeds_text(&seeds));
    if let (Some(first), Some(last)) = (eps.first(), eps.last()) {
        let _ = writeln!(
            s,
            "- episode ids: {} … {}",
            first.episode_id, last.episode_id
        );
    }
}

/// `## Reward versions`: one table row per version with its episodes and mean return.
fn rewards(s: &mut String, ds: &Dataset) {
    let m = ds.manifest();
    let eps = ds.episodes();
    let _ = writeln!(s);
    let _ = writeln!(s, "## Reward versions");
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "| name | function | parameters | episodes | mean return |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|");
    for v in &m.reward_versions {
        let returns: Vec<f64> = eps
            .iter()
            .filter_map(|e| e.returns.get(&v.name).copied())
            .collect();
        let mean = if returns.is_empty() {
            "-".to_string()
        } else {
            format!("{:.4}", returns.iter().sum::<f64>() / returns.len() as f64)
        };
        let live = if v.name == m.live_reward {
            " (live)"
        } else {
            ""
        };
        let _ = writeln!(
            s,
            "| `{}`{live} | `{}` | `{}` | {} | {mean} |",
            v.name,
            v.function,
            v.params,
            returns.len()
        );
    }
}

/// `## Cameras`: kind, size and codec of each camera.
fn cameras(s: &mut String, m: &manifest::Manifest) {
    let _ = writeln!(s);
    let _ = writeln!(s, "## Cameras");
    let _ = writeln!(s);
    if m.cameras.is_empty() {
        let _ = writeln!(s, "none");
    }
    for c in &m.cameras {
        let _ = writeln!(
            s,
            "- `{}`: {:?} {}x{}, {}",
            c.spec.name,
            c.spec.kind,
            c.spec.width_px,
            c.spec.height_px,
            c.profile.summary()
        );
    }
}

/// `## How it was made`: the command line of every run that wrote the dataset.
fn provenance(s: &mut String, m: &manifest::Manifest) {
    let _ = writeln!(s);
    let _ = writeln!(s, "## How it was made");
    let _ = writeln!(s);
    for p in &m.provenance {
        let _ = writeln!(
            s,
            "- hbl {} at unix {}: `{}`",
            p.hbl_version,
            p.time_unix_s,
            p.command_line.join(" ")
        );
    }
}

fn fps_text(fps: (u32, u32)) -> String {
    if fps.1 == 1 {
        fps.0.to_string()
    } else {
        format!("{}/{}", fps.0, fps.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_edited_license_is_kept() {
        let text = "---\nlicense: cc-by-4.0\ntags: []\n---\n# x\n";
        assert_eq!(existing_license(text), Some("cc-by-4.0".into()));
        assert_eq!(existing_license("# no front matter"), None);
    }
}
