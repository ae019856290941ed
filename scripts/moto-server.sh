# Sourced by the s3:// benchmarks (scripts/bench-remote.sh, scripts/bench-remote-frames.sh):
# `moto_start DIR` starts moto's S3 server (.venv/bin/moto_server, scripts/setup.sh) on a free
# loopback port, exports the AWS_* variables that reach it and HBL_CACHE_DIR=DIR/cache, creates
# the bucket `bench`, and sets `moto_pid` for the caller's trap to kill.
moto_start() {
  local port
  port=$(.venv/bin/python -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  .venv/bin/moto_server -H 127.0.0.1 -p "$port" >/dev/null 2>&1 &
  moto_pid=$!
  export AWS_ACCESS_KEY_ID=testing AWS_SECRET_ACCESS_KEY=testing AWS_REGION=us-east-1
  export AWS_ENDPOINT_URL=http://127.0.0.1:$port HBL_CACHE_DIR=$1/cache
  for _ in $(seq 100); do
    .venv/bin/python -c "import boto3; boto3.client('s3', region_name='us-east-1').create_bucket(Bucket='bench')" 2>/dev/null && return 0
    sleep 0.2
  done
  echo "moto-server: the S3 server on port $port did not answer within 20 s" >&2
  return 2
}
