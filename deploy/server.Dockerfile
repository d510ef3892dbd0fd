# The server image: policystop-server (built on the host with the workspace's release profile),
# the libtorch libraries it links and nothing else, in /opt/policystop/{bin,lib}; the binary's
# RUNPATH $ORIGIN/../lib finds them (libtorch_cpu.so's own RPATH includes $ORIGIN, so its
# libgomp/libcudart/libcupti are found beside it). No Python: the health check is
# policystop-health-probe (deploy/health-probe, standard library only).
#
# Build context: deploy/.stage/server, made by deploy/build-images.sh (bin/: the server and the
# probe, stripped; lib/: what `ldd` resolves into the torch wheel).
#   BASE_IMAGE=debian:bookworm-slim          with a registry (the default)
#   BASE_IMAGE=policystop/base:bookworm      on a machine without one (deploy/base/make-base-image.sh)
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}

COPY lib/ /opt/policystop/lib/
COPY bin/ /opt/policystop/bin/
# Fails the build if a library is missing or the binary does not start.
RUN /opt/policystop/bin/policystop-server --help >/dev/null

ENV PATH=/opt/policystop/bin:$PATH \
    POLICYSTOP_MODELS_DIR=/models \
    POLICYSTOP_LISTEN=0.0.0.0:50051 \
    POLICYSTOP_METRICS_LISTEN=0.0.0.0:9464 \
    POLICYSTOP_LOG_FORMAT=text
EXPOSE 50051 9464
USER 65534:65534
HEALTHCHECK --interval=2s --timeout=3s --start-period=120s --retries=3 \
    CMD ["policystop-health-probe", "127.0.0.1:50051", "--timeout-ms", "2000"]
ENTRYPOINT ["policystop-server"]
