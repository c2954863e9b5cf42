# Grafana provisioning for docker-compose.yaml: load the effloc dashboard from disk.
apiVersion: 1
providers:
  - name: effloc
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards
