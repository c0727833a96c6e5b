# A Ray cluster for `strm tune`: one head and N workers on one Docker host (or several, with Swarm).
#   docker build -f deploy/Dockerfile --target tune -t strm-tune:latest .
#   docker compose -f deploy/ray/docker-compose.yml up -d --scale ray-worker=2
#   cp -r DATASET.h5 drives/ into the `tune-data` volume (mounted at /data on every node), then on the head:
#   docker compose -f deploy/ray/docker-compose.yml exec ray-head \
#       strm tune /data/train64.h5 --val-drives /data/drives/drive_006 --address auto --out /data/tune
# Trials run on whichever node has a free CPU; TUNE_DIR on the shared volume holds the experiment, the
# trials' checkpoints and the outputs, so `--resume` works from any node. The dashboard is on :8265.
name: strm-tune

x-node: &node
  image: strm-tune:latest
  user: "10001:10001"
  entrypoint: []
  shm_size: 2gb  # Ray's object store lives in /dev/shm
  environment:
    OMP_NUM_THREADS: "1"  # one thread per trial CPU: `strm tune --threads-per-trial` sets torch's count
    PYTHONUNBUFFERED: "1"
  volumes:
    - tune-data:/data

services:
  ray-head:
    <<: *node
    command: ["ray", "start", "--head", "--port=6379", "--dashboard-host=0.0.0.0", "--ray-client-server-port=10001",
              "--num-cpus=2", "--block"]
    ports:
      - "8265:8265"    # dashboard
      - "10001:10001"  # Ray Client: strm tune ... --address ray://HOST:10001 from outside the cluster
    healthcheck:
      test: ["CMD", "ray", "status", "--address=127.0.0.1:6379"]
      interval: 10s
      timeout: 5s
      retries: 12

  ray-worker:
    <<: *node
    command: ["ray", "start", "--address=ray-head:6379", "--block"]
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      replicas: 2

volumes:
  tune-data:
