# The detector bundles (docs/bundle-format.md: one directory per bundle under /models), shared by
# every replica read-only. One volume for all replicas is what keeps a robot's reconnect safe: its
# client replays the episode on whichever replica the balancer picks and refuses to resume if the
# detector's module hash differs (client-py/src/policystop/client/reconnect.py).
#
# ReadOnlyMany needs a storage class that offers it (NFS, CephFS, many CSI drivers' volumes made
# from a snapshot); how to fill it: docs/kubernetes.md, "The models volume". Set storageClassName,
# or volumeName for a pre-provisioned PersistentVolume, in an overlay.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: policystop-models
  labels:
    app.kubernetes.io/name: policystop-server
    app.kubernetes.io/part-of: policystop
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      storage: 1Gi
