# The trainer's checkpoints and logged episodes (MCAP files from sim-client
# record or the fleet). Kept when the trainer is replaced or scaled to 0.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: picket-trainer-data
  labels:
    app.kubernetes.io/name: picket-trainer
    app.kubernetes.io/component: trainer
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 20Gi
