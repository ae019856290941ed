#!/usr/bin/env bash
# Installs the system packages hbl needs to build and test on Debian 12:
# a C toolchain (the linker, mimalloc's C sources), FFmpeg's dev libraries (ffmpeg-next links
# them), clang/libclang (bindgen),
# pkg-config, the ffmpeg CLI (ffprobe is a test client) and the Python test clients:
# pyarrow, mcap (MCAP reader), mcap-protobuf-support (decodes foxglove.CompressedVideo) and
# minari 0.5 with its arrow and create extras (gymnasium, jax for DataCollector) plus pillow,
# which its Arrow storage imports but its extras do not list; numpy and gymnasium (which minari
# brings already) for hbl's own Python package, and maturin, which builds it (see the end).
# LeRobot itself is not installed: it needs torch, whose PyPI wheels pull ~3 GB of CUDA packages.
# Last, it builds hbl's Python package (python/) and installs it for that python3
# (scripts/python-package.sh).
# Idempotent and quiet when everything is present and the package is up to date.
set -euo pipefail

apt_pkgs=(gcc libc6-dev pkg-config clang libclang-dev libavcodec-dev libavformat-dev libavutil-dev
          libswscale-dev libswresample-dev ffmpeg procps python3 python3-pip)
# module=package where the import name differs from the PyPI name.
py_mods=(pyarrow mcap mcap_protobuf=mcap-protobuf-support "minari=minari[arrow,create]==0.5.*"
         PIL=pillow "jax=jax[cpu]" numpy gymnasium "maturin=maturin>=1.16,<2")

# python3 may come from pyenv rather than Debian: any python3 on PATH with pip will do.
have_python=false
if command -v python3 >/dev/null 2>&1 && python3 -m pip --version >/dev/null 2>&1; then
  have_python=true
fi
filtered=()
for p in "${apt_pkgs[@]}"; do
  if $have_python && { [ "$p" = python3 ] || [ "$p" = python3-pip ]; }; then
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

for entry in "${py_mods[@]}"; do
  m="${entry%%=*}"
  pkg="${entry#*=}"
  if ! python3 -c "import $m" >/dev/null 2>&1; then
    echo "setup: installing python module $m ($pkg)" >&2
    # Debian's own python3 refuses pip installs outside a venv (PEP 668): test clients only,
    # so install them for the user in that case.
    python3 -m pip install -q --disable-pip-version-check "$pkg" >/dev/null 2>&1 ||
      python3 -m pip install -q --disable-pip-version-check --user --break-system-packages "$pkg" >/dev/null
  fi
done

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found; install Rust 1.95 (rustup) first" >&2
  exit 2
fi

# hbl's Python package (python/), built and installed when its sources changed.
bash "$(dirname "$0")/python-package.sh"
