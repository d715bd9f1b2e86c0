# Voluntary disruptions (node drains) take one policy pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: picket-policy
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: picket-policy
