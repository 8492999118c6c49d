# Service settings, all FACETRACK_* environment variables (docs/protocol.md lists them).
apiVersion: v1
kind: ConfigMap
metadata:
  name: facetrack-config
data:
  FACETRACK_DATA_DIR: /data
  FACETRACK_MODEL_DIR: /models
  # One uvicorn process per pod: the HPA scales pods, not workers.
  FACETRACK_WORKERS: "1"
  # The worker tracks its own sessions (no process hop per frame; BENCHMARKS.md).
  FACETRACK_COMPUTE: inline
  FACETRACK_COMPUTE_THREADS: "1"
  # Also uvicorn's WebSocket message limit (facetrack serve passes it as ws_max_size).
  FACETRACK_MAX_MESSAGE_BYTES: "4194304"
  FACETRACK_MAX_SESSIONS: "16"
  FACETRACK_IDLE_TIMEOUT_S: "30"
  OMP_NUM_THREADS: "1"
  OPENBLAS_NUM_THREADS: "1"
  # Rooms across pods: the relay of redis.yaml.
  FACETRACK_ROOMS_REDIS_URL: redis://facetrack-redis:6379/0
