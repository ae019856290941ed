#!/usr/bin/env bash
# Installs the system packages hbl needs to build and test on Debian 12: a C toolchain (the
# linker, mimalloc's C sources), FFmpeg's dev libraries (ffmpeg-next links them), libzstd-dev
# (Parquet's and MCAP's zstd links it), clang/libclang (bindgen), pkg-config, the ffmpeg CLI
# (ffprobe is a test client) and python3 with venv and pip. Then the project's test virtualenv,
# .venv in the repository (python3 -m venv), with the Python test clients: pyarrow, mcap (MCAP
# reader), mcap-protobuf-support (decodes foxglove.CompressedVideo), minari 0.5 with its arrow
# and create extras (gymnasium, jax for DataCollector) plus pillow, which its Arrow storage
# imports but its extras do not list; numpy and gymnasium (which minari brings already) for
# hbl's own Python package, maturin, which builds it, pytest, which runs python/tests, and
# DuckDB and Polars, which read a dataset's Parquet files with SQL, and Ray, on whose local
# cluster hbl.ray's fan-out of `hbl record` is tested, and moto's S3 server (moto_server), which
# the s3:// tests start on the loopback interface (boto3, which it brings, is their S3 client).
# Every test that runs Python
# runs .venv/bin/python. LeRobot itself is not installed: it needs torch, whose PyPI wheels pull
# ~3 GB of CUDA packages. Last, it builds hbl's Python package (python/) and installs it into
# .venv (scripts/python-package.sh).
# With --system it stops after the system packages and the check for cargo: that is all that
# `hbl demo` needs (scripts/demo.sh), so a first demo does not wait for the Python clients
# and the Python package's build; scripts/test.sh runs the whole set-up.
# Idempotent and quiet when everything is present and the package is up to date.
set -euo pipefail
cd "$(dirname "$0")/.."

system_only=false
case "${1-}" in
  "") ;;
  --system) system_only=true ;;
  *) echo "setup: unknown argument '$1' (the only one is --system)" >&2; exit 2 ;;
esac

apt_pkgs=(gcc libc6-dev pkg-config clang libclang-dev libavcodec-dev libavformat-dev libavutil-dev
          libswscale-dev libswresample-dev libzstd-dev ffmpeg procps python3 python3-pip python3-venv)
# module=package where the import name differs from the PyPI name.
py_mods=(pyarrow mcap mcap_protobuf=mcap-protobuf-support "minari=minari[arrow,create]==0.5.*"
         PIL=pillow "jax=jax[cpu]" numpy gymnasium "maturin=maturin>=1.16,<2" pytest duckdb polars
         "ray=ray==2.61.*" "moto=moto[server]==5.2.*")

# python3 may come from pyenv rather than Debian: any python3 on PATH that makes virtualenvs
# with pip (venv and ensurepip) will do.
have_python=false
if command -v python3 >/dev/null 2>&1 && python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then
  have_python=true
fi
filtered=()
for p in "${apt_pkgs[@]}"; do
  if $have_python && { [ "$p" = python3 ] || [ "$p" = python3-pip ] || [ "$p" = python3-venv ]; }; then
    continue
  fi
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || filtered+=("$p")
done

if [ ${#filtered[@]} -gt 0 ]; then
  echo "setup: installing ${filtered[*]}" >&2
  sudo_cmd=""
  [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $sudo_cmd apt-get update -qq >/dev/null
  $sudo_cmd apt-get install -y -qq --no-install-recommends "${filtered[@]}" >/dev/null
fi

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found; install Rust 1.95 (rustup) first" >&2
  exit 2
fi
if $system_only; then
  exit 0
fi

# The test virtualenv: made again if it does not run (its python3 was moved or removed).
if ! .venv/bin/python -c 'import sys' >/dev/null 2>&1; then
  echo "setup: creating the virtualenv .venv" >&2
  rm -rf .venv
  python3 -m venv .venv
fi
missing=()
for entry in "${py_mods[@]}"; do
  m="${entry%%=*}"
  pkg="${entry#*=}"
  .venv/bin/python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('$m') is None)" ||
    missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing into .venv: ${missing[*]}" >&2
  .venv/bin/python -m pip install -q --disable-pip-version-check "${missing[@]}" >/dev/null
fi

# hbl's Python package (python/), built and installed when its sources changed.
bash scripts/python-package.sh
