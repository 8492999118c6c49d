# The tracking service. Each pod builds its model from the read-only data volume in an init
# container (into an emptyDir, so replicas never race on a shared model folder), then serves.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: facetrack
spec:
  replicas: 2  # the HPA takes over from here
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: facetrack
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: facetrack
        app.kubernetes.io/component: server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # SIGTERM lets live sessions get their FBA end chunk (close 1001/1012); clients resume
      # on another pod. preStop first gives the endpoints controller time to stop routing here.
      terminationGracePeriodSeconds: 30
      initContainers:
        - name: model
          image: facetrack
          imagePullPolicy: IfNotPresent
          command: ["facetrack", "model", "build"]
          envFrom:
            - configMapRef:
                name: facetrack-config
          # Training peaks above 6 GiB resident (a 6 GiB limit was OOM-killed) and takes
          # ~11 min of 1.5 busy cores; serve a model built once (a PVC instead of the emptyDir
          # below) where starts must be fast.
          resources:
            requests:
              cpu: "1"
              memory: 8Gi
            limits:
              cpu: "2"
              memory: 10Gi
          securityContext: &container-security
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
              readOnly: true
            - name: models
              mountPath: /models
            - name: tmp
              mountPath: /tmp
      containers:
        - name: facetrack
          image: facetrack
          imagePullPolicy: IfNotPresent
          args: ["facetrack", "serve", "--host", "0.0.0.0", "--port", "8000"]
          envFrom:
            - configMapRef:
                name: facetrack-config
          env:
            - name: FACETRACK_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: facetrack-api-keys
                  key: keys
                  optional: true
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            # 503 while the model loads or every session slot is taken.
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext: *container-security
          volumeMounts:
            - name: data
              mountPath: /data
              readOnly: true
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: facetrack-data
            readOnly: true
        - name: models
          emptyDir:
            sizeLimit: 512Mi
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
