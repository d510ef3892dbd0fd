# PLACEHOLDERS, and a template: this file is NOT in kustomization.yaml's resources, so
# `kubectl apply -k` never creates or overwrites the Secrets (re-applying an overlay would
# otherwise put these placeholders back over the real values). Create the two Secrets once per
# namespace, from files, never in git (docs/kubernetes.md, "Fill the Secrets"):
#   head -c 32 /dev/urandom | base64 | tr -d '\n' > token
#   kubectl -n NAMESPACE create secret generic policystop-auth --from-file=token=token
#   kubectl -n NAMESPACE create secret tls policystop-balancer-tls --cert=server.pem --key=server.key
# Until they exist the pods wait in ContainerCreating (the mounts are not optional).
#
# The placeholders fail closed if someone applies this file as it is: the token placeholder
# contains spaces, which the server refuses (server/src/auth.rs: visible ASCII, at least 16
# characters), so a replica never starts with a guessable token; the TLS placeholders are not
# PEM, so HAProxy refuses to start.
#
# Two Secrets, each mounted only where it is read:
# - policystop-auth: the bearer token, mounted into the server pods at /etc/policystop/auth/token
#   (server.toml `auth.token_file`).
# - policystop-balancer-tls: the certificate and key robots see, mounted into the HAProxy pods,
#   where TLS terminates. The server pods are reached over plaintext h2c inside the cluster (only
#   from the balancer, server-networkpolicy.yaml): the kubelet's native gRPC probe and
#   policystop-health-probe speak plaintext only, so TLS on the server's one port (tls.cert /
#   tls.key) would fail every probe. The token is still checked by every replica.
apiVersion: v1
kind: Secret
metadata:
  name: policystop-auth
  labels:
    app.kubernetes.io/name: policystop-server
    app.kubernetes.io/part-of: policystop
type: Opaque
stringData:
  token: "REPLACE ME with a random token of at least 16 visible ASCII characters"
---
apiVersion: v1
kind: Secret
metadata:
  name: policystop-balancer-tls
  labels:
    app.kubernetes.io/name: policystop-balancer
    app.kubernetes.io/part-of: policystop
type: kubernetes.io/tls
stringData:
  tls.crt: "REPLACE ME with the PEM certificate chain the robots verify"
  tls.key: "REPLACE ME with the PEM private key of that certificate"
