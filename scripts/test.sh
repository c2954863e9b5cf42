#!/usr/bin/env bash
# The README's second command: set everything up, then run every test:
# the Python suite (models/), the Rust unit and integration tests, then the
# deployment kit (deploy/: manifests, Prometheus, Grafana, the runtime image) and the
# API description (tests/api: a standard OpenAPI validator, schemathesis).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh --test
echo "== Python: models/ (pytest)" >&2
.venv/bin/python -m pytest -q -p no:cacheprovider models/tests
echo "== Rust: unit and integration tests (cargo test)" >&2
cargo test --locked --release --workspace -- --test-threads 2
echo "== Deploy and API: Kubernetes, Prometheus, Grafana, compose, runtime image; openapi.yaml and schemathesis (pytest)" >&2
.venv/bin/python -m pytest -q -p no:cacheprovider deploy/tests tests/api
