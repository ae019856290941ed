#!/usr/bin/env bash
# Steps per second of hbl.make_vec (state mode, 256 envs; image mode, 64 px, 64 envs) against
# Gymnasium's SyncVectorEnv over hbl.make on the same environments, in one run, each measured
# at least 3 times (python/bench/vec.py; its options pass through, e.g. --seconds 5).
# EnvPool (C++) is a reference point on CartPole only, as it cannot run hbl's environments:
# this script tries `pip install envpool` into .venv first (a wheel exists for CPython 3.11 on
# x86-64 Linux; it brings matplotlib and MuJoCo assets, ~900 MB) and says why when that fails.
# Needs scripts/setup.sh first (the venv and the package).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/python-package.sh
if ! .venv/bin/python -c 'import envpool' >/dev/null 2>&1; then
  echo "bench: installing envpool into .venv (a reference point only)" >&2
  if ! log=$(.venv/bin/python -m pip install -q --disable-pip-version-check envpool 2>&1); then
    echo "bench: pip install envpool failed, so EnvPool is not measured:" >&2
    echo "$log" | tail -n 5 >&2
  fi
fi
exec .venv/bin/python python/bench/vec.py "$@"
