# The in-cluster load test: `sim-client load` as a Job against the router,
# in the namespace of the deployment under test (its short service names).
#
#   kubectl -n picket-dev create -k deploy/k8s/load-test
#   kubectl -n picket-dev logs -f job/picket-load
#   kubectl -n picket-dev delete job picket-load     # before the next run
#
# Kept out of the overlays: a Job is immutable and runs once, so it is
# created on demand rather than applied with the deployment.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

labels:
  - pairs:
      app.kubernetes.io/part-of: picket
    includeSelectors: false

resources:
  - load-job.yaml

images:
  - name: picket
    newTag: 0.1.0
