"""A real effloc and a real Prometheus scraping it with the shipped configuration."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
BINARY = ROOT / "target/release/effloc"
FRAME = ROOT / "tests/fixtures/street_640x480_q90.jpg"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url: str, timeout: float = 5) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def post_frame(base: str) -> dict:
    request = urllib.request.Request(f"{base}/v1/relocalize", data=FRAME.read_bytes(), method="POST",
                                     headers={"Content-Type": "image/jpeg"})
    with urllib.request.urlopen(request, timeout=10) as r:
        return json.loads(r.read())


def wait_for(what: str, condition, timeout: float = 60, process: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout
    while True:
        if process is not None and process.poll() is not None:
            raise AssertionError(f"{what}: the process exited with {process.returncode}")
        try:
            value = condition()
            if value:
                return value
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.2)


def load_yaml(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


@pytest.fixture(scope="session")
def effloc(tmp_path_factory):
    """The release binary serving the trained default model on free loopback ports."""
    assert BINARY.is_file(), f"{BINARY}: build it first (scripts/setup.sh)"
    port, grpc_port = free_port(), free_port()
    log = open(tmp_path_factory.mktemp("effloc") / "effloc.log", "w")
    process = subprocess.Popen([str(BINARY), "serve", "--model", str(ROOT / "models/zoo/synthetic-room.onnx"),
                                "--addr", f"127.0.0.1:{port}", "--grpc-addr", f"127.0.0.1:{grpc_port}"],
                               stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "EFFLOC_LOG_FORMAT": "json"})
    base = f"http://127.0.0.1:{port}"
    wait_for("effloc /readyz", lambda: get(f"{base}/readyz")[0] == 200, process=process)
    yield base
    process.terminate()
    assert process.wait(timeout=30) == 0


@pytest.fixture(scope="session")
def prometheus(effloc, tmp_path_factory):
    """Debian's Prometheus with the shipped prometheus.yml and rules.yml; only the
    target (effloc on loopback) and the intervals (1 s, so the test is short) changed."""
    work = tmp_path_factory.mktemp("prometheus")
    config = yaml.safe_load((DEPLOY / "prometheus/prometheus.yml").read_text())
    config["global"].update(scrape_interval="1s", evaluation_interval="1s")
    config["rule_files"] = [str(DEPLOY / "prometheus" / f) for f in config["rule_files"]]
    job = next(j for j in config["scrape_configs"] if j["job_name"] == "effloc")
    job["static_configs"] = [{"targets": [urllib.parse.urlsplit(effloc).netloc]}]
    (work / "prometheus.yml").write_text(yaml.safe_dump(config))
    port = free_port()
    log = open(work / "prometheus.log", "w")
    process = subprocess.Popen(["prometheus", f"--config.file={work / 'prometheus.yml'}",
                                f"--storage.tsdb.path={work / 'data'}", f"--web.listen-address=127.0.0.1:{port}"],
                               stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for("prometheus /-/ready", lambda: get(f"{base}/-/ready")[0] == 200, process=process)
        yield base
    finally:
        process.terminate()
        process.wait(timeout=30)


def query(prometheus: str, expr: str) -> list[dict]:
    status, body = get(f"{prometheus}/api/v1/query?" + urllib.parse.urlencode({"query": expr}))
    answer = json.loads(body)
    assert status == 200 and answer["status"] == "success", f"{expr}: {answer}"
    return answer["data"]["result"]
