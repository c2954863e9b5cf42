#!/usr/bin/env bash
# The README's first command: set everything up, then serve the default model.
# Extra arguments go to `effloc serve` (see `target/release/effloc serve --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec target/release/effloc serve --model models/effloc.onnx "$@"
