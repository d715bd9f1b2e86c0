# Flower's SuperLink, the shore of federated training. One replica: its
# state database is a file on a ReadWriteOnce volume, so Recreate.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: picket-superlink
  labels:
    app.kubernetes.io/name: picket-superlink
    app.kubernetes.io/component: federated
spec:
  replicas: 1
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: picket-superlink
  strategy:
    type: Recreate
  template:
    metadata:
      labels:
        app.kubernetes.io/name: picket-superlink
        app.kubernetes.io/component: federated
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
        - name: superlink
          image: picket-federated
          imagePullPolicy: IfNotPresent
          workingDir: /var/lib/picket-fed
          command: ["flower-superlink"]
          args:
            - --database
            - /var/lib/picket-fed/superlink.db
            - --host
            - 0.0.0.0
            - --port
            - "9092"
            # The ServerApp's dependencies are in the image: nothing is
            # installed at run time.
            - --disable-runtime-dependency-installation
            - --ssl-certfile
            - /var/run/secrets/picket-superlink-tls/tls.crt
            - --ssl-keyfile
            - /var/run/secrets/picket-superlink-tls/tls.key
            - --ssl-ca-certfile
            - /var/run/secrets/picket-superlink-tls/ca.crt
          env:
            - name: FLWR_TELEMETRY_ENABLED
              value: "0"
            - name: FLWR_HOME
              value: /var/lib/picket-fed/flwr
            - name: RAYON_NUM_THREADS
              value: "1"
            # The ServerApp's pushes (picket-service admin upload) read it.
            - name: PICKET_ADMIN_TOKEN_FILE
              value: /var/run/secrets/picket-admin/token
          ports:
            - name: flower
              containerPort: 9092
          readinessProbe:
            tcpSocket:
              port: flower
            periodSeconds: 10
          livenessProbe:
            tcpSocket:
              port: flower
            initialDelaySeconds: 20
            periodSeconds: 20
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 6Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/picket-fed
            - name: tls
              mountPath: /var/run/secrets/picket-superlink-tls
              readOnly: true
            - name: admin-token
              mountPath: /var/run/secrets/picket-admin
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: picket-superlink-data
        - name: tls
          secret:
            secretName: picket-superlink-tls
            defaultMode: 0440
        - name: admin-token
          secret:
            secretName: picket-admin-token
            defaultMode: 0440
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
