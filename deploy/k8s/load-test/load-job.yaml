# 256 swarms at the 5 Hz control rate for two minutes through the router,
# each Act with the 200 ms deadline; the latency report (coordinated-omission
# corrected percentiles, deadline misses, FALLBACK answers, errors) is the
# pod's log (and /out/load.json while the pod exists). sim-client exits
# non-zero when it cannot connect; failed calls are counted in the report
# by status code, not turned into an exit status.
apiVersion: batch/v1
kind: Job
metadata:
  name: picket-load
  labels:
    app.kubernetes.io/name: picket-load
    app.kubernetes.io/component: load-test
spec:
  backoffLimit: 0
  activeDeadlineSeconds: 900
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: picket-load
        app.kubernetes.io/component: load-test
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: sim-client
          image: picket
          imagePullPolicy: IfNotPresent
          command: ["sim-client"]
          args:
            - load
            - --server
            - http://picket-router:50051
            - --swarms
            - "256"
            - --rate-hz
            - "5"
            - --duration-s
            - "120"
            - --deadline-ms
            - "200"
            - --connections
            - "8"
            - --json
            - /out/load.json
          env:
            - name: RUST_LOG
              value: warn
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: out
              mountPath: /out
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: out
          emptyDir:
            sizeLimit: 64Mi
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
