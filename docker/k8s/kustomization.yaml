# kubectl apply -k docker/k8s   (image: set `images:` below to where you pushed facetrack)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: facetrack
      app.kubernetes.io/part-of: facetrack
resources:
  - configmap.yaml
  - data-pvc.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - redis.yaml
images:
  - name: facetrack
    newTag: latest
