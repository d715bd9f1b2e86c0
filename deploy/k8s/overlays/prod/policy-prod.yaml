apiVersion: apps/v1
kind: Deployment
metadata:
  name: picket-policy
spec:
  replicas: 3
  template:
    spec:
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: picket-policy
      containers:
        - name: picket-service
          # Guaranteed QoS: requests equal limits, so the pod is the last
          # to be evicted and its inference thread is not throttled below
          # what was asked for.
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 2Gi
