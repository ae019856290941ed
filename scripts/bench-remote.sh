#!/usr/bin/env bash
# s3:// datasets against local ones, side by side in one run: a surgery:suture recording
# (default ou:expert policy, seed 1) of EPISODES episodes at 64 px (mono) and state only
# (--cameras none), each recorded into a directory and into s3://, verified, mirrored into an
# empty directory (store pull) and played back in state mode (replay-train --alpha 1, 2,000
# transitions) from the directory and from s3:// into an empty cache, which fetches the commit
# records and then each table the first time it is read, never a video ("fetched/step": the
# bytes that playback brought into the cache, per step of the dataset). With a camera, image
# playback too: replay-train --mode image --pretrain-steps 0, 2,000 transitions, no
# evaluation (two updates run, so this is playback and frame decoding), from the directory and
# from s3:// into an empty cache, which fetches the videos of the episodes drawn. The S3 server is moto's
# (.venv/bin/moto_server, scripts/setup.sh) on the loopback interface: a Python server, so the
# figures are hbl's overhead plus moto's, not a network's. Three runs; each line gives the
# range over them.
#   scripts/bench-remote.sh [EPISODES]      (default 80; HBL_BIN overrides the binary)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/moto-server.sh
s3_bench_setup bench-remote
episodes=${1:-80}

now() { date +%s.%N; }
sub() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", a - b }'; }
range() { printf '%s\n' "$@" | sort -g | awk 'NR == 1 { lo = $1 } { hi = $1 } END { printf "%s-%s", lo, hi }'; }
timed() { local t0; t0=$(now); "$@" >/dev/null; sub "$(now)" "$t0"; }

printf '%-8s %6s %9s | %-11s %-11s | %-11s %-11s | %-11s %9s | %-11s %-11s %12s\n' cameras steps bytes/step \
  "record s" "s3 record s" "verify s" "s3 verify s" "pull s" "pulled/stp" "playback s" "s3 playbk s" "fetched/step"
for cameras in mono none; do
  declare -a rec=() rrec=() ver=() rver=() pul=() play=() rplay=() iplay=() riplay=()
  for run in 1 2 3; do
    local_dir=$work/local-$cameras-$run
    url=s3://bench/$cameras-$run
    args=(-q record --env surgery:suture --policy ou:expert --episodes "$episodes" --size 64 --seed 1 --cameras "$cameras")
    rec+=("$(timed "$hbl" "${args[@]}" --out "$local_dir")")
    rrec+=("$(timed "$hbl" "${args[@]}" --out "$url")")
    ver+=("$(timed "$hbl" -q store verify "$local_dir")")
    rver+=("$(timed "$hbl" -q store verify "$url")")
    rm -rf "$work/pulled"
    t0=$(now)
    pulled=$("$hbl" -q store pull "$url" "$work/pulled")
    pul+=("$(sub "$(now)" "$t0")")
    train=(-q replay-train --alpha 1 --steps 2000 --all-episodes --config '{"eval_every": 1000000}')
    play+=("$(timed "$hbl" "${train[@]}" --data "$local_dir" --out "$work/run-l-$cameras-$run")")
    rplay+=("$(timed "$hbl" "${train[@]}" --data "$url" --cache-dir "$work/cold-$cameras-$run" --out "$work/run-r-$cameras-$run")")
    if [ "$cameras" != none ]; then
      # No evaluation either (the run's closing one is seconds of image-network episodes).
      image=(-q replay-train --alpha 1 --steps 2000 --all-episodes --config '{"eval_every": 1000000, "eval_episodes": 0}'
        --mode image --pretrain-steps 0)
      iplay+=("$(timed "$hbl" "${image[@]}" --data "$local_dir" --out "$work/run-il-$run")")
      riplay+=("$(timed "$hbl" "${image[@]}" --data "$url" --cache-dir "$work/cold-image-$run" --out "$work/run-ir-$run")")
    fi
  done
  info=$("$hbl" store info --json "$local_dir")
  read -r steps bytes < <(python3 -c 'import json,sys; d=json.load(sys.stdin); print(d["steps"], d["bytes"])' <<<"$info")
  pulled_bytes=$(sed -E 's/.*\(([0-9]+) files, ([0-9]+) bytes.*/\2/' <<<"$pulled")
  fetched_bytes=$(find "$work/cold-$cameras-3" -path '*/episodes/*' -type f -printf '%s\n' | awk '{ t += $1 } END { print t + 0 }')
  printf '%-8s %6s %9.1f | %-11s %-11s | %-11s %-11s | %-11s %9.1f | %-11s %-11s %12.1f\n' "$cameras" "$steps" \
    "$(awk -v b="$bytes" -v s="$steps" 'BEGIN { print b / s }')" \
    "$(range "${rec[@]}")" "$(range "${rrec[@]}")" "$(range "${ver[@]}")" "$(range "${rver[@]}")" \
    "$(range "${pul[@]}")" "$(awk -v b="$pulled_bytes" -v s="$steps" 'BEGIN { print b / s }')" \
    "$(range "${play[@]}")" "$(range "${rplay[@]}")" \
    "$(awk -v b="$fetched_bytes" -v s="$steps" 'BEGIN { print b / s }')"
  if [ "$cameras" != none ]; then
    image_bytes=$(find "$work/cold-image-3" -path '*/episodes/*' -type f -printf '%s\n' | awk '{ t += $1 } END { print t + 0 }')
    printf '%-8s image playback of 2,000 transitions: dir %s s, s3 %s s (cold cache), %s bytes fetched (%s videos)\n' \
      "$cameras" "$(range "${iplay[@]}")" "$(range "${riplay[@]}")" "$image_bytes" \
      "$(find "$work/cold-image-3" -name 'cam-*' ! -name '*.index.parquet' | wc -l)"
  fi
  unset rec rrec ver rver pul play rplay iplay riplay
done
