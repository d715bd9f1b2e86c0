apiVersion: v1
kind: Namespace
metadata:
  name: picket-dev
  labels:
    # The restricted Pod Security Standard: every pod here already meets it.
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
