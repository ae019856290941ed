#!/usr/bin/env bash
# The paper's alpha table on Needle Master (state mode): the same number of training
# transitions with alpha in {1, 0.96, 0.9, 0.8, 0}, live steps carrying an injected latency.
# Prints best greedy evaluation return and success and wall time per alpha; writes the runs
# and a plot of their curves under OUT (default out/alpha-table). MIX is how playback and live
# transitions meet in minibatches: `transitions` (the paper, one replay ring) or `batch`
# (RLPD-style, two rings, every minibatch alpha from playback).
# Usage: scripts/experiment-alpha.sh [TRANSITIONS] [LATENCY_MS] [OUT] [MIX]
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-20000}
latency=${2:-20}
out=${3:-out/alpha-table}
mix=${4:-transitions}
hbl=target/release/hbl
cargo build --release --quiet --bin hbl
mkdir -p "$out"
cat > "$out/config.json" <<'JSON'
{"net": {"norm": "layer"}, "target": "clipped_min", "n_step": 3, "train_freq": 4,
 "batch_size": 64, "eval_every": 2000, "eval_episodes": 4, "learning_starts": 500}
JSON
[ -d "$out/data" ] || "$hbl" -q record --env needle:two-gates --policy ou:expert:sigma=0.2 \
  --episodes 400 --cameras none --out "$out/data" >/dev/null
printf '%-6s %12s %14s %12s %10s\n' alpha best_return best_success wall_s live_steps
runs=()
for alpha in 1 0.96 0.9 0.8 0; do
  run="$out/run-alpha-$alpha"
  rm -rf "$run"
  "$hbl" -q replay-train --alpha "$alpha" --data "$out/data" --mode state --steps "$steps" --live 2 --mix "$mix" \
    --sim-latency-ms "$latency" --config "$out/config.json" --seed 1 --out "$run" >/dev/null
  python3 - "$run" "$alpha" <<'PY'
import csv, sys
run, alpha = sys.argv[1], sys.argv[2]
rows = list(csv.DictReader(open(run + "/hybrid.csv")))
best_r = max(float(r["eval_return_mean"]) for r in rows)
best_s = max(float(r["eval_success_rate"]) for r in rows)
last = rows[-1]
print(f"{alpha:<6} {best_r:>12.3f} {best_s:>14.2f} {float(last['wall_s']):>12.1f} {last['live_steps']:>10}")
PY
  runs+=("$run")
done
"$hbl" -q plot "${runs[@]}" --out "$out/alpha-table.png" >/dev/null
echo "plot: $out/alpha-table.png"
