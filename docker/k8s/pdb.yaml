# Voluntary disruptions (node drains) keep at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: facetrack
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: facetrack
      app.kubernetes.io/component: server
