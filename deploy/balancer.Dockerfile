# The balancer image: HAProxy from Debian bookworm's packages (2.6), its configuration
# (deploy/balancer/haproxy.cfg) and policystop-health-probe for the per-replica gRPC health checks.
#
# Build context: deploy/.stage/balancer, made by deploy/build-images.sh (bin/: the probe and the
# external-check wrapper; haproxy.cfg).
#   BASE_IMAGE=debian:bookworm-slim          with a registry (the default)
#   BASE_IMAGE=policystop/base:bookworm      on a machine without one (deploy/base/make-base-image.sh)
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}

ENV DEBIAN_FRONTEND=noninteractive
RUN apt-get update \
 && apt-get install -y --no-install-recommends haproxy \
 && rm -rf /var/lib/apt/lists/* \
 && haproxy -v | head -n1

COPY bin/ /opt/policystop/bin/
# The compose fleet's addresses (docker-compose.yml); override them for another layout.
ENV POLICYSTOP_BALANCER_LISTEN=:50051 \
    POLICYSTOP_REPLICAS=server:50051 \
    POLICYSTOP_DNS=127.0.0.11:53
COPY haproxy.cfg /etc/haproxy/haproxy.cfg
# Fails the build on a configuration HAProxy does not accept.
RUN haproxy -c -f /etc/haproxy/haproxy.cfg

EXPOSE 50051
USER haproxy
HEALTHCHECK --interval=2s --timeout=3s --start-period=30s --retries=3 \
    CMD ["/opt/policystop/bin/policystop-health-probe", "127.0.0.1:50051", "--timeout-ms", "2000"]
ENTRYPOINT ["haproxy", "-W", "-db", "-f", "/etc/haproxy/haproxy.cfg"]
