# An example overlay for one site: copy it to overlays/<your-site>/ and edit.
#   kubectl apply -k deploy/k8s/overlays/hospital
# It uses only resources, namespace, images, replicas and one JSON 6902 patch: the features
# tests/test_k8s_manifests.py's renderer implements (it refuses any other).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: policystop-hospital
resources:
  - namespace.yaml
  - ../../base
# Pin the images you built and pushed (docs/kubernetes.md, "Images"); registry.example is a
# placeholder.
images:
  - name: policystop/server
    newName: registry.example/policystop/server
    newTag: "0.1.0"
  - name: policystop/balancer
    newName: registry.example/policystop/balancer
    newTag: "0.1.0"
# The balancer has no autoscaler: three pods, spread over nodes (the server's count is the HPA's).
replicas:
  - name: policystop-balancer
    count: 3
patches:
  - path: hpa-bounds.yaml
    target:
      group: autoscaling
      version: v2
      kind: HorizontalPodAutoscaler
      name: policystop-server
