#!/usr/bin/env python3
"""Write kubernetes/prometheusrule.yaml from rules.yml: the same groups as a Prometheus
Operator PrometheusRule, so both deployments load one set of rules. The tests fail
when the two differ; rerun this after editing rules.yml:

    python3 deploy/prometheus/to-prometheusrule.py
"""

from pathlib import Path

HERE = Path(__file__).resolve().parent
HEADER = """\
# Generated from deploy/prometheus/rules.yml by deploy/prometheus/to-prometheusrule.py:
# edit rules.yml, then rerun it.
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: effloc
  labels: {app.kubernetes.io/name: effloc}
spec:
"""


def render() -> str:
    body = [line for line in (HERE / "rules.yml").read_text().splitlines() if not line.startswith("#")]
    return HEADER + "".join(f"  {line}\n" if line.strip() else "\n" for line in body)


if __name__ == "__main__":
    (HERE.parent / "kubernetes" / "prometheusrule.yaml").write_text(render())
