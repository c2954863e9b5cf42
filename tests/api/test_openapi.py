"""openapi.yaml against standard tools: the document is valid OpenAPI 3.0
(openapi-spec-validator), and a running effloc answers every operation the way the
document says, for generated valid and invalid requests (schemathesis, every check)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml
from openapi_spec_validator import validate

ROOT = Path(__file__).resolve().parents[2]
BINARY = ROOT / "target/release/effloc"
SPEC = ROOT / "openapi.yaml"
ADMIN_TOKEN = "schemathesis-admin-token"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_document_is_valid_openapi():
    validate(yaml.safe_load(SPEC.read_text()))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """The release binary serving the tiny fixture model (scene `fixture`), admin routes on."""
    assert BINARY.is_file(), f"{BINARY}: build it first (scripts/setup.sh)"
    folder = tmp_path_factory.mktemp("schemathesis")
    token = folder / "admin-token"
    token.write_text(ADMIN_TOKEN)
    port = free_port()
    log = open(folder / "effloc.log", "w")
    process = subprocess.Popen(
        [str(BINARY), "serve", "--model", str(ROOT / "tests/fixtures/tiny.onnx"), "--addr", f"127.0.0.1:{port}",
         "--grpc-addr", f"127.0.0.1:{free_port()}", "--admin-token-file", str(token), "--poll-interval-ms", "0"],
        stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            with urllib.request.urlopen(f"{base}/readyz", timeout=2) as r:
                if r.status == 200:
                    break
        except OSError:
            pass
        assert process.poll() is None and time.monotonic() < deadline, "effloc did not become ready"
        time.sleep(0.2)
    yield base
    process.terminate()
    assert process.wait(timeout=30) == 0, "effloc did not shut down cleanly"


def test_the_server_serves_this_document(server):
    with urllib.request.urlopen(f"{server}/openapi.yaml", timeout=5) as r:
        assert r.read().decode() == SPEC.read_text()


def test_schemathesis_finds_nothing(server, tmp_path):
    # One worker: schemathesis's threads race in CPython 3.11's ast.parse (seen here as
    # "AST constructor recursion depth mismatch" from hypothesis).
    schemathesis = Path(sys.executable).with_name("schemathesis")
    run = subprocess.run(
        [str(schemathesis), "--config-file", str(ROOT / "tests/api/schemathesis.toml"), "run", str(SPEC),
         "--url", server, "--checks", "all", "--mode", "all", "--max-examples", "60", "--workers", "1",
         "--seed", "1", "--report-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=600, env={**os.environ, "EFFLOC_ADMIN_TOKEN": ADMIN_TOKEN},
        cwd=tmp_path)  # its example cache (.schemathesis/) goes there, not into the checkout
    summary = run.stdout[-6000:]
    print(summary)
    assert run.returncode == 0, summary
    assert "9 selected / 9 total" in run.stdout, "not every operation was tested"
