# server.toml for every replica (docs/server.md, "Configuration"; keys from server/src/config.rs,
# which refuses unknown keys: a misspelt key stops the server at start, and
# tests/test_k8s_manifests.py fails first).
#
# Precedence in the server: defaults < this file < POLICYSTOP_* environment < flags. The server
# image sets POLICYSTOP_MODELS_DIR, POLICYSTOP_LISTEN, POLICYSTOP_METRICS_LISTEN and
# POLICYSTOP_LOG_FORMAT (deploy/server.Dockerfile), which would shadow those keys here, so the
# Deployment passes them as flags and this file holds only what nothing else sets (the test
# checks that no key here is shadowed).
#
# A change here reaches running pods only when they restart:
#   kubectl -n NAMESPACE rollout restart deployment/policystop-server
apiVersion: v1
kind: ConfigMap
metadata:
  name: policystop-server-config
  labels:
    app.kubernetes.io/name: policystop-server
    app.kubernetes.io/part-of: policystop
data:
  server.toml: |
    # At SIGTERM the server reports NOT_SERVING, ends every open stream after its in-flight step
    # (UNAVAILABLE) and waits at most this long for connections to close. The Deployment's
    # terminationGracePeriodSeconds covers its preStop pause plus this.
    shutdown_grace_ms = 5000
    max_message_bytes = 16777216

    [sessions]
    # Per replica. A full table answers RESOURCE_EXHAUSTED, which the robot's client turns into a
    # fail-closed STOP; the balancer spreads new streams, so size replicas, not this, to the fleet.
    max_sessions = 1024
    idle_timeout_ms = 10000
    score_every = 1

    [inference]
    # 2 workers x 1 intra-op thread on the 2 CPUs each pod requests: BENCHMARKS.md, "Thread-pool /
    # intra-op sizing" (both cores busy, no oversubscription).
    workers = 2
    intra_op_threads = 1
    max_batch = 16
    batch_wait_us = 0
    jit_profiling = false

    [auth]
    # The bearer token from the Secret policystop-auth (key `token`), mounted by the Deployment.
    # Every RPC but health needs `authorization: Bearer <token>`; health stays open so that the
    # kubelet's and the balancer's probes need no secret (SECURITY.md).
    token_file = "/etc/policystop/auth/token"

    [limits]
    # Streams per HTTP/2 connection. The balancer multiplexes several robots' streams over its
    # connections to a replica and opens another connection when one is full.
    max_concurrent_streams = 256
    http2_keepalive_interval_ms = 30000
    http2_keepalive_timeout_ms = 10000
