# The policy service. Per-swarm sessions live in one replica's memory, so
# every tick of a swarm must reach the same pod: clients call the Envoy
# router (picket-router), which hashes x-swarm-id over these pods. Nothing
# else should call port 50051 directly in a multi-replica deployment.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: picket-policy
  labels:
    app.kubernetes.io/name: picket-policy
    app.kubernetes.io/component: policy
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: picket-policy
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # One pod at a time: each replacement moves only that pod's swarms.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: picket-policy
        app.kubernetes.io/component: policy
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      # drain_timeout_s (10 s) after SIGTERM, plus the preStop pause.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: picket-policy
      containers:
        - name: picket-service
          image: picket
          imagePullPolicy: IfNotPresent
          command: ["picket-service", "serve", "--config", "/etc/picket/service.toml"]
          env:
            # The admin API (hot reload, overrides) on its own listener, with
            # a bearer token read from the mounted Secret. These two land with
            # the admin issue; until then the service ignores them (clap reads
            # only the PICKET_* variables it declares), so this Deployment
            # runs on today's binary too.
            - name: PICKET_ADMIN_LISTEN
              value: "0.0.0.0:50052"
            - name: PICKET_ADMIN_TOKEN_FILE
              value: /var/run/secrets/picket-admin/token
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: admin
              containerPort: 50052
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          # Native gRPC probes (grpc.health.v1). Liveness asks for the
          # server as a whole (""), which stays SERVING while draining;
          # readiness asks for the policy service, which turns NOT_SERVING
          # at SIGTERM, so a draining pod leaves the endpoints at once.
          startupProbe:
            grpc:
              port: 50051
              service: picket.policy.v1.PolicyService
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: picket.policy.v1.PolicyService
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # Keep serving while the endpoint removal reaches Envoy (its DNS
            # refresh is 5 s and its health check 5 s) before SIGTERM starts
            # the drain.
            preStop:
              exec:
                command: ["sleep", "8"]
          resources:
            # inference_threads = 0: one inference worker per core the
            # cgroup quota allows (two here), beside the gRPC runtime; one
            # core requested, two allowed for bursts.
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/picket
              readOnly: true
            - name: admin-token
              mountPath: /var/run/secrets/picket-admin
              readOnly: true
            - name: state
              mountPath: /var/lib/picket
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: picket-service-config
        - name: admin-token
          secret:
            secretName: picket-admin-token
            defaultMode: 0440
        # Checkpoints pushed through the admin API are kept here for the
        # pod's life; a new pod starts from the image's checkpoint (see
        # "Rolling out new weights" in deploy/README.md).
        - name: state
          emptyDir:
            sizeLimit: 2Gi
        # The admin API stages a pushed checkpoint in the temporary
        # directory before validating it: room for one upload.
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
