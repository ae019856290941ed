#!/usr/bin/env bash
# The main job of the README on a built-in default: installs the system packages that are
# missing (scripts/setup.sh --system: the demo needs no Python), builds hbl and runs `hbl demo`
# (curriculum Hybrid Batch Learning on Needle Master: a state learner's recorded episodes,
# verified and reshaped, teach an image network; then a state network on the same data).
# The binary's build resolves its dependencies as the test build does (Cargo.toml pins the
# features the tests' dev-dependencies change, tests/it/build.rs checks it), so
# `scripts/test.sh` afterwards compiles only the tests and the Python package, no dependency
# again.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --system
echo "demo: building hbl (the first build compiles its dependencies: about 11 minutes on two cores; then seconds)" >&2
cargo build --release --locked
exec ./target/release/hbl demo "$@"
