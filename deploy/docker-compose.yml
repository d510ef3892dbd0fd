# The benchmark as a compose application (docs/deploy.md):
#
#   prepare   client image: collect -> train the policy -> rollouts -> train/export the detectors
#             -> calibrate; bundles land in the `runs` volume under /work/runs/models/<task>-<kind>/
#   server    server image: serves /work/runs/models once `prepare` exited 0; healthy when the gRPC
#             health service answers SERVING (policystop-health-probe, no Python in the image)
#   client    client image: once the server is healthy, ScoreEpisodes tables + guarded StopCheck
#             rollouts against server:50051; the report goes to the repository's report/
#             (POLICYSTOP_REPORT_DIR)
#   balancer  (profile "fleet") HAProxy in front of every replica of `server` (run N of them with
#             `up --scale server=N`; deploy/balancer/haproxy.cfg):
#             gRPC health checks per replica, each StopCheck stream on one replica for its life,
#             new streams and ScoreEpisodes calls spread over the healthy ones
#   client-2  (profile "fleet") a second simulated robot, through the balancer, on a private copy
#             of the work folder; report in report/client-2
#
# Images: deploy/build-images.sh (policystop/server:latest, policystop/client:latest,
#         policystop/balancer:latest).
# Run:    docker-compose -f deploy/docker-compose.yml up        (the server stays up: Ctrl-C)
#         deploy/test-compose.sh                                (runs it to completion, checks it)
# Works with docker-compose 1.29 (Debian bookworm) and Compose v2 (`docker compose`).

x-client: &client
  image: ${POLICYSTOP_CLIENT_IMAGE:-policystop/client:latest}
  init: true
  environment:
    OMP_NUM_THREADS: ${POLICYSTOP_THREADS:-2}
  volumes:
    - ${POLICYSTOP_RUNS:-runs}:/work/runs

services:
  prepare:
    <<: *client
    command:
      - policystop
      - benchmark
      - --stages=prepare
      - --preset=${POLICYSTOP_PRESET:-small}
      - --tasks=${POLICYSTOP_TASKS:-feeding}
      - --seed=${POLICYSTOP_SEED:-0}
      - --workdir=/work/runs

  server:
    image: ${POLICYSTOP_SERVER_IMAGE:-policystop/server:latest}
    init: true
    command: ["--models-dir", "/work/runs/models", "--listen", "0.0.0.0:50051",
              "--metrics-listen", "0.0.0.0:9464"]
    # Each replica names itself in the `policystop-replica` response header by its host name (the
    # container's id), so a robot behind the balancer knows which replica holds its stream.
    volumes:
      - ${POLICYSTOP_RUNS:-runs}:/work/runs:ro
    depends_on:
      prepare:
        condition: service_completed_successfully
    healthcheck:
      # grpc.health.v1.Health/Check for "" (SERVING once at least one bundle is loaded and
      # warmed up); `--service policystop.detector.<name>` checks one detector.
      test: ["CMD", "policystop-health-probe", "127.0.0.1:50051", "--timeout-ms", "2000"]
      interval: 2s
      timeout: 3s
      retries: 3
      start_period: 300s
    # Uncomment to reach the server from the host (grpcurl, grpc_health_probe, Prometheus):
    # ports: ["127.0.0.1:50051:50051", "127.0.0.1:9464:9464"]

  balancer:
    image: ${POLICYSTOP_BALANCER_IMAGE:-policystop/balancer:latest}
    profiles: ["fleet"]
    init: true
    depends_on:
      server:
        condition: service_healthy
    healthcheck:
      # Health through the balancer: SERVING when it reaches a healthy replica.
      test: ["CMD", "/opt/policystop/bin/policystop-health-probe", "127.0.0.1:50051", "--timeout-ms", "2000"]
      interval: 2s
      timeout: 3s
      retries: 3
      start_period: 30s
    # The host reaches the fleet on a loopback port Docker picks (`docker-compose port balancer
    # 50051` prints it); deploy/test-compose.sh --fleet runs its failover drill through it.
    ports: ["127.0.0.1::50051"]

  client:
    <<: *client
    depends_on:
      server:
        condition: service_healthy
    command:
      - policystop
      - benchmark
      - --stages=evaluate
      - --preset=${POLICYSTOP_PRESET:-small}
      - --tasks=${POLICYSTOP_TASKS:-feeding}
      - --seed=${POLICYSTOP_SEED:-0}
      - --server=server:50051
      - --workdir=/work/runs
      - --report=/report
    volumes:
      - ${POLICYSTOP_RUNS:-runs}:/work/runs
      - ${POLICYSTOP_REPORT_DIR:-../report}:/report

  client-2:
    <<: *client
    profiles: ["fleet"]
    depends_on:
      balancer:
        condition: service_healthy
    # `evaluate` writes its guarded rollouts into the work folder, so two clients must not share
    # one: this robot evaluates on a private copy of what `prepare` made (without any guarded
    # rollouts of the first client), against the same server.
    entrypoint: ["bash", "-c", "set -e; cp -a /work/runs /tmp/runs; rm -rf /tmp/runs/*/guarded /tmp/runs/*/stages/guard-*.json; exec \"$$@\"", "--"]
    command:
      - policystop
      - benchmark
      - --stages=evaluate
      - --preset=${POLICYSTOP_PRESET:-small}
      - --tasks=${POLICYSTOP_TASKS:-feeding}
      - --seed=${POLICYSTOP_SEED:-0}
      - --server=balancer:50051
      - --workdir=/tmp/runs
      - --report=/report/client-2
    volumes:
      - ${POLICYSTOP_RUNS:-runs}:/work/runs:ro
      - ${POLICYSTOP_REPORT_DIR:-../report}:/report

volumes:
  runs:
