#!/usr/bin/env bash
# The main job of the README on a built-in default: installs what is missing, builds hbl and
# runs `hbl demo` (records a small Needle Master dataset, verifies it and summarises it).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release --locked --bin hbl
exec ./target/release/hbl demo "$@"
