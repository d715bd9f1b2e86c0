apiVersion: apps/v1
kind: Deployment
metadata:
  name: picket-router
spec:
  replicas: 3
