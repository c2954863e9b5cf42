apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: effloc
  labels: {app.kubernetes.io/name: effloc}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: effloc}
