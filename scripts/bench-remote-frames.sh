#!/usr/bin/env bash
# Random frame reads of an s3:// dataset against a local copy, in one run: a surgery:reach
# recording (random policy, seed 3) of EPISODES episodes with an RGB (H.264, 224 px) and a depth
# camera (FFV1), recorded into a directory and into s3://, then READS random frames per camera
# read one at a time from Python (python/bench/remote_frames.py): from the directory, from s3://
# mirrored whole first (fetch="all", an empty cache each run) and from s3:// read in parts
# (fetch="lazy": each read fetches its GOP by range requests). The S3 server is moto's
# (.venv/bin/moto_server, scripts/setup.sh) on the loopback interface: a Python server, so the
# times are hbl's overhead plus moto's, not a network's; the bytes are what a network would
# carry. Three runs; each time is the range over them.
#   scripts/bench-remote-frames.sh [EPISODES] [READS]      (default 40 and 200; HBL_BIN overrides the binary)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/moto-server.sh
s3_bench_setup bench-remote-frames
episodes=${1:-40}
reads=${2:-200}
args=(-q record --env surgery:reach --policy random --episodes "$episodes" --seed 3 --cameras mono,depth)
"$hbl" "${args[@]}" --out "$work/local" >/dev/null
"$hbl" "${args[@]}" --out s3://bench/reach >/dev/null
.venv/bin/python python/bench/remote_frames.py "$work/local" s3://bench/reach "$work/caches" "$reads" 3
