# docker compose -f docker/compose.yml up --build
services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--save", "", "--appendonly", "yes"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
  dfvo:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      DFVO_REDIS_URL: redis://redis:6379/0
      DFVO_WORKERS: auto  # networks in a worker pool on more than two cores (README: Where the networks run)
    ports:
      - "8000:8000"
    depends_on:
      redis:
        condition: service_healthy
