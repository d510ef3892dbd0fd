# Voluntary disruptions (node drains, upgrades) take one replica at a time: its robots fail
# closed, reconnect through the balancer and replay on another replica (docs/kubernetes.md).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: policystop-server
  labels:
    app.kubernetes.io/name: policystop-server
    app.kubernetes.io/part-of: policystop
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: policystop-server
      app.kubernetes.io/part-of: policystop
