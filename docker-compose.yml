# Mouthpiece: Redis, two server replicas and an nginx reverse proxy (WebSocket upgrade, round robin).
#   MOUTHPIECE_API_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))') docker compose up --build
# then open http://localhost:8080/ (and /classroom/<room>). The same topology without Docker: docs/deployment.md.
name: mouthpiece

x-server: &server
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: mouthpiece:latest
  restart: unless-stopped
  environment:
    MOUTHPIECE_API_TOKEN: ${MOUTHPIECE_API_TOKEN:?set MOUTHPIECE_API_TOKEN to a random secret of at least 16 characters}
    MOUTHPIECE_REDIS_URL: redis://redis:6379/0
    MOUTHPIECE_DATA_DIR: /data
    MOUTHPIECE_LOG_LEVEL: info
  volumes:
    - models:/data
  depends_on:
    redis:
      condition: service_healthy
  expose:
    - "8000"
  stop_grace_period: 10s

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 2s
      retries: 10

  server-1:
    <<: *server

  server-2:
    <<: *server

  proxy:
    image: nginx:1.27-alpine
    restart: unless-stopped
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8080:8080"
    depends_on:
      server-1:
        condition: service_healthy
      server-2:
        condition: service_healthy

volumes:
  models:
