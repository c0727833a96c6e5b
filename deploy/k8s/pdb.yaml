apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: strm
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: strm, app.kubernetes.io/component: localizer}
