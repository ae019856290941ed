#!/usr/bin/env bash
# The test command of the README (and of CI): installs what is missing (scripts/setup.sh: the
# system packages, the virtualenv .venv with the Python test clients, hbl's Python package),
# then runs every Rust test in release mode (numeric code crawls in a debug build, and one
# profile builds once) and then pytest on python/tests in .venv, which drives the
# target/release/hbl that cargo test built. Arguments go to cargo test. Any failure fails the
# run, pytest's exit 5 (it collected no test) included.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo test --release --locked "$@"
status=0
.venv/bin/python -m pytest python/tests -q -p no:cacheprovider || status=$?
if [ "$status" -eq 5 ]; then
  echo "test: pytest collected no test in python/tests" >&2
fi
exit "$status"
