# The trainer: learns from logged episodes kept on its volume and pushes each
# accepted checkpoint to every policy pod's admin API (port 50052, bearer
# token from the same Secret the service checks).
#
# NOT RUNNABLE YET, hence replicas 0: `trainer train` (issue 4) and its
# `--push URL --push-token-file PATH` flags (the admin issue) do not exist in
# today's trainer, which only has `trainer init`. Scale to 1 when both land.
# One replica at most: the volume is ReadWriteOnce, so Recreate, not rolling.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: picket-trainer
  labels:
    app.kubernetes.io/name: picket-trainer
    app.kubernetes.io/component: trainer
spec:
  replicas: 0
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: picket-trainer
  strategy:
    type: Recreate
  template:
    metadata:
      labels:
        app.kubernetes.io/name: picket-trainer
        app.kubernetes.io/component: trainer
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: trainer
          image: picket
          imagePullPolicy: IfNotPresent
          workingDir: /var/lib/picket
          command: ["trainer"]
          args:
            - train
            # The headless Service name: it resolves to every policy pod.
            - --push
            - http://picket-policy:50052
            - --push-token-file
            - /var/run/secrets/picket-admin/token
          env:
            - name: RUST_LOG
              value: info
            # candle trains faster with glibc's allocator kept from trimming
            # (shared/notes/measurements.md).
            - name: MALLOC_MMAP_THRESHOLD_
              value: "1073741824"
            - name: MALLOC_TRIM_THRESHOLD_
              value: "1073741824"
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 12Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # checkpoints/ and episodes/ (MCAP) live here.
            - name: data
              mountPath: /var/lib/picket
            - name: admin-token
              mountPath: /var/run/secrets/picket-admin
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: picket-trainer-data
        - name: admin-token
          secret:
            secretName: picket-admin-token
            defaultMode: 0440
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
