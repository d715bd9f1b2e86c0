# Picket for development: one policy pod and one router in namespace
# picket-dev, the image as built locally (docker build -f deploy/Dockerfile
# -t picket:0.1.0 .), a fixed admin token that is NOT a secret.
#
#   kubectl apply -k deploy/k8s/overlays/dev
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: picket-dev

resources:
  - namespace.yaml
  - ../../base

# Federated training's SuperLink (deploy/k8s/components/federated), here
# without TLS: dev has no certificate, and nothing outside the cluster
# connects to it.
components:
  - ../../components/federated

labels:
  - pairs:
      app.kubernetes.io/instance: picket-dev
    includeSelectors: false

secretGenerator:
  - name: picket-admin-token
    literals:
      - token=dev-admin-token-not-a-secret

images:
  - name: picket
    newName: picket
    newTag: 0.1.0
  - name: picket-federated
    newName: picket-federated
    newTag: 0.1.0

patches:
  - path: policy-dev.yaml
  - path: router-dev.yaml
  - target:
      kind: HorizontalPodAutoscaler
      name: picket-policy
    patch: |-
      - op: replace
        path: /spec/minReplicas
        value: 1
      - op: replace
        path: /spec/maxReplicas
        value: 2
  - target:
      kind: Deployment
      name: picket-superlink
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/args
        value: ["--database", "/var/lib/picket-fed/superlink.db", "--host", "0.0.0.0", "--port", "9092",
                "--disable-runtime-dependency-installation", "--insecure"]
      - op: remove
        path: /spec/template/spec/containers/0/volumeMounts/1
      - op: remove
        path: /spec/template/spec/volumes/1
