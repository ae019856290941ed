#!/usr/bin/env bash
# Hybrid Batch Learning speed-up: the same number of transitions and updates trained with
# alpha = 0 (every transition from a live env with injected latency) and alpha = 0.96
# (96% from playback of a dataset), on Needle Master in state mode.
# Usage: scripts/bench-hbl.sh [LATENCY_MS] [TRANSITIONS]
set -euo pipefail
cd "$(dirname "$0")/.."
latency=${1:-20}
steps=${2:-3000}
hbl=target/release/hbl
cargo build --release --quiet --bin hbl
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
echo '{"eval_every": 1000000, "eval_episodes": 2, "train_freq": 4, "batch_size": 64}' > "$work/cfg.json"
"$hbl" -q record --env needle:two-gates --policy ou:expert --episodes 300 --cameras none --out "$work/data" >/dev/null
for alpha in 0 0.96; do
  start=$(date +%s.%N)
  "$hbl" -q replay-train --alpha "$alpha" --data "$work/data" --mode state --steps "$steps" --live 2 \
    --sim-latency-ms "$latency" --config "$work/cfg.json" --out "$work/run-$alpha" | sed 's/; run in.*//'
  end=$(date +%s.%N)
  echo "alpha $alpha: $(echo "$end - $start" | bc) s wall"
done
