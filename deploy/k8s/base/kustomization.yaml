# policystop on Kubernetes: the base (docs/kubernetes.md).
#
#   robots --gRPC/TLS--> Service policystop (ClusterIP) --> HAProxy pods (policystop-balancer)
#          --h2, one backend stream per gRPC call--> policystop-server pods, found through the
#          headless Service policystop-server-headless (kube-dns), health-checked one by one
#
# Render with `kubectl kustomize deploy/k8s/overlays/<name>` or apply with
# `kubectl apply -k deploy/k8s/overlays/<name>`; the base has no namespace of its own.
# tests/test_k8s_manifests.py validates every file here against the Kubernetes schemas offline.
# secrets.example.yaml is deliberately not a resource: the Secrets are created once by hand, so
# that applying the base or an overlay again never overwrites them with its placeholders.
# Only `resources` is used here (no generators, no name prefixes, no common labels): the test's
# renderer implements exactly what the base and the overlay use.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - server-configmap.yaml
  - models-pvc.yaml
  - server-deployment.yaml
  - server-service.yaml
  - server-pdb.yaml
  - server-hpa.yaml
  - server-networkpolicy.yaml
  - balancer-configmap.yaml
  - balancer-deployment.yaml
  - balancer-service.yaml
  - balancer-pdb.yaml
