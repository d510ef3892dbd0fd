# Headless: no virtual IP, the DNS name resolves to the ready replicas' pod IPs (a replica that is
# not ready, still warming up or draining, is left out). The balancer resolves it through kube-dns
# (balancer-configmap.yaml, `server-template`); nothing else should connect here.
apiVersion: v1
kind: Service
metadata:
  name: policystop-server-headless
  labels:
    app.kubernetes.io/name: policystop-server
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: policystop
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: policystop-server
    app.kubernetes.io/part-of: policystop
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9464
      targetPort: metrics
      protocol: TCP
