#!/usr/bin/env bash
# hbl store merge's wall time against the number of shards and the dataset's size: a
# surgery:suture recording at 64 px (mono camera, the default ou:expert policy, seed 1) of
# 80 and 800 episodes — 10× and 100× the 8 episodes of hbl.ray's test — each recorded as 1, 4
# and 16 shards (`hbl record --shard K/N`) and merged three times into a new directory. Prints
# one line per (episodes, shards): steps, bytes, bytes per step, and the merge's wall time as
# the range over the three runs (a merge re-hashes every input file, then copies it).
#   scripts/bench-merge.sh [EPISODES...]      (default: 80 800; HBL_BIN overrides the binary)
set -euo pipefail
cd "$(dirname "$0")/.."
hbl=${HBL_BIN:-target/release/hbl}
[ -x "$hbl" ] || { echo "bench-merge: no hbl binary at $hbl (cargo build --release)" >&2; exit 2; }
sizes=("$@")
[ ${#sizes[@]} -gt 0 ] || sizes=(80 800)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

now() { date +%s.%N; }
sub() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.3f", a - b }'; }
printf '%9s %8s %7s %11s %10s %14s\n' episodes steps shards bytes bytes/step "merge s (3 runs)"
for episodes in "${sizes[@]}"; do
  for n in 1 4 16; do
    dirs=()
    t0=$(now)
    for ((k = 0; k < n; k++)); do
      dir="$work/e$episodes-n$n/shard-$k"
      "$hbl" -q record --env surgery:suture --policy ou:expert --episodes "$episodes" --size 64 --seed 1 \
        --shard "$k/$n" --out "$dir" >/dev/null
      dirs+=("$dir")
    done
    record_s=$(sub "$(now)" "$t0")
    times=()
    for run in 1 2 3; do
      rm -rf "$work/merged"
      t0=$(now)
      "$hbl" -q store merge "${dirs[@]}" "$work/merged" >/dev/null
      times+=("$(sub "$(now)" "$t0")")
    done
    info=$("$hbl" store info --json "$work/merged")
    read -r steps bytes < <(python3 -c 'import json,sys; d=json.load(sys.stdin); print(d["steps"], d["bytes"])' <<<"$info")
    range=$(printf '%s\n' "${times[@]}" | sort -g | awk 'NR==1{lo=$1} {hi=$1} END{printf "%.2f-%.2f", lo, hi}')
    printf '%9d %8d %7d %11d %10.1f %14s   (recorded in %.1f s)\n' "$episodes" "$steps" "$n" "$bytes" \
      "$(awk -v a="$bytes" -v b="$steps" 'BEGIN { print a / b }')" "$range" "$record_s"
    rm -rf "$work/e$episodes-n$n" "$work/merged"
  done
done
