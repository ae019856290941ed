#!/usr/bin/env bash
# Builds hbl's Python package (python/: the crate hbl-py and the package hbl) with maturin into
# target/python-wheel and installs it with pip into the project's virtualenv .venv (which
# scripts/setup.sh creates), whenever anything it is built from changed since the last
# install, or it does not import; quiet when it is up to date. What it is built from: the Rust
# and Python sources, the level file src/ includes, the manifests, the lock file and the
# venv's interpreter, hashed into target/python-wheel/installed.sha256. So the Python tests
# (pytest on python/tests, and tests/it/python.rs) exercise the sources as they are after an
# edit of src/; the rebuild compiles what cargo test compiles next anyway (both share one
# build of the hbl library). scripts/setup.sh runs it; `--check` only says whether the
# installed package is up to date (exit 0) or not (exit 1, naming the fix), for
# tests/it/python.rs and python/tests/conftest.py.
set -euo pipefail
cd "$(dirname "$0")/.."

python=.venv/bin/python
wheel_dir=target/python-wheel
stamp="$wheel_dir/installed.sha256"
inputs=$({
  find src python/src python/hbl -type f \( -name '*.rs' -o -name '*.py' \) -print0 | sort -z |
    xargs -0 sha256sum
  sha256sum Cargo.toml Cargo.lock python/Cargo.toml python/pyproject.toml datasets/levels/two-gates.json
  "$python" -c 'import sys; print(sys.executable, sys.version)' 2>/dev/null || echo "no venv"
} | sha256sum | cut -d' ' -f1)

if [ "$(cat "$stamp" 2>/dev/null)" = "$inputs" ] && "$python" -c 'import hbl._hbl' >/dev/null 2>&1; then
  exit 0
fi
if [ "${1:-}" = "--check" ]; then
  echo "the python package hbl in .venv is missing or older than python/ and src/: run scripts/setup.sh (or scripts/python-package.sh)" >&2
  exit 1
fi
if [ ! -x "$python" ]; then
  echo "setup: no virtualenv at .venv: run scripts/setup.sh, which makes it" >&2
  exit 2
fi

echo "setup: building the python package hbl (python/, maturin --release) and installing it into .venv (a first build compiles hbl and its dependencies, about 11 minutes on two cores, unless scripts/demo.sh built them already)" >&2
rm -rf "$wheel_dir"
mkdir -p "$wheel_dir"
# --auditwheel skip: a wheel for this machine, linking its FFmpeg, not one to publish.
"$python" -m maturin build --release --locked -m python/Cargo.toml -o "$wheel_dir" \
  -i "$python" --auditwheel skip >"$wheel_dir/build.log" 2>&1 &
build_pid=$!
# A line a minute while it builds, naming the crate cargo is at, so a long first build is
# not taken for a hang.
started=$SECONDS
next_report_s=60
while kill -0 "$build_pid" 2>/dev/null; do
  sleep 2
  if ((SECONDS - started >= next_report_s)); then
    at=$({ grep -a 'Compiling' "$wheel_dir/build.log" || true; } | tail -n 1 | sed 's/^ *//')
    echo "setup: still building the python package ($((next_report_s / 60)) min): ${at:-resolving}" >&2
    next_report_s=$((next_report_s + 60))
  fi
done
if ! wait "$build_pid"; then
  tail -n 40 "$wheel_dir/build.log" >&2
  echo "setup: building the python package failed (log: $wheel_dir/build.log)" >&2
  exit 2
fi
wheels=("$wheel_dir"/hbl-*.whl)
"$python" -m pip install -q --disable-pip-version-check --no-deps --force-reinstall "${wheels[0]}" >/dev/null
if ! "$python" -c 'import hbl._hbl'; then
  echo "setup: the python package hbl installed in .venv does not import" >&2
  exit 2
fi
echo "$inputs" >"$stamp"
