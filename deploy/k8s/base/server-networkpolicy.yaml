# The replicas speak plaintext h2c (TLS terminates at the balancer, secrets.yaml): only the
# balancer may reach the gRPC port. The kubelet's probes come from the node, which a NetworkPolicy
# never blocks. Metrics (counts and latencies only, SECURITY.md) are open to the cluster: narrow
# the second rule to your Prometheus' namespace in an overlay. Needs a CNI that enforces
# NetworkPolicy; without one this object is accepted and does nothing.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: policystop-server
  labels:
    app.kubernetes.io/name: policystop-server
    app.kubernetes.io/part-of: policystop
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: policystop-server
      app.kubernetes.io/part-of: policystop
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: policystop-balancer
              app.kubernetes.io/part-of: policystop
      ports:
        - protocol: TCP
          port: 50051
    - from:
        - namespaceSelector: {}
      ports:
        - protocol: TCP
          port: 9464
