#!/usr/bin/env bash
# Puts ONNX Runtime's CPU shared library where `effloc` looks by default:
#   .cache/onnxruntime/libonnxruntime.so   (override the folder with $1)
# The library comes from the PyPI wheel (the only registry reachable at build time);
# ort is built with `load-dynamic`, so nothing is downloaded while compiling.
set -euo pipefail
VERSION=1.31.1
DEST=${1:-"$(cd "$(dirname "$0")/.." && pwd)/.cache/onnxruntime"}
LIB="$DEST/libonnxruntime.so.$VERSION"
if [ -f "$LIB" ]; then
  exit 0
fi
mkdir -p "$DEST"
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
PY=${PYTHON:-python3}
if ! "$PY" -m pip --version >/dev/null 2>&1; then
  # A Python without pip (Debian's python3 alone): a throwaway venv brings one.
  "$PY" -m venv "$WORK/venv"
  PY="$WORK/venv/bin/python"
fi
"$PY" -m pip download --quiet --no-deps --only-binary=:all: --dest "$WORK" "onnxruntime==$VERSION"
"$PY" - "$WORK" "$DEST" "$VERSION" <<'PYEOF'
import glob, sys, zipfile, os
work, dest, version = sys.argv[1:]
wheel, = glob.glob(os.path.join(work, "onnxruntime-*.whl"))
name = f"onnxruntime/capi/libonnxruntime.so.{version}"
with zipfile.ZipFile(wheel) as z, open(os.path.join(dest, f"libonnxruntime.so.{version}"), "wb") as out:
    out.write(z.read(name))
PYEOF
ln -sf "libonnxruntime.so.$VERSION" "$DEST/libonnxruntime.so"
echo "ONNX Runtime $VERSION -> $DEST/libonnxruntime.so" >&2
