# Two strm replicas behind Envoy, sessions and the model catalog in Redis, bundles on a shared volume.
#   export STRM_API_KEYS='[{"name":"ops","sha256":"<hex>","scopes":["admin","localize"]}]'   # python -m service.auth new
#   docker compose -f deploy/docker-compose.yml up --build
#   strm models upload BUNDLE --server 127.0.0.1:50051 ...;  strm stream drive.mp4 --server 127.0.0.1:50051
# Kill a replica (docker compose kill strm-1): streams on it resume on strm-2 through Envoy.
name: strm

x-strm: &strm
  image: strm:latest
  build: {context: .., dockerfile: deploy/Dockerfile, target: serve}
  environment:
    STRM_HOST: 0.0.0.0
    STRM_REST_PORT: "8080"
    STRM_GRPC_PORT: "50051"
    STRM_REGISTRY_ROOT: /var/lib/strm/registry
    STRM_REGISTRY_CATALOG: redis
    STRM_SESSION_BACKEND: redis
    STRM_REDIS_URL: redis://redis:6379/0
    STRM_REDIS_PREFIX: "strm:"
    STRM_SESSION_LEASE_TTL_S: "5"
    STRM_SHUTDOWN_GRACE_S: "10"
    STRM_INFERENCE_WORKERS: "1"
    STRM_API_KEYS: ${STRM_API_KEYS:?set STRM_API_KEYS, see python -m service.auth new}
  volumes:
    - registry:/var/lib/strm/registry
  expose: ["8080", "50051"]
  depends_on:
    redis: {condition: service_healthy}
  restart: unless-stopped
  stop_grace_period: 15s

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redis-data:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 2s
      retries: 10

  strm-1: *strm
  strm-2: *strm

  envoy:
    image: envoyproxy/envoy:v1.31-latest
    command: ["envoy", "-c", "/etc/envoy/envoy.yaml"]
    volumes:
      - ./envoy.yaml:/etc/envoy/envoy.yaml:ro
    ports:
      - "50051:50051"
      - "8080:8080"
    depends_on: [strm-1, strm-2]

volumes:
  registry: {}
  redis-data: {}
