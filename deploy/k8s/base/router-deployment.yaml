# Envoy, the router in front of the policy pods (config: envoy.yaml, the
# picket-router-config ConfigMap). Stateless: any router replica computes
# the same hash for the same swarm, so routers scale freely.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: picket-router
  labels:
    app.kubernetes.io/name: picket-router
    app.kubernetes.io/component: router
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: picket-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: picket-router
        app.kubernetes.io/component: router
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsNonRoot: true
        # The envoy user of the official image.
        runAsUser: 101
        runAsGroup: 101
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: picket-router
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.34.1
          imagePullPolicy: IfNotPresent
          command: ["envoy"]
          args:
            - --config-path
            - /etc/envoy/envoy.yaml
            - --disable-hot-restart
            - --log-level
            - info
          ports:
            - name: grpc
              containerPort: 8080
              protocol: TCP
            - name: ready
              containerPort: 8081
              protocol: TCP
          readinessProbe:
            httpGet:
              path: /ready
              port: ready
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/envoy
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: picket-router-config
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
