#!/usr/bin/env bash
# The GPU measurements of issue #17, for a machine with an NVIDIA GPU and its driver: hbl built
# with the `cuda` feature (burn's LibTorch backend on a CUDA build of PyTorch 2.9.0), then
#   1. the learner bench on the GPU (224 px paper and default networks' updates/s, act
#      latency for 8 environments) and benches/torch_learner.py's same networks in PyTorch on
#      the same GPU;
#   2. a whole curriculum run's wall time on the GPU: `hbl demo --device cuda` on its defaults
#      (a state learner records Needle Master, an image learner trains on it at 64 px), and
#      with HBL_GPU_BENCH_CPU=1 the same demo on the CPU for comparison.
# Everything is written to OUT_DIR (default out/bench-gpu) and to the terminal. Not part of CI.
# Usage: HBL_TORCH_PYTHON=venv/bin/python scripts/bench-gpu.sh [OUT_DIR]
#   HBL_TORCH_PYTHON  a Python with torch==2.9.0 built for CUDA (PyPI's Linux wheel is), e.g.
#                     python3 -m venv venv && venv/bin/pip install torch==2.9.0 numpy
#   HBL_GPU_BENCH_CPU 1: also time the curriculum run on the CPU
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/bench-gpu}
python=${HBL_TORCH_PYTHON:-}

if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi -L >/dev/null 2>&1; then
  echo "bench-gpu: nvidia-smi finds no GPU: this script needs an NVIDIA GPU and its driver" >&2
  exit 2
fi
if [ -z "$python" ] || ! "$python" -c 'import sys, torch; sys.exit(not (torch.__version__.startswith("2.9.0") and torch.cuda.is_available()))' 2>/dev/null; then
  echo "bench-gpu: set HBL_TORCH_PYTHON to a Python whose torch is 2.9.0 with CUDA available (e.g. python3 -m venv venv && venv/bin/pip install torch==2.9.0 numpy)" >&2
  exit 2
fi
# torch-sys builds against that Python's torch, and the binaries load its libraries from there
# (build.rs writes the directory into their run path).
export LIBTORCH_USE_PYTORCH=1 PATH="$(dirname "$python"):$PATH"
mkdir -p "$out"
log="$out/bench-gpu.log"
: >"$log"
say() { echo "$@" | tee -a "$log"; }

say "bench-gpu: $(date -u '+%Y-%m-%d %H:%M UTC'), $(nvidia-smi -L | head -1), torch $("$python" -c 'import torch; print(torch.__version__)')"
# A target directory of its own, so the default build in target/ stays as it is (README).
cargo build --release --locked --features cuda --target-dir target/cuda 2>&1 | tail -1 | tee -a "$log"
hbl=target/cuda/release/hbl

say "--- learner bench on the GPU (HBL_BENCH_DEVICE=cuda)"
for group in image224 image64 act; do
  HBL_BENCH_DEVICE=cuda cargo bench --locked --features cuda --target-dir target/cuda --bench learner -- "$group" 2>/dev/null | tee -a "$log"
done
say "--- PyTorch on the same GPU"
for group in image224 image64 act; do
  scripts/bench-torch.sh "$group" --device cuda | tee -a "$log"
done

say "--- a whole curriculum run: hbl demo on its defaults (state learner records, image learner trains)"
devices=(cuda)
[ "${HBL_GPU_BENCH_CPU-}" = 1 ] && devices+=(cpu)
for device in "${devices[@]}"; do
  demo="$out/demo-$device"
  rm -rf "$demo" "$demo"-*
  start=$(date +%s)
  "$hbl" demo --device "$device" --out "$demo" 2>&1 | tail -4 | tee -a "$log"
  say "hbl demo on $device: $(( $(date +%s) - start )) s wall"
done
say "bench-gpu: done; log in $log"
