"""The Prometheus configuration and rules: promtool's checks and unit tests, then a real
Prometheus scraping a real effloc with the shipped files."""

import json
import math
import subprocess

from conftest import DEPLOY, get, post_frame, query, wait_for

PROMETHEUS = DEPLOY / "prometheus"


def promtool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["promtool", *args], cwd=PROMETHEUS, capture_output=True, text=True)


def test_promtool_accepts_the_config_and_the_rules():
    for args in (("check", "config", "prometheus.yml"), ("check", "rules", "rules.yml")):
        run = promtool(*args)
        assert run.returncode == 0, run.stdout + run.stderr


def test_every_alert_fires_on_its_series_and_not_on_a_healthy_pod():
    run = promtool("test", "rules", "rules_test.yml")
    assert run.returncode == 0, run.stdout + run.stderr
    tested = (PROMETHEUS / "rules_test.yml").read_text()
    alerts = [line.split(":", 1)[1].strip() for line in (PROMETHEUS / "rules.yml").read_text().splitlines()
              if line.strip().startswith("- alert:")]
    for alert in alerts:
        assert f"alertname: {alert}\n" in tested, f"{alert} has no firing case in rules_test.yml"


def test_a_real_prometheus_scrapes_effloc_and_records(effloc, prometheus):
    def traffic_seen():
        post_frame(effloc)  # keep traffic flowing, so rates are not 0
        up = query(prometheus, 'up{job="effloc"}')
        counted = query(prometheus, 'effloc_requests_total{job="effloc", endpoint="/v1/relocalize", status="200"}')
        rate = query(prometheus, 'effloc:requests:rate5m{status="200"}')
        return up and up[0]["value"][1] == "1" and counted and float(counted[0]["value"][1]) >= 10 and rate \
            and float(rate[0]["value"][1]) > 0

    wait_for("Prometheus sees effloc's traffic", traffic_seen, timeout=90)
    latency = query(prometheus, "effloc:request_duration_seconds:p99_5m")
    assert latency and 0 < float(latency[0]["value"][1]) < 10
    stages = {r["metric"]["stage"]: float(r["value"][1]) for r in query(prometheus, "effloc:stage_duration_seconds:p99_5m")}
    assert set(stages) == {"decode", "preprocess", "queue", "inference"}
    assert all(math.isfinite(v) and v > 0 for v in stages.values()), stages
    batch = query(prometheus, "effloc:batch_size:mean5m")
    assert batch and float(batch[0]["value"][1]) >= 1
    assert query(prometheus, "effloc_batch_size_count") and query(prometheus, "effloc_request_duration_seconds_count")
    admission = query(prometheus, "effloc:admission:ratio")
    assert admission and 0 <= float(admission[0]["value"][1]) < 0.5
    assert float(query(prometheus, "effloc:requests_overloaded:ratio_rate5m")[0]["value"][1]) == 0
    # The default model has a scene index: its poses' confidence is recorded per scene.
    score = query(prometheus, "effloc:confidence_score:p50_30m")
    assert score and score[0]["metric"]["scene"] == "synthetic-room" and 0 <= float(score[0]["value"][1]) <= 1
    out_of_scene = query(prometheus, "effloc:out_of_scene:ratio_rate30m")
    assert out_of_scene and 0 <= float(out_of_scene[0]["value"][1]) <= 1
    status, body = get(f"{prometheus}/api/v1/rules")
    groups = json.loads(body)["data"]["groups"]
    rules = [rule for group in groups for rule in group["rules"]]
    assert status == 200 and len(rules) == 17 and all(r["health"] == "ok" for r in rules), rules
    firing = [r["name"] for r in rules if r["type"] == "alerting" and r["state"] != "inactive"]
    assert firing == [], f"a healthy effloc raised {firing}"
