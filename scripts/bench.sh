#!/usr/bin/env bash
# The benchmark: effloc against the in-process ceiling and a Python peer, measured
# in one run (~8 minutes on 2 cores). Writes target/bench/serving.md; BENCHMARKS.md
# quotes it. Extra arguments go to the harness (--rounds N, --seconds N).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
command -v wrk >/dev/null || { sudo_=""; [ "$(id -u)" != 0 ] && sudo_=sudo; $sudo_ apt-get install -y -qq wrk >/dev/null; }
if [ ! -x .venv-peer/bin/uvicorn ]; then
  python3 -m venv .venv-peer
  .venv-peer/bin/pip install --quiet -r bench/peer/requirements.txt
fi
mkdir -p target/bench
cargo bench --locked --bench serving -- --out target/bench/serving.md "$@"
