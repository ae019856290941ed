#!/usr/bin/env bash
# The main job of the README on a built-in default: installs the system packages that are
# missing (scripts/setup.sh --system: the demo needs no Python), builds hbl and runs `hbl demo`
# (curriculum Hybrid Batch Learning on Needle Master: a state learner's recorded episodes,
# verified and reshaped, teach an image network; then a state network on the same data).
# hbl is built by the test command's build (`cargo test --no-run` builds the binary too), so
# `scripts/test.sh` afterwards compiles no dependency again: `cargo build --bin hbl` resolves
# other features of the dependencies than the test build and would rebuild them.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --system
echo "demo: building hbl and its tests (the first build compiles its dependencies: about 10 minutes on two cores; then seconds)" >&2
cargo test --release --locked --no-run
exec ./target/release/hbl demo "$@"
