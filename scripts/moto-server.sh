# Sourced by the s3:// benchmarks (scripts/bench-remote.sh, scripts/bench-remote-frames.sh):
# `s3_bench_setup NAME` checks that the hbl binary ($HBL_BIN, else target/release/hbl, set as
# `hbl`) and moto's S3 server (.venv/bin/moto_server, scripts/setup.sh) are there, makes the
# scratch directory `work` (removed on exit, with the server killed), starts the server on a
# free loopback port, exports the AWS_* variables that reach it and HBL_CACHE_DIR=$work/cache,
# and creates the bucket `bench`. NAME starts its error messages.
s3_bench_setup() {
  local name=$1 port
  hbl=${HBL_BIN:-$PWD/target/release/hbl}
  [ -x "$hbl" ] || { echo "$name: no hbl binary at $hbl (cargo build --release)" >&2; exit 2; }
  [ -x .venv/bin/moto_server ] || { echo "$name: no .venv/bin/moto_server (bash scripts/setup.sh)" >&2; exit 2; }
  work=$(mktemp -d)
  moto_pid=
  trap 'kill $moto_pid 2>/dev/null; rm -rf "$work"' EXIT
  port=$(.venv/bin/python -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  .venv/bin/moto_server -H 127.0.0.1 -p "$port" >/dev/null 2>&1 &
  moto_pid=$!
  export AWS_ACCESS_KEY_ID=testing AWS_SECRET_ACCESS_KEY=testing AWS_REGION=us-east-1
  export AWS_ENDPOINT_URL=http://127.0.0.1:$port HBL_CACHE_DIR=$work/cache
  for _ in $(seq 100); do
    .venv/bin/python -c "import boto3; boto3.client('s3', region_name='us-east-1').create_bucket(Bucket='bench')" 2>/dev/null && return 0
    sleep 0.2
  done
  echo "$name: the S3 server on port $port did not answer within 20 s" >&2
  exit 2
}
