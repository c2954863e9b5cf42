#!/usr/bin/env bash
# Sets up everything effloc needs on a fresh Debian machine, idempotently:
#   system packages (libjpeg-turbo's TurboJPEG library, pkg-config; with --test also
#   promtool), the Python venv for models/ (.venv), ONNX Runtime's shared library
#   (.cache/onnxruntime), the default model (models/effloc.onnx) and the release binary.
# Usage: scripts/setup.sh [--test]
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
WITH_TEST=0
[ "${1:-}" = "--test" ] && WITH_TEST=1

log() { echo "[setup] $*" >&2; }

# --- system packages ---------------------------------------------------------
packages=()
pkg-config --exists libturbojpeg 2>/dev/null || packages+=(libturbojpeg0-dev)
command -v pkg-config >/dev/null || packages+=(pkg-config)
if [ "$WITH_TEST" = 1 ]; then
  command -v promtool >/dev/null || packages+=(prometheus)
fi
if [ ${#packages[@]} -gt 0 ]; then
  log "installing ${packages[*]}"
  SUDO=""
  [ "$(id -u)" != 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${packages[@]}" >/dev/null
fi

# --- Python venv (models/: PyTorch, timm, ONNX export) ----------------------
VENV="$ROOT/.venv"
STAMP="$VENV/.requirements.sha256"
WANT=$(sha256sum models/requirements.txt | cut -d' ' -f1)
if [ ! -x "$VENV/bin/python" ] || [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; then
  log "creating the Python venv (PyTorch is a ~3 GB download the first time)"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --upgrade pip
  "$VENV/bin/pip" install --quiet -r models/requirements.txt
  echo "$WANT" > "$STAMP"
fi

# --- ONNX Runtime shared library ---------------------------------------------
PYTHON="$VENV/bin/python" scripts/fetch-onnxruntime.sh

# --- default model -------------------------------------------------------------
if [ ! -f models/effloc.onnx ]; then
  log "exporting the default model (seeded random EffLoc; replace it with a trained export)"
  (cd models && "$VENV/bin/python" -m effloc.export --variant effloc --out effloc.onnx)
fi

# --- the binary ------------------------------------------------------------------
log "building effloc (release)"
cargo build --release --locked --quiet
