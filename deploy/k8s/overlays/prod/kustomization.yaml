# Picket in production: namespace picket, at least three policy pods spread
# over nodes and zones, Guaranteed QoS, the image from the registry, and the
# admin token from a file the operator supplies (never committed):
#
#   head -c 32 /dev/urandom | base64 > deploy/k8s/overlays/prod/admin-token
#   kubectl apply -k deploy/k8s/overlays/prod
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: picket

resources:
  - namespace.yaml
  - ../../base

labels:
  - pairs:
      app.kubernetes.io/instance: picket
    includeSelectors: false

secretGenerator:
  - name: picket-admin-token
    files:
      - token=admin-token

images:
  - name: picket
    newName: registry.example.com/picket/picket
    newTag: 0.1.0

patches:
  - path: policy-prod.yaml
  - path: router-prod.yaml
  - target:
      kind: HorizontalPodAutoscaler
      name: picket-policy
    patch: |-
      - op: replace
        path: /spec/minReplicas
        value: 3
      - op: replace
        path: /spec/maxReplicas
        value: 12
