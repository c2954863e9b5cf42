"""docker-compose.yaml: valid against the Compose specification, wired to the files
this repository ships."""

import subprocess
import sys

from conftest import DEPLOY, ROOT, load_yaml

COMPOSE = ROOT / "docker-compose.yaml"


def check(path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec",
                           str(path)], capture_output=True, text=True)


def test_compose_file_is_valid_against_the_compose_spec(tmp_path):
    run = check(COMPOSE)
    assert run.returncode == 0, run.stdout + run.stderr
    broken = tmp_path / "docker-compose.yaml"
    broken.write_text(COMPOSE.read_text().replace("stop_grace_period:", "stop_grace_periods:"))
    assert check(broken).returncode != 0


def test_compose_wires_effloc_prometheus_and_grafana():
    services = load_yaml(COMPOSE)[0]["services"]
    assert set(services) == {"effloc", "prometheus", "grafana"}
    for name, service in services.items():
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            assert (ROOT / source).exists(), f"{name} mounts {source}, which does not exist"
    prometheus = load_yaml(DEPLOY / "prometheus/prometheus.yml")[0]
    targets = [t for job in prometheus["scrape_configs"] for c in job["static_configs"] for t in c["targets"]]
    # Prometheus scrapes the admin listener, which is not published; the API is.
    admin_port = services["effloc"]["environment"]["EFFLOC_ADMIN_ADDR"].rsplit(":", 1)[1]
    assert targets == [f"effloc:{admin_port}"] and "8080:8080" in services["effloc"]["ports"]
    assert not any(admin_port in port for port in services["effloc"]["ports"])
    datasource = load_yaml(DEPLOY / "grafana/provisioning/datasources/prometheus.yaml")[0]["datasources"][0]
    assert datasource["url"] == "http://prometheus:9090"
    # Prometheus and Grafana (anonymous viewers) are published on loopback only.
    for name in ("prometheus", "grafana"):
        assert all(port.startswith("127.0.0.1:") for port in services[name]["ports"]), services[name]["ports"]
    assert services["effloc"]["build"]["dockerfile"] == "Dockerfile"
