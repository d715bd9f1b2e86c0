apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: picket-router
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: picket-router
