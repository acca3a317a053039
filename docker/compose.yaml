# patchflow on a small Ray cluster: head, worker(s), REST API, one shared volume for scenes
# and job stores (mounted at /data everywhere, so every node sees the same paths).
#
#   export RAY_AUTH_TOKEN=$(openssl rand -hex 16) PATCHFLOW_API_TOKEN=$(openssl rand -hex 16)
#   docker compose -f docker/compose.yaml up -d --build --scale ray-worker=2
#   # GPU workers instead: docker compose -f docker/compose.yaml --profile gpu up -d --build
# See docker/README.md.

x-patchflow: &patchflow
  image: patchflow:cpu
  build:
    context: ..
    dockerfile: docker/Dockerfile.cpu
  volumes:
    - patchflow-data:/data
  shm_size: "2gb"            # Ray's object store lives in /dev/shm
  environment: &env
    RAY_AUTH_MODE: token     # every Ray process and client shares this token
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN}
    RAY_USAGE_STATS_ENABLED: "0"
  restart: unless-stopped

services:
  ray-head:
    <<: *patchflow
    hostname: ray-head
    # --num-cpus=0: the head schedules and runs job drivers but no image tasks
    command: >
      ray start --head --port=6379 --dashboard-host=0.0.0.0 --dashboard-port=8265
      --num-cpus=${HEAD_CPUS:-0} --block
    ports:
      - "8265:8265"          # Ray dashboard + Jobs API: patchflow submit --address http://localhost:8265

  ray-worker:
    <<: *patchflow
    command: ray start --address=ray-head:6379 --num-cpus=${WORKER_CPUS:-4} --block
    depends_on: [ray-head]

  ray-gpu-worker:
    <<: *patchflow
    image: patchflow:cuda
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    profiles: [gpu]
    command: ray start --address=ray-head:6379 --num-cpus=${WORKER_CPUS:-4} --num-gpus=1 --block
    depends_on: [ray-head]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  api:
    <<: *patchflow
    environment:
      <<: *env
      PATCHFLOW_API_TOKEN: ${PATCHFLOW_API_TOKEN:?set PATCHFLOW_API_TOKEN}
    command: >
      patchflow serve --host 0.0.0.0 --port 8000 --scene-root /data/scenes
      --store-root /data/jobs --ray-address ray-head:6379
    ports:
      - "8000:8000"
    depends_on: [ray-head]

volumes:
  patchflow-data:
