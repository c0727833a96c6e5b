apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: strm
  labels: {app.kubernetes.io/name: strm}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: strm}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 65}
  behavior:
    scaleDown:
      # A scale-down drains streams (they resume elsewhere); do it slowly.
      stabilizationWindowSeconds: 300
      policies: [{type: Pods, value: 1, periodSeconds: 60}]
