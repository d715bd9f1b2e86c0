# Picket on Kubernetes, the base: the policy service (Deployment, headless
# Service, HPA, PDB, config), the Envoy router that keeps every swarm on one
# replica by hashing x-swarm-id, and the trainer with its volume. The admin
# token Secret is made by each overlay (dev: a fixed dev token; prod: from a
# file the operator supplies), so the base is rendered and validated but not
# applied alone.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

labels:
  - pairs:
      app.kubernetes.io/part-of: picket
    includeSelectors: false

resources:
  - policy-deployment.yaml
  - policy-service.yaml
  - policy-hpa.yaml
  - policy-pdb.yaml
  - policy-networkpolicy.yaml
  - router-deployment.yaml
  - router-service.yaml
  - router-pdb.yaml
  - trainer-deployment.yaml
  - trainer-pvc.yaml

configMapGenerator:
  - name: picket-service-config
    files:
      - service.toml
  - name: picket-router-config
    files:
      - envoy.yaml

images:
  - name: picket
    newTag: 0.1.0
