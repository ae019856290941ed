#!/usr/bin/env bash
# Curriculum HBL as the paper ran it: a state-mode learner trains on two live environments and
# every training episode is recorded with 64 px frames (hbl train --record, FFV1); then, per
# seed, an image network learns from that data with alpha = 0.96 beside two live environments
# (curriculum), against the same image network and defaults on live environments alone
# (scratch, alpha = 0, SCRATCH transitions). Runs two at a time (one core each). Prints, per
# run, the transitions and live steps at the first greedy evaluation with >= 90% success ("-"
# when none), the wall time to it, the best success, the mean of the last three evaluations
# and the run's wall time; writes the runs and a plot of their curves under OUT.
# Usage: scripts/experiment-curriculum.sh [TRANSITIONS] [OUT] [SEEDS] [SCRATCH] [ENV] [RECORD_STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-80000}
out=${2:-out/curriculum}
seeds=${3:-"1 2 3"}
scratch=${4:-200000}
env=${5:-needle:two-gates}
record_steps=${6:-100000}
hbl=${HBL:-target/release/hbl}
# The binary's build shares the test build's dependencies (tests/it/build.rs).
[ -n "${HBL:-}" ] || cargo build --release --locked --quiet 2>/dev/null
mkdir -p "$out"
if [ ! -d "$out/data" ]; then
  "$hbl" -q train --env "$env" --mode state --steps "$record_steps" --workers 2 --seed 1 \
    --out "$out/state" --record "$out/data" --record-codec ffv1 >/dev/null
fi
runs=()
jobs=()
start() { # NAME ARGS...: one run in the background
  local run="$out/$1"
  shift
  rm -rf "$run"
  "$hbl" -q replay-train "$@" --mode image --size 64 --config '{"eval_every": 5000}' \
    --out "$run" >/dev/null &
  jobs+=($!)
}
for seed in $seeds; do
  start "curriculum-$seed" --alpha 0.96 --data "$out/data" --steps "$steps" --seed "$seed"
  runs+=("$out/curriculum-$seed")
  if [ ${#jobs[@]} -ge 2 ]; then wait "${jobs[@]}"; jobs=(); fi
done
start "scratch-1" --alpha 0 --env "$env" --steps "$scratch" --seed 1
runs+=("$out/scratch-1")
wait "${jobs[@]}"
printf '%-14s %16s %12s %10s %6s %7s %8s\n' run transitions_90 live_at_90 wall_to_90 best last3 wall_s
for run in "${runs[@]}"; do
  python3 - "$run" <<'PY'
import csv, json, os, sys
run = sys.argv[1]
rows = list(csv.DictReader(open(run + "/hybrid.csv")))
hit = next((r for r in rows if float(r["eval_success_rate"]) >= 0.9), None)
best = max(float(r["eval_success_rate"]) for r in rows)
last3 = sum(float(r["eval_success_rate"]) for r in rows[-3:]) / min(3, len(rows))
t90 = hit["transitions"] if hit else "-"
l90 = hit["live_steps"] if hit else "-"
w90 = f"{float(hit['wall_s']):.1f}" if hit else "-"
wall = json.load(open(run + "/summary.json"))["wall_s"]
print(f"{os.path.basename(run):<14} {t90:>16} {l90:>12} {w90:>10} {best:>6.2f} {last3:>7.2f} {wall:>8.1f}")
PY
done
"$hbl" -q plot "$out/state" "${runs[@]}" --out "$out/curriculum.png" >/dev/null
echo "plot: $out/curriculum.png"
