//! The `hbl` Python package (`python/`, built and installed by `scripts/setup.sh`) against
//! the real clients: Gymnasium's `check_env` on every built-in environment and observation
//! mode, a Python loop against `hbl env run --json` on the same seed, and `hbl.Dataset` read
//! with pyarrow against the store's files and hbl's own frame decoder. The scripts live in
//! `python/tests/`; each test fails, never skips, when python3, gymnasium, pyarrow or the
//! package is missing, and when the installed package is older than the sources. One more
//! test keeps the package's build sharing the test build's compiled dependencies (CI builds
//! both).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use crate::common::{copy_dir, hbl, python_with, repo_root};

const CHECK_ENVS: &str = include_str!("../../python/tests/check_envs.py");
const CHECK_CLI: &str = include_str!("../../python/tests/check_cli.py");
const CHECK_DATASET: &str = include_str!("../../python/tests/check_dataset.py");

/// The other tests exercise the installed package: it must be the one these sources build
/// (scripts/setup.sh, which scripts/test.sh runs first, rebuilds it after any edit).
#[test]
fn installed_package_is_built_from_these_sources() {
    let out = std::process::Command::new("bash")
        .arg(repo_root().join("scripts/python-package.sh"))
        .arg("--check")
        .output()
        .expect("run bash");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn every_environment_and_mode_passes_check_env() {
    let out = python_with(&[], CHECK_ENVS, &["32"]);
    for env in [
        "needle:two-gates",
        "needle:random",
        "surgery:reach",
        "surgery:suture",
    ] {
        for mode in ["state", "image", "mixed"] {
            let line = format!("check_env ok: {env} obs={mode} cameras=mono");
            assert!(out.contains(&line), "no {line:?} in:\n{out}");
        }
    }
    assert!(out.contains("14 environments checked"), "{out}");
}

/// Runs `hbl env run --json` and the Python replay of its actions on the same seed.
fn python_equals_cli(env: &str, policy: &str, seed: u64, mode: &str, size: u32, episodes: u32) {
    let (seed, size, episodes) = (seed.to_string(), size.to_string(), episodes.to_string());
    let (code, stdout, stderr) = hbl(&[
        "env",
        "run",
        "--env",
        env,
        "--policy",
        policy,
        "--seed",
        &seed,
        "--mode",
        mode,
        "--size",
        &size,
        "--episodes",
        &episodes,
        "--json",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let tmp = tempfile::tempdir().unwrap();
    let lines = tmp.path().join("cli.jsonl");
    std::fs::write(&lines, &stdout).unwrap();
    let steps = stdout.lines().filter(|l| l.contains("\"step\"")).count();
    assert!(steps > 0, "{stdout}");
    let out = python_with(
        &[],
        CHECK_CLI,
        &[lines.to_str().unwrap(), env, &seed, mode, &size],
    );
    let want = format!("{steps} steps of {episodes} episodes equal the CLI's");
    assert!(out.contains(&want), "{want:?} not in {out}");
}

#[test]
fn python_loop_equals_env_run_on_the_same_seed() {
    python_equals_cli("needle:two-gates", "expert", 5, "state", 64, 2);
    python_equals_cli("needle:random", "random", 9, "image", 32, 3);
    python_equals_cli("surgery:reach", "expert", 3, "mixed", 32, 1);
    python_equals_cli("surgery:suture", "random", 1, "state", 32, 1);
}

#[test]
fn dataset_reads_equal_the_store_loose_and_compacted() {
    let tmp = tempfile::tempdir().unwrap();
    let loose = tmp.path().join("loose");
    let loose_s = loose.to_str().unwrap();
    let (code, _, stderr) = hbl(&[
        "record",
        "--env",
        "needle:two-gates",
        "--policy",
        "random",
        "--episodes",
        "2",
        "--cameras",
        "mono",
        "--size",
        "32",
        "--out",
        loose_s,
        "-q",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let compacted = tmp.path().join("compacted");
    copy_dir(&loose, &compacted);
    let (code, _, stderr) = hbl(&["store", "compact", compacted.to_str().unwrap(), "-q"]);
    assert_eq!(code, 0, "{stderr}");
    let depth_dir = tmp.path().join("depth");
    let (code, _, stderr) = hbl(&[
        "record",
        "--env",
        "surgery:reach",
        "--policy",
        "random",
        "--episodes",
        "1",
        "--cameras",
        "mono,depth",
        "--size",
        "32",
        "--out",
        depth_dir.to_str().unwrap(),
        "-q",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let frames = tmp.path().join("frames.bin");
    let depth = tmp.path().join("depth.bin");
    let args = [
        loose_s,
        compacted.to_str().unwrap(),
        frames.to_str().unwrap(),
        depth_dir.to_str().unwrap(),
        depth.to_str().unwrap(),
    ];
    let out = python_with(&[], CHECK_DATASET, &args);
    assert!(
        out.contains("2 episodes read equal to the store, loose and compacted"),
        "{out}"
    );
    assert_eq!(
        std::fs::read(&frames).unwrap(),
        rust_frames(&loose, 0, "rgb")
    );
    assert_eq!(
        std::fs::read(&depth).unwrap(),
        rust_depth(&depth_dir, 0, "depth")
    );
}

/// Every depth frame (mm) of one camera of one episode, decoded by hbl in Rust, as native
/// bytes.
fn rust_depth(dir: &Path, episode: u64, camera: &str) -> Vec<u8> {
    let ds = hbl::store::Dataset::open(dir).unwrap();
    let mut reader = ds.frames(episode, camera).unwrap();
    let spec = reader.camera().spec.clone();
    let mut frame = vec![0f32; spec.width_px as usize * spec.height_px as usize];
    let mut all = Vec::new();
    while reader.next_depth(&mut frame).unwrap() {
        all.extend(frame.iter().flat_map(|v| v.to_ne_bytes()));
    }
    assert_eq!(all.len(), reader.len() * frame.len() * 4);
    all
}

/// Every frame of one camera of one episode, decoded by hbl's reader in Rust.
fn rust_frames(dir: &Path, episode: u64, camera: &str) -> Vec<u8> {
    let ds = hbl::store::Dataset::open(dir).unwrap();
    let mut reader = ds.frames(episode, camera).unwrap();
    let spec = reader.camera().spec.clone();
    let mut frame = vec![0u8; spec.frame_bytes()];
    let mut all = Vec::new();
    while reader.next_rgb(&mut frame).unwrap() {
        all.extend_from_slice(&frame);
    }
    assert_eq!(all.len(), reader.len() * frame.len());
    all
}

/// The feature sets of every crate `cargo tree` resolves for `args`, by crate (a crate built
/// both for build scripts or proc macros and for the target may have two).
fn resolved_features(args: &[&str]) -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .current_dir(repo_root())
        .args([
            "tree",
            "--locked",
            "--offline",
            "--prefix",
            "none",
            "--no-dedupe",
        ])
        .args(["--format", "{p}|{f}"])
        .args(args)
        .output()
        .expect("run cargo tree");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut map: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (krate, features) in String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_once('|'))
    {
        let krate = krate.trim_end_matches(" (*)").to_string();
        map.entry(krate).or_default().insert(features.to_string());
    }
    map
}

/// `scripts/setup.sh` builds the package before `cargo test` runs: both builds compile the
/// hbl library and its dependency tree once only if every crate they share resolves with the
/// same features (python/Cargo.toml pins those the test build's dev-dependencies change):
/// every feature set the package's build needs of a shared crate is one the test build has.
#[test]
fn python_crate_resolves_shared_crates_like_the_test_build() {
    let test_build = resolved_features(&["-p", "hbl", "-e", "normal,build,dev"]);
    let python = resolved_features(&["-p", "hbl-py", "-e", "normal,build"]);
    let mut differ = Vec::new();
    for (krate, sets) in &python {
        let Some(test_sets) = test_build.get(krate) else {
            continue;
        };
        for features in sets.difference(test_sets) {
            differ.push(format!(
                "{krate}: hbl-py needs [{features}], the test build has {test_sets:?}"
            ));
        }
    }
    let shared = python
        .keys()
        .filter(|k| test_build.contains_key(*k))
        .count();
    assert!(shared > 100, "only {shared} shared crates: {python:?}");
    assert!(
        differ.is_empty(),
        "pin these features in python/Cargo.toml:\n{}",
        differ.join("\n")
    );
}
