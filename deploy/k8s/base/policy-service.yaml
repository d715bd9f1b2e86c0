# Headless: no virtual IP, the DNS name resolves to every ready pod. Envoy's
# STRICT_DNS cluster reads these addresses and hashes swarms over them; the
# trainer pushes checkpoints to the admin port of every address.
apiVersion: v1
kind: Service
metadata:
  name: picket-policy
  labels:
    app.kubernetes.io/name: picket-policy
    app.kubernetes.io/component: policy
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: picket-policy
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: admin
      port: 50052
      targetPort: admin
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9464
      targetPort: metrics
      protocol: TCP
