# Where the boats' SuperNodes (and `flwr run`) reach the SuperLink.
apiVersion: v1
kind: Service
metadata:
  name: picket-superlink
  labels:
    app.kubernetes.io/name: picket-superlink
    app.kubernetes.io/component: federated
spec:
  selector:
    app.kubernetes.io/name: picket-superlink
  ports:
    - name: flower
      port: 9092
      targetPort: flower
