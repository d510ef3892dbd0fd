# What the robots connect to: policystop.<namespace>.svc:50051 (gRPC over TLS). A plain ClusterIP
# is right here, unlike in front of the replicas: pinning a robot's connection to one balancer
# pod costs nothing, since that pod spreads the robot's streams over every replica. For robots
# outside the cluster make it `type: LoadBalancer` (or NodePort) in an overlay.
apiVersion: v1
kind: Service
metadata:
  name: policystop
  labels:
    app.kubernetes.io/name: policystop-balancer
    app.kubernetes.io/component: balancer
    app.kubernetes.io/part-of: policystop
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: policystop-balancer
    app.kubernetes.io/part-of: policystop
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
