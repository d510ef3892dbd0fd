# Replicas follow CPU (docs/kubernetes.md, "Sizing and the autoscaler").
#
# Target 50 % of the 2 requested CPUs, i.e. about one core per replica on average. From
# BENCHMARKS.md ("Concurrent sessions at 10 Hz" and the time-indexed kinds, server CPU % of a
# 2-core VM): every row that met p99 <= 10 ms used at most 96 % (cnn_ensemble, 64 sessions),
# every row at 120 % or more missed it, and one row missed it at 58 % (mlp_ensemble, default
# flags, p99 11.5 ms). CPU is a proxy: watch policystop_step_latency_seconds as well.
#
# A new replica only takes new streams (an episode's stream stays where it began, about 20 s at
# 10 Hz), so load moves to it as episodes end. Scaling down drains a replica and ends the streams
# it still holds after its preStop pause (fail-closed STOP, reconnect and replay): scale down
# slowly, one replica per 10 minutes after 15 minutes of low load; overlays may disable it.
# maxReplicas must stay <= the balancer's server-template slots (16, balancer-configmap.yaml).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: policystop-server
  labels:
    app.kubernetes.io/name: policystop-server
    app.kubernetes.io/part-of: policystop
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: policystop-server
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 50
  behavior:
    scaleUp:
      # A replica needs its start-up (load, verify, warm up) before it helps: add up to 2 a minute.
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 900
      policies:
        - type: Pods
          value: 1
          periodSeconds: 600
