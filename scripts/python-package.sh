#!/usr/bin/env bash
# Builds hbl's Python package (python/: the crate hbl-py and the package hbl) with maturin into
# target/python-wheel and installs it with pip for python3, whenever anything it is built from
# changed since the last install, or it does not import; quiet when it is up to date. What it
# is built from: the Rust and Python sources, the level file src/ includes, the manifests, the
# lock file and the interpreter, hashed into target/python-wheel/installed.sha256. So the
# Python tests of `cargo test` exercise the sources as they are after an edit of src/; the
# rebuild compiles what cargo test compiles next anyway (both share one build of the hbl
# library). scripts/setup.sh runs it; `--check` only says whether the installed package is
# up to date (exit 0) or not (exit 1, naming the fix), for tests/it/python.rs.
set -euo pipefail
cd "$(dirname "$0")/.."

wheel_dir=target/python-wheel
stamp="$wheel_dir/installed.sha256"
inputs=$({
  find src python/src python/hbl -type f \( -name '*.rs' -o -name '*.py' \) -print0 | sort -z |
    xargs -0 sha256sum
  sha256sum Cargo.toml Cargo.lock python/Cargo.toml python/pyproject.toml datasets/levels/two-gates.json
  python3 -c 'import sys; print(sys.executable, sys.version)'
} | sha256sum | cut -d' ' -f1)

if [ "$(cat "$stamp" 2>/dev/null)" = "$inputs" ] && python3 -c 'import hbl._hbl' >/dev/null 2>&1; then
  exit 0
fi
if [ "${1:-}" = "--check" ]; then
  echo "the installed python package hbl is missing or older than python/ and src/: run scripts/setup.sh (or scripts/python-package.sh)" >&2
  exit 1
fi

pip_install() {
  python3 -m pip install -q --disable-pip-version-check "$@" >/dev/null 2>&1 ||
    python3 -m pip install -q --disable-pip-version-check --user --break-system-packages "$@" >/dev/null
}

echo "setup: building and installing the python package hbl (python/, maturin --release; the first build compiles hbl and its dependencies: about 12 minutes on two cores)" >&2
rm -rf "$wheel_dir"
mkdir -p "$wheel_dir"
# --auditwheel skip: a wheel for this machine, linking its FFmpeg, not one to publish.
if ! python3 -m maturin build --release --locked -m python/Cargo.toml -o "$wheel_dir" \
    --auditwheel skip >"$wheel_dir/build.log" 2>&1; then
  tail -n 40 "$wheel_dir/build.log" >&2
  echo "setup: building the python package failed (log: $wheel_dir/build.log)" >&2
  exit 2
fi
wheels=("$wheel_dir"/hbl-*.whl)
pip_install --no-deps --force-reinstall "${wheels[0]}"
if ! python3 -c 'import hbl._hbl'; then
  echo "setup: the installed python package hbl does not import" >&2
  exit 2
fi
echo "$inputs" >"$stamp"
