# Scale on CPU. Every change of the replica set moves about 1/N of the swarms
# to another pod (ring hash), each losing its context window for a few
# seconds (deploy/README.md), so scaling is deliberately slow: up by at most
# two pods a minute, down by one pod every five minutes after ten calm ones.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: picket-policy
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: picket-policy
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 60
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 60
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
