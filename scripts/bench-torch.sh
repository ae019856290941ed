#!/usr/bin/env bash
# PyTorch twin of `cargo bench --bench learner` (issue #6): the same DDQN updates and act
# forwards on the same networks, timed the same way, for a PyTorch/burn ratio. Optional
# tooling, not part of CI; it needs a Python with torch (numpy is not needed).
# Usage: scripts/bench-torch.sh [WORD] [--quick] [--threads N] [--params-only] ...
#   WORD: only groups whose name contains it (state, image64, image224, act).
#   HBL_TORCH_PYTHON: the Python to use (default python3), e.g. a venv with torch==2.9.0.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${HBL_TORCH_PYTHON:-python3}
if ! command -v "$python" >/dev/null 2>&1; then
  echo "bench-torch: no Python at $python; set HBL_TORCH_PYTHON to one with torch installed" >&2
  exit 1
fi
if ! "$python" -W ignore -c 'import torch' >/dev/null 2>&1; then
  echo "bench-torch: $python cannot import torch; install it (pip install torch) or set HBL_TORCH_PYTHON" >&2
  exit 1
fi
exec "$python" benches/torch_learner.py "$@"
