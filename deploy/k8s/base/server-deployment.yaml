# policystop-server replicas (docs/server.md, docs/kubernetes.md).
#
# No spec.replicas: the HorizontalPodAutoscaler (server-hpa.yaml) owns the count; a replicas field
# here would reset it on every `kubectl apply`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: policystop-server
  labels:
    app.kubernetes.io/name: policystop-server
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: policystop
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: policystop-server
      app.kubernetes.io/part-of: policystop
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new replica must be loaded, verified and warmed up (ready) before an old one drains.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: policystop-server
        app.kubernetes.io/component: server
        app.kubernetes.io/part-of: policystop
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # Drain (docs/kubernetes.md, "Scaling down and rolling updates"): preStop pauses 30 s while
      # the pod, no longer ready, leaves the headless Service's DNS and so the balancer's servers:
      # no new stream reaches it, and the streams it holds (one per episode, at most 200 steps,
      # about 20 s at 10 Hz) mostly end on their own. Then SIGTERM: NOT_SERVING, the remaining
      # streams end with UNAVAILABLE after their in-flight step (the robot fails closed and
      # reconnects through the balancer), and the server waits up to shutdown_grace_ms (5 s,
      # server.toml) for connections. 30 + 5 s plus margin:
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
        runAsGroup: 65534
        # Group of the mounted Secret's files (mode 0440): readable by the server's user only.
        fsGroup: 65534
        seccompProfile:
          type: RuntimeDefault
      # Spread replicas over nodes so that one node's loss takes few robots' streams with it.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: policystop-server
              app.kubernetes.io/part-of: policystop
      containers:
        - name: server
          image: policystop/server:latest
          imagePullPolicy: IfNotPresent
          # The image's ENTRYPOINT is policystop-server. Flags win over the environment the image
          # sets and over server.toml (docs/server.md, "Configuration").
          args:
            - --config
            - /etc/policystop/config/server.toml
            - --models-dir
            - /models
            - --listen
            - 0.0.0.0:50051
            - --metrics-listen
            - 0.0.0.0:9464
            # JSON escapes the client-chosen episode ids and labels (SECURITY.md).
            - --log-format
            - json
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          # Native gRPC probes: grpc.health.v1.Health/Check for the service "" (plaintext, no
          # token: health is exempt). The server answers NOT_SERVING while it loads, verifies and
          # warms up the bundles, SERVING once that is done and at least one bundle serves, and
          # NOT_SERVING again from the start of shutdown. Health is answered on the gRPC runtime,
          # not by the inference workers, so a busy replica still answers.
          startupProbe:
            grpc:
              port: 50051
            # Up to 120 x 5 s = 10 min to load and warm up (the compose health check allows
            # 300 s; paper-sized bundle sets on a busy node take longer). A passing check ends
            # it at once.
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 120
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 2
            successThreshold: 1
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["/bin/sleep", "30"]
          # Sized from BENCHMARKS.md (2-core VM, one server with the bench bundles of every kind
          # loaded, policystop-loadgen on the same cores):
          # - memory: server RSS peak 238-334 MiB in every Rust row of "Concurrent sessions at
          #   10 Hz" (the six kinds, 64 and 256 sessions) and 332-374 MiB in the time-indexed
          #   kinds' run; "Resident memory per open session" stays under its 64 KiB + buffered
          #   steps target (a 200-step buffer is 25 KiB), i.e. at most ~89 MiB for the 1024
          #   sessions of server.toml. 1 GiB leaves about twice that.
          # - cpu: 2 inference workers x 1 intra-op thread are sized for 2 cores ("Thread-pool /
          #   intra-op sizing"); at 64 sessions the flows and the VAE already use 191-193 % of
          #   those 2 cores. Requests = limits (Guaranteed QoS, whole CPUs): a safety monitor's
          #   latency should not depend on its neighbours, and the static CPU manager can pin it.
          # How many robots one replica carries per detector kind: BENCHMARKS.md (and
          # docs/kubernetes.md, "Sizing").
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            runAsUser: 65534
            runAsGroup: 65534
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: config
              mountPath: /etc/policystop/config
              readOnly: true
            - name: auth
              mountPath: /etc/policystop/auth
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: policystop-models
            readOnly: true
        - name: config
          configMap:
            name: policystop-server-config
            items:
              - key: server.toml
                path: server.toml
        - name: auth
          secret:
            secretName: policystop-auth
            defaultMode: 0440
            items:
              - key: token
                path: token
        # The root filesystem is read-only; libtorch gets a small scratch directory.
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
