"""The container image's runtime stage, assembled in a debootstrapped Debian root and
served from it as the image's user (deploy/runtime-check.py), and a build that needs
no PyTorch."""

import json
import re
import subprocess
import sys
import time

from conftest import DEPLOY, ROOT, load_yaml


def test_the_runtime_stage_serves_from_a_bare_debian_root():
    started = time.monotonic()
    run = subprocess.run([sys.executable, str(DEPLOY / "runtime-check.py")], capture_output=True, text=True,
                         timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout)
    pod = load_yaml(DEPLOY / "kubernetes/deployment.yaml")[0]["spec"]["template"]["spec"]
    assert (result["uid"], result["gid"]) == (pod["securityContext"]["runAsUser"], pod["securityContext"]["runAsGroup"])
    assert result["model"]["trained"] and result["model"]["scene"] == "synthetic-room"
    assert result["exit_code"] == 0 and "ro" in result["root_mount"].split(",")
    assert len(result["copied"]) == 3
    # The health check is the binary's own probe; the image carries no HTTP client.
    assert result["healthcheck"][:2] == ["effloc", "probe"], result["healthcheck"]
    assert result["http_clients"] == [], result["http_clients"]
    print(f"runtime check: {time.monotonic() - started:.1f} s; {run.stderr.strip()}")


def test_the_build_installs_no_pytorch():
    dockerfile = (ROOT / "Dockerfile").read_text()
    runs = " ".join(re.findall(r"^RUN (.*(?:\\\n.*)*)", dockerfile, re.M))
    assert "scripts/setup.sh" in runs
    for forbidden in ("--python", "--test", "requirements.txt", "torch"):
        assert forbidden not in runs, forbidden
    setup = (ROOT / "scripts/setup.sh").read_text()
    assert 'if [ "$WITH_PYTHON" = 1 ]' in setup  # the venv (PyTorch) only with --python / --test
