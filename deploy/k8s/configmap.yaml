# Service settings (service/settings.py, STRM_* env names). Secrets live in secret.yaml.
apiVersion: v1
kind: ConfigMap
metadata:
  name: strm-config
  labels: {app.kubernetes.io/name: strm}
data:
  STRM_HOST: "0.0.0.0"
  STRM_REST_PORT: "8080"
  STRM_GRPC_PORT: "50051"
  STRM_REGISTRY_ROOT: /var/lib/strm/registry
  STRM_REGISTRY_CATALOG: redis
  STRM_SESSION_BACKEND: redis
  STRM_REDIS_URL: redis://redis:6379/0
  STRM_REDIS_PREFIX: "strm:"
  STRM_SESSION_LEASE_TTL_S: "5"
  STRM_SESSION_IDLE_TTL_S: "600"
  STRM_SHUTDOWN_GRACE_S: "20"
  STRM_INFERENCE_WORKERS: "2"
  STRM_INFERENCE_THREADS: "1"
  STRM_MODEL_CACHE_BYTES: "2147483648"
  STRM_WARM_MODELS: "[]"
