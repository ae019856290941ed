#!/usr/bin/env bash
# The test command of the README (and of CI): installs what is missing, then runs every test
# in release mode (numeric code crawls in a debug build, and one profile builds once).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo test --release --locked "$@"
