# docker compose -f docker/compose.yml up --build
# nginx (docker/nginx.conf) on :8080 in front of two replicas that share one Redis; a session's frames may
# land on either replica (its lock and fenced commit in Redis keep them in turn), and a replica that dies
# leaves its sessions to the other. tests/service/test_gateway.py runs the same topology without Docker.
x-dfvo: &dfvo
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  # the topology's memory budget: 2 GiB a replica, 512 MiB Redis, 64 MiB nginx (4.6 GiB in all); with 64
  # sessions streaming KITTI at once (dfvo bench gateway SEQ --sessions 64) the whole of it peaked at 2.5 GB
  mem_limit: 2g
  environment: &dfvo-env
    DFVO_REDIS_URL: redis://redis:6379/0
    DFVO_WORKERS: auto  # networks in a worker pool on more than two cores (README: Where the networks run)
    DFVO_WORKER_QUEUE: "16"
    DFVO_MAX_SESSIONS: "64"
  depends_on:
    redis:
      condition: service_healthy

services:
  redis:
    image: redis:7-alpine
    # the append-only file keeps sessions over a restart (a lock left by a frame in flight is released by
    # its replica once Redis answers again)
    command: ["redis-server", "--save", "", "--appendonly", "yes", "--appendfsync", "everysec"]
    restart: unless-stopped
    mem_limit: 512m
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
  dfvo-1:
    <<: *dfvo
    environment:
      <<: *dfvo-env
      DFVO_REPLICA_ID: dfvo-1
  dfvo-2:
    <<: *dfvo
    environment:
      <<: *dfvo-env
      DFVO_REPLICA_ID: dfvo-2
  gateway:
    image: nginx:1.27-alpine
    restart: unless-stopped
    mem_limit: 64m
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8080:8080"
    depends_on:
      - dfvo-1
      - dfvo-2

volumes:
  redis-data:
