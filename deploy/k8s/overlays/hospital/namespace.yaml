apiVersion: v1
kind: Namespace
metadata:
  name: policystop-hospital
  labels:
    app.kubernetes.io/part-of: policystop
    # The pods run as non-root with every capability dropped, read-only, RuntimeDefault seccomp.
    pod-security.kubernetes.io/enforce: restricted
