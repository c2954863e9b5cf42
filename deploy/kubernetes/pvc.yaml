# Where the scene models live. ReadOnlyMany lets every replica mount it; fill it from
# your training pipeline (models/effloc.onnx is what the pods serve).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: effloc-models
  labels: {app.kubernetes.io/name: effloc}
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests: {storage: 1Gi}
