# HAProxy 2.6 (Debian bookworm's package, image policystop/balancer from deploy/balancer.Dockerfile)
# as the L7 gRPC balancer in front of the server replicas.
#
# Why an L7 proxy and not a plain ClusterIP Service in front of the replicas: kube-proxy balances
# TCP connections, and a robot's gRPC channel is one HTTP/2 connection that carries all of its
# streams, episode after episode. Through a ClusterIP every robot would stay pinned to the replica
# its connection first reached, for as long as the connection lives: new replicas would get no
# robot until connections broke, and a scale-up would never rebalance. HAProxy in `mode http`
# terminates the robots' HTTP/2 and routes every stream (every gRPC call) on its own: one StopCheck
# stream (one episode) stays on one replica for its life, while new streams and ScoreEpisodes
# calls go round-robin over the replicas that are healthy now. Client-side balancing over the
# headless Service would do the same, but would need every robot's client to resolve, watch and
# health-check the replicas itself; the Python client keeps one channel to one target.
apiVersion: v1
kind: ConfigMap
metadata:
  name: policystop-balancer-config
  labels:
    app.kubernetes.io/name: policystop-balancer
    app.kubernetes.io/part-of: policystop
data:
  haproxy.cfg: |
    global
        log stdout format raw local0 info
        # The per-replica health check is an external program (check-replica.sh below, which runs
        # policystop-health-probe): HAProxy forks only when told so.
        insecure-fork-wanted
        external-check
        nbthread 1
        maxconn 10000
        # No user/group/chroot: the pod already runs as 65534 on a read-only root filesystem.

    defaults
        mode http
        log global
        option httplog
        option dontlognull
        # A StopCheck step is a small message that must go out at once: no coalescing of writes.
        option http-no-delay
        timeout connect 2s
        # Long-lived StopCheck streams: a robot's connection lives across its episodes, and a
        # stream can be quiet between steps; these only bound inactivity.
        timeout client 1h
        timeout server 1h
        timeout tunnel 1h
        timeout http-request 10s
        timeout check 2s
        # A connection that fails before anything was sent is tried again, on another replica the
        # last time; a stream that has started is never replayed by HAProxy (the robot's client
        # reconnects and replays its own steps).
        retries 2
        option redispatch 1

    # kube-dns: /etc/resolv.conf in the pod names its ClusterIP. The headless Service's name
    # resolves to the ready replicas only, so a replica enters the backend once it is ready and
    # leaves it when it is terminating (its preStop pause gives this time to happen).
    resolvers kubedns
        parse-resolv-conf
        resolve_retries 3
        timeout resolve 1s
        timeout retry 1s
        hold valid 5s
        hold obsolete 5s
        hold nx 5s
        accepted_payload_size 8192

    frontend robots
        # TLS terminates here with the Secret policystop-balancer-tls (tls.crt, and tls.key
        # beside it as balancer.pem.key); gRPC clients negotiate h2 by ALPN. For plaintext h2c
        # on a trusted network use instead: bind :50051 proto h2
        bind :50051 ssl crt /etc/haproxy/tls/balancer.pem alpn h2
        default_backend policystop_replicas

    frontend monitor
        # The balancer pods' own probes.
        bind :8405
        monitor-uri /healthz

    backend policystop_replicas
        balance roundrobin
        # One server slot per replica, filled from DNS; `proto h2`: HTTP/2 over cleartext to the
        # replicas. Health per replica: grpc.health.v1 through check-replica.sh every 2 s, out
        # after 2 failures (NOT_SERVING: loading, or draining), back after 2 successes.
        option external-check
        external-check path "/usr/bin:/bin"
        external-check command /etc/haproxy/policystop/check-replica.sh
        default-server proto h2 check inter 2s fall 2 rise 2 resolvers kubedns resolve-prefer ipv4 init-addr none
        # 16 slots: the HorizontalPodAutoscaler's maxReplicas must not exceed them.
        server-template replica 1-16 "policystop-server-headless.${POD_NAMESPACE}.svc.${CLUSTER_DOMAIN}:50051"
  check-replica.sh: |
    #!/bin/sh
    # HAProxy external-check: called as <proxy_addr> <proxy_port> <server_addr> <server_port>.
    # Exit 0 when that replica answers grpc.health.v1.Health/Check for "" with SERVING
    # (deploy/health-probe: exit 1 on NOT_SERVING, errors, no answer in time, no connection).
    case "$3" in
      *:*) target="[$3]:$4" ;;
      *) target="$3:$4" ;;
    esac
    exec /opt/policystop/bin/policystop-health-probe "$target" --timeout-ms 1500 >/dev/null
