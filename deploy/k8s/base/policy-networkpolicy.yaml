# Who may reach the policy pods: the routers on the policy port (clients go
# through them, so swarms stay on their pod), the trainer on the admin port
# (bearer token besides), anyone on the metrics port. Kubelet's gRPC probes
# come from the node, which NetworkPolicy implementations let through.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: picket-policy
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: picket-policy
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: picket-router
      ports:
        - port: grpc
          protocol: TCP
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: picket-trainer
      ports:
        - port: admin
          protocol: TCP
    - ports:
        - port: metrics
          protocol: TCP
