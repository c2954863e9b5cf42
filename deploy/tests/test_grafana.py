"""The Grafana dashboard: loadable JSON whose every query names metrics the service
exports (or rules.yml records), and returns data from a real Prometheus."""

import json
import re

import pytest
from conftest import DEPLOY, get, load_yaml, post_frame, query, wait_for

DASHBOARD = json.loads((DEPLOY / "grafana/effloc-dashboard.json").read_text())
TARGETS = [(panel["title"], t["expr"]) for panel in DASHBOARD["panels"] for t in panel["targets"]]
NAME = re.compile(r"\b(effloc(?:_[a-z0-9]+)+|effloc:[a-z0-9_:]+)\b")


def live(expr: str) -> str:
    """What Grafana sends for the variables: all jobs, a 30 s rate window."""
    return expr.replace('job=~"$job"', 'job=~".*"').replace("$__rate_interval", "30s")


def test_the_dashboard_is_well_formed():
    assert DASHBOARD["uid"] == "effloc" and DASHBOARD["schemaVersion"] >= 36
    ids = [p["id"] for p in DASHBOARD["panels"]]
    assert len(ids) == len(set(ids))
    variables = {v["name"]: v for v in DASHBOARD["templating"]["list"]}
    assert variables["datasource"]["type"] == "datasource" and variables["datasource"]["query"] == "prometheus"
    for panel in DASHBOARD["panels"]:
        g = panel["gridPos"]
        assert g["x"] + g["w"] <= 24 and g["w"] > 0 and g["h"] > 0, panel["title"]
        assert panel["datasource"] == {"type": "prometheus", "uid": "${datasource}"}
        assert panel["targets"], panel["title"]
        assert len({t["refId"] for t in panel["targets"]}) == len(panel["targets"])
    titles = " ".join(p["title"].lower() for p in DASHBOARD["panels"])
    for wanted in ("status", "latency", "stage", "batch", "queue", "ready"):
        assert wanted in titles, wanted


def test_every_query_names_what_the_service_exports(effloc):
    _, body = get(f"{effloc}/metrics")
    families = set(re.findall(r"^# TYPE (\S+) (\w+)", body.decode(), re.M))
    exported = set()
    for name, kind in families:
        exported |= {name} | ({f"{name}_bucket", f"{name}_sum", f"{name}_count"} if kind == "histogram" else set())
    recorded = {r["record"] for g in load_yaml(DEPLOY / "prometheus/rules.yml")[0]["groups"] for r in g["rules"]
                if "record" in r}
    for title, expr in TARGETS:
        names = set(NAME.findall(expr))
        assert names, f"{title}: {expr}"
        unknown = names - exported - recorded
        assert not unknown, f"{title}: {sorted(unknown)} is not exported by effloc"


@pytest.mark.parametrize("title,expr", TARGETS, ids=[f"{t}: {e[:40]}" for t, e in TARGETS])
def test_every_query_returns_data_from_a_real_prometheus(effloc, prometheus, title, expr):
    def answered():
        post_frame(effloc)  # traffic, so that rates and quantiles have something to say
        result = query(prometheus, live(expr))
        return result if result and all(r["value"][1] != "NaN" for r in result) else None

    wait_for(f"{title}: {expr} returns numbers", answered, timeout=90)
