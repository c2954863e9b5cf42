# For the Prometheus Operator: scrape every effloc pod behind the Service.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: effloc
  labels: {app.kubernetes.io/name: effloc}
spec:
  selector:
    matchLabels: {app.kubernetes.io/name: effloc}
  endpoints:
    - port: admin
      path: /metrics
      interval: 15s
      scrapeTimeout: 5s
