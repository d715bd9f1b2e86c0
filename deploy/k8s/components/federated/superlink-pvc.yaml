# The SuperLink's state (--database: runs, nodes, messages) and the shore's
# rounds (each round's global weights, checkpoint, evaluation): a restarted
# SuperLink or ServerApp resumes from them.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: picket-superlink-data
  labels:
    app.kubernetes.io/name: picket-superlink
    app.kubernetes.io/component: federated
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 10Gi
