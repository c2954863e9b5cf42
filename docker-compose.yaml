# effloc with a Prometheus scraping it and a Grafana showing the dashboard, for a
# local look:   docker compose up --build   then
#   http://localhost:8080/v1/relocalize (POST a JPEG or PNG), :50051 gRPC,
#   http://localhost:9090 (Prometheus: targets, rules, alerts),
#   http://localhost:3000 (Grafana, dashboard "effloc"; anonymous viewer).
# What is published where: the API on every interface (it is what clients call); the
# admin listener (/metrics, the operator's model list, reloads) on the compose network
# only, where Prometheus scrapes it; Prometheus and Grafana (anonymous viewers) on
# loopback only. The API is open and reloads are off here (no token files): for more
# than a local look, give EFFLOC_API_TOKEN_FILE and EFFLOC_ADMIN_TOKEN_FILE from
# secrets, as deploy/kubernetes does.
# Serve your own scenes: mount a folder of exports at /models instead (one
# *.onnx per scene; added or replaced files are loaded while serving).
name: effloc
services:
  effloc:
    build: {context: ., dockerfile: Dockerfile}
    image: effloc:0.1.0
    ports: ["8080:8080", "50051:50051"]
    environment:
      EFFLOC_MODELS: /models
      EFFLOC_ADMIN_ADDR: 0.0.0.0:9091
    volumes:
      - ./models/zoo/synthetic-room.onnx:/models/effloc.onnx:ro
    read_only: true
    tmpfs: [/tmp]
    stop_grace_period: 30s
    healthcheck:
      test: ["CMD", "effloc", "probe", "http://127.0.0.1:8080/readyz"]
      interval: 5s
      timeout: 2s
      retries: 3
      start_period: 30s

  prometheus:
    image: prom/prometheus:v2.53.0
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.retention.time=2d"]
    ports: ["127.0.0.1:9090:9090"]
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./deploy/prometheus/rules.yml:/etc/prometheus/rules.yml:ro
    depends_on: [effloc]

  grafana:
    image: grafana/grafana:11.1.0
    ports: ["127.0.0.1:3000:3000"]
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/effloc-dashboard.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/effloc-dashboard.json:/var/lib/grafana/dashboards/effloc-dashboard.json:ro
    depends_on: [prometheus]
