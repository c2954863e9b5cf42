#!/usr/bin/env bash
# The README's first command: set everything up, then serve the default model.
# Extra arguments go to `effloc serve` (see `target/release/effloc serve --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# The default model is models/effloc.onnx (or pass --models DIR for a repository).
exec target/release/effloc serve "$@"
