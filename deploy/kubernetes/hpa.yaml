# Scale on CPU: a saturated pod uses ~1.8 of its 2 requested cores (measured), so 70%
# is reached well before the queue fills and requests are refused with 503.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: effloc
  labels: {app.kubernetes.io/name: effloc}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: effloc}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies: [{type: Pods, value: 2, periodSeconds: 30}]
    scaleDown:
      stabilizationWindowSeconds: 300
      policies: [{type: Pods, value: 1, periodSeconds: 60}]
