# The Python client image: Debian bookworm's python3 (3.11), a venv with the pinned packages of
# client-py/constraints.txt (torch==2.13.0 from PyPI, its CUDA libraries included: PyPI has no
# CPU-only torch) and the policystop package with its gRPC stubs generated at install.
#
# Build context: deploy/.stage/client, made by deploy/build-images.sh (client-py/, proto/ and
# extra-ca/, the CA certificates of a TLS-intercepting egress proxy if the machine has one).
#   BASE_IMAGE=debian:bookworm-slim          with a registry (the default)
#   BASE_IMAGE=policystop/base:bookworm      on a machine without one (deploy/base/make-base-image.sh)
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}

ENV DEBIAN_FRONTEND=noninteractive LANG=C.UTF-8 PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_DEFAULT_TIMEOUT=180
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/*

# Extra CA certificates (none on an ordinary machine): pip reaches PyPI through them.
COPY extra-ca/ /usr/local/share/ca-certificates/
RUN update-ca-certificates >/dev/null
ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt

# The pinned packages first, in their own layer: it only changes when constraints.txt does.
ARG PIP_VERSION=26.3
COPY client-py/constraints.txt /opt/policystop/constraints.txt
RUN python3 -m venv /opt/policystop/venv \
 && /opt/policystop/venv/bin/pip install --quiet "pip==${PIP_VERSION}" \
 && /opt/policystop/venv/bin/pip install --quiet -r /opt/policystop/constraints.txt \
 && /opt/policystop/venv/bin/pip check
ENV PATH=/opt/policystop/venv/bin:$PATH

# The package; setup.py generates the stubs from ../proto (no build isolation: the pinned
# grpcio-tools above generates them).
COPY proto/ /opt/policystop/src/proto/
COPY client-py/ /opt/policystop/src/client-py/
RUN pip install --quiet --no-deps --no-build-isolation /opt/policystop/src/client-py \
 && rm -rf /opt/policystop/src/client-py/build \
 && python -c "import policystop.v1.policystop_pb2_grpc, policystop.cli; print('policystop stubs OK')" \
 && policystop --help >/dev/null

# The commit the package was built from, for the benchmark's summary (there is no checkout here).
ARG POLICYSTOP_GIT_COMMIT=""
ENV POLICYSTOP_GIT_COMMIT=${POLICYSTOP_GIT_COMMIT}

WORKDIR /work
CMD ["policystop", "--help"]
