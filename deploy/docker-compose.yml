# Replicas of mlvq serve behind an nginx load balancer (HTTP on 8000, gRPC on 8001).
#   docker compose -f deploy/docker-compose.yml up --build --scale mlvq=3
# Each replica owns one device; for GPUs use Dockerfile.nvidia and one GPU per replica.
services:
  mlvq:
    build:
      context: ..
      dockerfile: deploy/Dockerfile.pocl
    environment:
      MLVQ_MAX_QUEUE: "256"
      MLVQ_BATCH_WAIT_MS: "0.5"
      MLVQ_TOKEN: ${MLVQ_TOKEN:-}
    deploy:
      replicas: 2
    expose: ["8000", "8001"]
  lb:
    image: nginx:1.27-alpine
    depends_on: [mlvq]
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:8001:8001"
