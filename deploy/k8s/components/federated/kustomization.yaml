# Federated training's shore side (issue 29), a Kustomize Component an
# overlay adds with `components: [../../components/federated]`: Flower's
# SuperLink with its state database and the shore's rounds on a volume,
# behind a Service the boats' SuperNodes reach. The ServerApp runs in the
# SuperLink's pod (subprocess isolation): it is started by `flwr run` from
# an operator's machine (deploy/README.md, "Federated training"), and pushes
# each round that passes its evaluation to the policy pods' admin API.
#
# The base runs the SuperLink with TLS from the Secret
# picket-superlink-tls (tls.crt, tls.key, ca.crt), which the overlay
# provides; the dev overlay runs it without TLS inside the cluster.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

resources:
  - superlink-deployment.yaml
  - superlink-service.yaml
  - superlink-pvc.yaml

images:
  - name: picket-federated
    newTag: 0.1.0
