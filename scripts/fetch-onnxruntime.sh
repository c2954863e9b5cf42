#!/usr/bin/env bash
# Puts ONNX Runtime's CPU shared library where `effloc` looks by default:
#   .cache/onnxruntime/libonnxruntime.so   (override the folder with $1)
# The library comes from the PyPI wheel (the only registry reachable at build time);
# ort is built with `load-dynamic`, so nothing is downloaded while compiling.
#
# The library is checked against a pinned SHA-256 before it is put in place: the
# wheels of one release carry the same library whatever their Python version, so one
# digest per machine architecture pins it. Another architecture: set
# ONNXRUNTIME_SHA256 to its library's digest (from a wheel you trust).
set -euo pipefail
VERSION=1.31.1
declare -A PINNED=(
  [x86_64]=fc44112fbe06d7d689c57e11d3862031f64711007e4ee020f8eed5185fd2c1d3
)
ARCH=$(uname -m)
WANT_SHA256=${ONNXRUNTIME_SHA256:-${PINNED[$ARCH]:-}}
if [ -z "$WANT_SHA256" ]; then
  echo "fetch-onnxruntime: no pinned digest of ONNX Runtime $VERSION for $ARCH; set ONNXRUNTIME_SHA256" >&2
  exit 1
fi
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
with zipfile.ZipFile(wheel) as z, open(os.path.join(work, f"libonnxruntime.so.{version}"), "wb") as out:
    out.write(z.read(name))
PYEOF
GOT_SHA256=$(sha256sum "$WORK/libonnxruntime.so.$VERSION" | cut -d' ' -f1)
if [ "$GOT_SHA256" != "$WANT_SHA256" ]; then
  echo "fetch-onnxruntime: the downloaded ONNX Runtime $VERSION library has SHA-256 $GOT_SHA256," >&2
  echo "  not the pinned $WANT_SHA256; nothing was installed" >&2
  exit 1
fi
mv "$WORK/libonnxruntime.so.$VERSION" "$LIB"
ln -sf "libonnxruntime.so.$VERSION" "$DEST/libonnxruntime.so"
echo "ONNX Runtime $VERSION -> $DEST/libonnxruntime.so" >&2
