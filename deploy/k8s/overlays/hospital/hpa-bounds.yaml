# JSON 6902 patch of the base's HorizontalPodAutoscaler for this site: at least 3 replicas (one
# can be drained or lost while two serve), at most 6, and no automatic scale-down: every
# scale-down ends the streams the drained replica still holds (the robots on them halt with a
# fail-closed STOP until their controller resumes), so this site scales down by hand, in a
# maintenance window (`kubectl -n policystop-hospital patch hpa policystop-server ...`).
- op: replace
  path: /spec/minReplicas
  value: 3
- op: replace
  path: /spec/maxReplicas
  value: 6
- op: add
  path: /spec/behavior/scaleDown/selectPolicy
  value: Disabled
