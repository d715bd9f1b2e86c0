apiVersion: apps/v1
kind: Deployment
metadata:
  name: picket-policy
spec:
  replicas: 1
  template:
    spec:
      containers:
        - name: picket-service
          env:
            - name: RUST_LOG
              value: info,service=debug
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 1Gi
