apiVersion: apps/v1
kind: Deployment
metadata:
  name: picket-router
spec:
  replicas: 1
  template:
    spec:
      containers:
        - name: envoy
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
