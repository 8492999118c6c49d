# Scale on CPU: tracking is CPU bound, one session costs a roughly fixed share of a core.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: facetrack
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: facetrack
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # Sessions are long-lived: add pods quickly, remove them slowly (each removal makes its
    # clients reconnect and resume elsewhere).
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
