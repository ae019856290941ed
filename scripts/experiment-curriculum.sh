#!/usr/bin/env bash
# Curriculum HBL on Needle Master: an image network trained with alpha = 0.96 playback of
# state-mode recordings (the expert with OU noise; frames stored whatever the policy saw)
# against the same image network trained from scratch (alpha = 0, live only), same number of
# transitions and updates, SEEDS seeds each. Prints, per run, the transitions and live env
# steps at the first greedy evaluation with >= 90% success (or "-" when none), the best
# success and return, and the wall time; writes the runs and a plot of their curves under OUT.
# Usage: scripts/experiment-curriculum.sh [TRANSITIONS] [SIZE_PX] [OUT] [SEEDS] [CODEC]
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-40000}
size=${2:-32}
out=${3:-out/curriculum}
seeds=${4:-"1 2 3"}
codec=${5:-ffv1}
hbl=target/release/hbl
cargo build --release --quiet --bin hbl
mkdir -p "$out"
cat > "$out/config.json" <<'JSON'
{"net": {"norm": "layer"}, "target": "clipped_min", "n_step": 3, "train_freq": 4,
 "batch_size": 32, "eval_every": 5000, "eval_episodes": 10, "learning_starts": 1000}
JSON
[ -d "$out/data" ] || "$hbl" -q record --env needle:two-gates --policy ou:expert:sigma=0.2 \
  --episodes 300 --cameras mono --size "$size" --codec "$codec" --seed 7 --out "$out/data" >/dev/null
printf '%-12s %5s %16s %12s %13s %12s %8s\n' arm seed transitions_90 live_at_90 best_success best_return wall_s
runs=()
for seed in $seeds; do
  for arm in curriculum scratch; do
    run="$out/$arm-$seed"
    rm -rf "$run"
    if [ "$arm" = curriculum ]; then
      "$hbl" -q replay-train --alpha 0.96 --data "$out/data" --mode image --size "$size" \
        --steps "$steps" --config "$out/config.json" --seed "$seed" --out "$run" >/dev/null
    else
      "$hbl" -q replay-train --alpha 0 --env needle:two-gates --mode image --size "$size" \
        --steps "$steps" --config "$out/config.json" --seed "$seed" --out "$run" >/dev/null
    fi
    python3 - "$run" "$arm" "$seed" <<'PY'
import csv, sys
run, arm, seed = sys.argv[1:4]
rows = list(csv.DictReader(open(run + "/hybrid.csv")))
hit = next((r for r in rows if float(r["eval_success_rate"]) >= 0.9), None)
best_s = max(float(r["eval_success_rate"]) for r in rows)
best_r = max(float(r["eval_return_mean"]) for r in rows)
t90 = hit["transitions"] if hit else "-"
l90 = hit["live_steps"] if hit else "-"
print(f"{arm:<12} {seed:>5} {t90:>16} {l90:>12} {best_s:>13.2f} {best_r:>12.3f} {float(rows[-1]['wall_s']):>8.1f}")
PY
    runs+=("$run")
  done
done
"$hbl" -q plot "${runs[@]}" --out "$out/curriculum.png" >/dev/null
echo "plot: $out/curriculum.png"
