//! One build of the dependencies serves every build of this repository: the test build
//! (`cargo test --release`), the binary's (`cargo build --release --bin hbl`, what
//! `scripts/demo.sh` runs) and the Python package's (maturin, which `scripts/setup.sh` runs)
//! compile a crate they share once only if it resolves with the same features in each.
//! `cargo test` unifies its dev-dependencies' features (proptest, tempfile) into shared
//! crates, so `Cargo.toml` and `python/Cargo.toml` pin those features; these tests read the
//! resolutions with `cargo tree` and name any crate that would be compiled twice.

use std::collections::{BTreeMap, BTreeSet};

use crate::common::repo_root;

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

/// Every feature set that the build `args` resolves for a crate the test build also compiles
/// must be one the test build has; `pin_in` names the manifest where a missing one goes.
fn assert_resolves_like_the_test_build(args: &[&str], pin_in: &str) {
    let test_build = resolved_features(&["-p", "hbl", "-e", "normal,build,dev"]);
    let other = resolved_features(args);
    let mut differ = Vec::new();
    for (krate, sets) in &other {
        let Some(test_sets) = test_build.get(krate) else {
            continue;
        };
        for features in sets.difference(test_sets) {
            differ.push(format!(
                "{krate}: {args:?} needs [{features}], the test build has {test_sets:?}"
            ));
        }
    }
    let shared = other.keys().filter(|k| test_build.contains_key(*k)).count();
    assert!(shared > 100, "only {shared} shared crates: {other:?}");
    assert!(
        differ.is_empty(),
        "pin these features in {pin_in}:\n{}",
        differ.join("\n")
    );
}

/// `scripts/setup.sh` builds the Python package before `cargo test` runs.
#[test]
fn python_crate_resolves_shared_crates_like_the_test_build() {
    assert_resolves_like_the_test_build(
        &["-p", "hbl-py", "-e", "normal,build"],
        "python/Cargo.toml",
    );
}

/// `scripts/demo.sh` builds the binary; `scripts/test.sh` afterwards must compile only the
/// test targets.
#[test]
fn binary_resolves_shared_crates_like_the_test_build() {
    assert_resolves_like_the_test_build(&["-p", "hbl", "-e", "normal,build"], "Cargo.toml");
}
