# Prometheus scraping effloc: the configuration docker-compose.yaml runs, and the one
# the tests run against a real effloc (with the target and intervals rewritten).
# On Kubernetes with the Prometheus Operator use kubernetes/servicemonitor.yaml and
# load rules.yml as a PrometheusRule instead.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: effloc
    metrics_path: /metrics
    static_configs:
      # effloc's admin listener (EFFLOC_ADMIN_ADDR in docker-compose.yaml).
      - targets: ["effloc:9091"]
