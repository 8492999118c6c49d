# The research data (the CANDIDE-3 model file and the training faces), mounted read-only.
# Fill it once, e.g. from a pod that mounts it read-write; it never goes into the image.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: facetrack-data
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      storage: 1Gi
