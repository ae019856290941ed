#!/usr/bin/env bash
# Reading a dataset from Python: hbl.Dataset's steps (steps/s) against pyarrow reading the same
# Parquet files, and its frames (frames/s) against PyAV and OpenCV decoding the same videos, in
# one run, each measured at least 3 times (python/bench/dataset.py; its options pass through,
# e.g. --data DIR or --episodes 500). PyAV and OpenCV are benchmark peers only: this script
# tries `pip install av opencv-python-headless` into .venv first and says why when that fails
# (the benchmark then reports the peer as not measured). Needs scripts/setup.sh first and a
# built target/release/hbl (cargo build --release).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/python-package.sh
for module in av cv2; do
  if ! .venv/bin/python -c "import $module" >/dev/null 2>&1; then
    package=$([ "$module" = av ] && echo av || echo opencv-python-headless)
    echo "bench: installing $package into .venv (a benchmark peer only)" >&2
    if ! log=$(.venv/bin/python -m pip install -q --disable-pip-version-check "$package" 2>&1); then
      echo "bench: pip install $package failed, so it is not measured:" >&2
      echo "$log" | tail -n 5 >&2
    fi
  fi
done
exec .venv/bin/python python/bench/dataset.py "$@"
