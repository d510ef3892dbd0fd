apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: policystop-balancer
  labels:
    app.kubernetes.io/name: policystop-balancer
    app.kubernetes.io/part-of: policystop
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: policystop-balancer
      app.kubernetes.io/part-of: policystop
