apiVersion: v1
kind: Service
metadata:
  name: effloc
  labels: {app.kubernetes.io/name: effloc}
spec:
  selector: {app.kubernetes.io/name: effloc}
  ports:
    - {name: http, port: 8080, targetPort: http, protocol: TCP, appProtocol: http}
    # gRPC over cleartext HTTP/2; gRPC clients balance per request only behind an
    # L7 proxy or with client-side balancing over a headless Service.
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: kubernetes.io/h2c}
    # /metrics and the admin routes (the ServiceMonitor scrapes this port; the
    # NetworkPolicy admits only Prometheus to it).
    - {name: admin, port: 9090, targetPort: admin, protocol: TCP, appProtocol: http}
