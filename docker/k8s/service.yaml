# ClusterIP service; put an Ingress (or the nginx of docker/nginx/nginx.conf) in front.
# WebSockets pass through a Service unchanged; each connection stays on the pod it reached,
# and a client whose pod goes away reconnects and resumes on another one.
apiVersion: v1
kind: Service
metadata:
  name: facetrack
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: facetrack
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
