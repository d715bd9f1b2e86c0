apiVersion: v1
kind: Namespace
metadata:
  name: picket
  labels:
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
