#!/usr/bin/env bash
# State-mode `hbl train` on its default config (or CONFIG, a JSON file), one run per seed, two
# runs at a time (one core each). Prints, per seed: the first env step whose greedy evaluation
# reached >= 90% success ("-" when none), the wall time to it and of the whole run, the best
# success and the mean success of the last three evaluations; then how many seeds solved it.
# Usage: scripts/experiment-state.sh [ENV] [STEPS] [OUT] [SEEDS] [CONFIG]
set -euo pipefail
cd "$(dirname "$0")/.."
env=${1:-needle:two-gates}
steps=${2:-200000}
out=${3:-out/state}
seeds=${4:-"1 2 3 4 5 6 7 8 9 10"}
config=${5:-}
hbl=${HBL:-target/release/hbl}
[ -x "$hbl" ] || cargo build --release --quiet --locked --bin hbl
mkdir -p "$out"
run_one() {
  local seed=$1 run="$out/seed-$1"
  rm -rf "$run"
  local cfg=()
  [ -n "$config" ] && cfg=(--config "$config")
  RAYON_NUM_THREADS=1 "$hbl" -q train --env "$env" --mode state --steps "$steps" --seed "$seed" \
    "${cfg[@]}" --out "$run" >/dev/null
}
pids=()
for seed in $seeds; do
  run_one "$seed" &
  pids+=($!)
  if [ ${#pids[@]} -ge 2 ]; then
    wait "${pids[0]}"
    pids=("${pids[@]:1}")
  fi
done
wait
python3 - "$out" $seeds <<'PY'
import csv, sys
out, seeds = sys.argv[1], sys.argv[2:]
print(f"{'seed':>4} {'step_at_90':>10} {'wall_to_90_s':>12} {'wall_s':>8} {'best':>5} {'last3':>6}")
solved = 0
for seed in seeds:
    rows = list(csv.DictReader(open(f"{out}/seed-{seed}/metrics.csv")))
    hit = next((r for r in rows if float(r["eval_success_rate"]) >= 0.9), None)
    best = max(float(r["eval_success_rate"]) for r in rows)
    last3 = sum(float(r["eval_success_rate"]) for r in rows[-3:]) / min(3, len(rows))
    solved += hit is not None
    step = hit["env_steps"] if hit else "-"
    wall90 = f"{float(hit['wall_s']):.1f}" if hit else "-"
    print(f"{seed:>4} {step:>10} {wall90:>12} {float(rows[-1]['wall_s']):>8.1f} {best:>5.2f} {last3:>6.2f}")
print(f"solved (>= 90% greedy success): {solved} of {len(seeds)}")
PY
