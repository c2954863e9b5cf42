#!/usr/bin/env bash
# Sets up everything effloc needs on a fresh Debian machine, idempotently:
#   system packages (libjpeg-turbo's TurboJPEG library, pkg-config; with --test also
#   promtool), ONNX Runtime's shared library (.cache/onnxruntime), the release binary
#   and the default model (models/effloc.onnx: the trained synthetic-room model in
#   models/zoo/ with its scene map, unless you put your own there).
#   --python: also the Python venv for models/ (.venv: PyTorch, ~3 GB the first time),
#             needed to train, evaluate and export, not to serve.
#   --test:   --python, and what the tests check with: promtool and Prometheus,
#             nginx, debootstrap, the deployment and API validators (deploy/requirements-test.txt
#             into .venv, the Prometheus Operator's CRD schemas from npm), and the
#             random full-size export.
# Usage: scripts/setup.sh [--python | --test]
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
WITH_TEST=0
WITH_PYTHON=0
case "${1:-}" in
  --test) WITH_TEST=1; WITH_PYTHON=1 ;;
  --python) WITH_PYTHON=1 ;;
  "") ;;
  *) echo "usage: scripts/setup.sh [--python | --test]" >&2; exit 2 ;;
esac

log() { echo "[setup] $*" >&2; }

# --- system packages ---------------------------------------------------------
packages=()
pkg-config --exists libturbojpeg 2>/dev/null || packages+=(libturbojpeg0-dev)
command -v pkg-config >/dev/null || packages+=(pkg-config)
if [ "$WITH_TEST" = 1 ]; then
  command -v promtool >/dev/null || packages+=(prometheus)
  command -v debootstrap >/dev/null || packages+=(debootstrap)
  command -v npm >/dev/null || packages+=(nodejs npm)
  # The balancer in front of sharded processes (deploy/tests/test_sharding.py).
  command -v nginx >/dev/null || [ -x /usr/sbin/nginx ] || packages+=(nginx)
fi
if [ ${#packages[@]} -gt 0 ]; then
  log "installing ${packages[*]}"
  SUDO=""
  [ "$(id -u)" != 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${packages[@]}" >/dev/null
fi

# --- Python venv (models/: PyTorch, timm, training, ONNX export) -------------
VENV="$ROOT/.venv"
STAMP="$VENV/.requirements.sha256"
WANT=$(cat models/requirements.txt deploy/requirements-test.txt | sha256sum | cut -d' ' -f1)
if [ "$WITH_PYTHON" = 1 ] && { [ ! -x "$VENV/bin/python" ] || [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; }; then
  log "creating the Python venv (PyTorch is a ~3 GB download the first time)"
  # The venv takes ~6 GB once installed and the downloads another ~3 GB on the way:
  # say so before pip runs out of space half-way through.
  free_kib=$(df -Pk "$ROOT" | awk 'NR == 2 { print $4 }')
  if [ "${free_kib:-0}" -lt $((10 * 1024 * 1024)) ]; then
    log "warning: $((free_kib / 1024 / 1024)) GiB free on $ROOT's disk; the venv needs ~10 GiB while it installs"
  fi
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --upgrade pip
  # No wheel cache: it would keep another ~3 GB of PyTorch and CUDA wheels on disk
  # that nothing reads again (the venv is re-made only when the requirements change).
  "$VENV/bin/pip" install --quiet --no-cache-dir -r models/requirements.txt -r deploy/requirements-test.txt
  echo "$WANT" > "$STAMP"
fi
# The package itself, editable (models/ is its source), with its console scripts
# (effloc-train, effloc-export, ...; models/pyproject.toml).
if [ "$WITH_PYTHON" = 1 ] && ! (cd / && "$VENV/bin/python" -c "import effloc.tools" 2>/dev/null); then
  log "installing the effloc package (editable) and its commands"
  "$VENV/bin/pip" install --quiet --no-deps -e models
fi

# --- ONNX Runtime shared library (pip download: no venv needed) ---------------
if [ -x "$VENV/bin/python" ]; then PYTHON="$VENV/bin/python"; else PYTHON=python3; fi
PYTHON="$PYTHON" scripts/fetch-onnxruntime.sh


# --- for the tests: a seeded random full-size export whose every layer matters ----
if [ "$WITH_TEST" = 1 ] && [ ! -f .cache/test-models/effloc-random.safetensors ]; then
  log "exporting the random full-size EffLoc the candle cross-check reads (.cache/test-models)"
  mkdir -p .cache/test-models
  (cd models && "$VENV/bin/python" -m effloc.export --variant effloc --out ../.cache/test-models/effloc-random.onnx)
fi

# --- for the tests: the Prometheus Operator's CRD schemas (deploy/tests/node) ------
if [ "$WITH_TEST" = 1 ] && [ ! -d deploy/tests/node/node_modules/@kubernetes-models/prometheus-operator ]; then
  log "installing the ServiceMonitor / PrometheusRule validator (npm ci, deploy/tests/node)"
  (cd deploy/tests/node && npm ci --silent --no-audit --no-fund --loglevel=error)
fi

# --- the binary ------------------------------------------------------------------
log "building effloc (release)"
cargo build --release --locked --quiet

# --- default model: no PyTorch needed to serve ----------------------------------
# The trained synthetic-room model with its scene map (the training frames' features
# and 3D points), one file: its poses are refined against the room's geometry.
DEFAULT_MODEL=models/zoo/synthetic-room.onnx
DEFAULT_MAP=models/zoo/synthetic-room.effmap
# ... and the confidence of its refined poses, calibrated on the room's validation walk
# (effloc map calibrate --save).
DEFAULT_MAP_CONFIDENCE=models/zoo/synthetic-room.map-confidence.json
if [ ! -f models/effloc.onnx ]; then
  log "default model: $DEFAULT_MODEL with its map $DEFAULT_MAP (EffLoc trained on the synthetic room, models/RESULTS.md); put your own export at models/effloc.onnx"
  target/release/effloc map attach --model "$DEFAULT_MODEL" --map "$DEFAULT_MAP" \
    --confidence "$DEFAULT_MAP_CONFIDENCE" --out models/effloc.onnx
fi

# --- for the tests: held-out frames of the shipped room, with depth ------------------
# A few frames of one of its test walks (walk 5 of seed 0, sampled at 12 points): what
# the refinement tests send to the default model and its map.
if [ "$WITH_TEST" = 1 ] && [ ! -f .cache/test-room/TestSplit.txt ]; then
  log "rendering held-out frames of the synthetic room for the refinement tests (.cache/test-room)"
  (cd models && "$VENV/bin/python" -m effloc.synth --out ../.cache/test-room --seed 0 --train-frames 4 --train-walks 4 \
      --test-frames 12 --test-walks 1 --no-progress)
fi
