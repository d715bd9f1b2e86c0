# What fleet controllers and sim-client call: picket-router:50051 (plain
# HTTP/2 gRPC, x-swarm-id header on every call).
apiVersion: v1
kind: Service
metadata:
  name: picket-router
  labels:
    app.kubernetes.io/name: picket-router
    app.kubernetes.io/component: router
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: picket-router
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
