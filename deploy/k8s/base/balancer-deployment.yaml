# HAProxy, the L7 gRPC balancer (balancer-configmap.yaml says why). Stateless: any robot may reach
# any balancer pod (the Service policystop in front of them is plain ClusterIP, or a LoadBalancer
# for robots outside the cluster), since each pod spreads streams over all replicas itself.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: policystop-balancer
  labels:
    app.kubernetes.io/name: policystop-balancer
    app.kubernetes.io/component: balancer
    app.kubernetes.io/part-of: policystop
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: policystop-balancer
      app.kubernetes.io/part-of: policystop
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: policystop-balancer
        app.kubernetes.io/component: balancer
        app.kubernetes.io/part-of: policystop
    spec:
      automountServiceAccountToken: false
      # A balancer pod that stops ends the robots' connections through it: their streams fail
      # closed and reconnect through another balancer pod (to the same replicas).
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
        runAsGroup: 65534
        fsGroup: 65534
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: policystop-balancer
              app.kubernetes.io/part-of: policystop
      containers:
        - name: haproxy
          image: policystop/balancer:latest
          imagePullPolicy: IfNotPresent
          command: ["/usr/sbin/haproxy", "-W", "-db", "-f", "/etc/haproxy/policystop/haproxy.cfg"]
          env:
            # haproxy.cfg builds the headless Service's name from these.
            - name: POD_NAMESPACE
              valueFrom:
                fieldRef:
                  fieldPath: metadata.namespace
            - name: CLUSTER_DOMAIN
              value: cluster.local
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: monitor
              containerPort: 8405
              protocol: TCP
          readinessProbe:
            httpGet:
              path: /healthz
              port: monitor
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: monitor
            periodSeconds: 10
            failureThreshold: 3
          # Not measured: BENCHMARKS.md has no balancer numbers yet (issue 23 measures the hop).
          # One HAProxy thread (nbthread 1) relays small gRPC messages; its memory grows with open
          # streams (two buffers each). Revisit with the balancer's measurements.
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            runAsUser: 65534
            runAsGroup: 65534
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/haproxy/policystop
              readOnly: true
            - name: tls
              mountPath: /etc/haproxy/tls
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: policystop-balancer-config
            # check-replica.sh must be executable.
            defaultMode: 0555
            items:
              - key: haproxy.cfg
                path: haproxy.cfg
              - key: check-replica.sh
                path: check-replica.sh
        - name: tls
          secret:
            secretName: policystop-balancer-tls
            defaultMode: 0440
            items:
              - key: tls.crt
                path: balancer.pem
              # HAProxy loads the key of `crt FILE` from FILE.key (ssl-load-extra-files).
              - key: tls.key
                path: balancer.pem.key
        - name: tmp
          emptyDir:
            sizeLimit: 16Mi
