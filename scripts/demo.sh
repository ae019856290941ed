#!/usr/bin/env bash
# The main job of the README on a built-in default: installs what is missing, builds hbl and
# runs `hbl demo` (curriculum Hybrid Batch Learning on Needle Master: a state learner's
# recorded episodes, verified and reshaped, teach an image network; then a state network on
# the same data). hbl is built by the test command's build (`cargo test --no-run` builds the
# binary too), so `scripts/test.sh` afterwards compiles nothing again: `cargo build --bin hbl`
# resolves other features of the dependencies than the test build and would rebuild them.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
echo "demo: building hbl (after the set-up built the library for the Python package, about a minute and a half)" >&2
cargo test --release --locked --no-run
exec ./target/release/hbl demo "$@"
