#!/usr/bin/env bash
# Short A/B runs of `effloc serve` settings under the benchmark's wrk load
# (1280x960 q90 frame; concurrency 1 and 16; 6 s each). Prints one line per point.
# Usage: bench/tune.sh   (after scripts/bench.sh has set everything up)
set -euo pipefail
cd "$(dirname "$0")/.."
ADDR=127.0.0.1:18090
run() {
  target/release/effloc serve --model models/effloc.onnx --addr "$ADDR" --grpc-addr 127.0.0.1:18091 "$@" >/dev/null 2>&1 &
  local pid=$!
  until curl -fs "http://$ADDR/readyz" >/dev/null 2>&1; do sleep 0.2; done
  for c in 1 16; do
    local line
    line=$(WRK_BODY=tests/fixtures/plaza_1280x960_q90.jpg wrk -t"$([ "$c" = 1 ] && echo 1 || echo 2)" -c"$c" -d6s \
             -s bench/post.lua "http://$ADDR/v1/relocalize" | grep WRKJSON)
    echo "${*:-defaults} c=$c ${line#WRKJSON }"
  done
  kill -TERM "$pid"; wait "$pid" || true
}
run --max-delay-ms 2 --max-batch 8
run --max-delay-ms 0 --max-batch 8
run --max-delay-ms 0 --max-batch 8 --inference-workers 1 --intra-threads 2
run --max-delay-ms 0 --max-batch 4
run --max-delay-ms 0 --max-batch 4 --preprocess-workers 1
