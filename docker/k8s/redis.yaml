# The room relay (FACETRACK_ROOMS_REDIS_URL): pods publish room events to Redis pub/sub, so a
# publisher and its watchers may be on different pods behind the Service. Nothing is stored
# (no snapshots, no AOF); one small pod, restarted by the StatefulSet if it dies (rooms then
# resume when their publishers and watchers reconnect).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: facetrack-redis
spec:
  serviceName: facetrack-redis
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: facetrack
      app.kubernetes.io/component: room-relay
  template:
    metadata:
      labels:
        app.kubernetes.io/name: facetrack
        app.kubernetes.io/component: room-relay
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7.0
          imagePullPolicy: IfNotPresent
          command: ["redis-server", "--save", "", "--appendonly", "no", "--protected-mode", "no",
                    "--bind", "0.0.0.0", "--port", "6379"]
          ports:
            - name: redis
              containerPort: 6379
              protocol: TCP
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: redis
            periodSeconds: 10
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              cpu: 500m
              memory: 128Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
---
apiVersion: v1
kind: Service
metadata:
  name: facetrack-redis
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: facetrack
    app.kubernetes.io/component: room-relay
  ports:
    - name: redis
      port: 6379
      targetPort: redis
      protocol: TCP
