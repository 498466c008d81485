# syntax=docker/dockerfile:1
# The Mouthpiece server with the browser client built in.
#   docker build -f deploy/Dockerfile -t mouthpiece .        (from the repository root)
# Stage 1 builds client/dist with Node (Vite); stage 2 is python:3.11-slim with the pinned packages.

FROM node:20-bookworm-slim AS client
WORKDIR /src/client
COPY client/package.json client/package-lock.json ./
RUN npm ci --no-audit --no-fund
COPY proto/ /src/proto/
COPY client/ ./
RUN npm run build

FROM python:3.11-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends libsndfile1 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY server/requirements.lock server/requirements.lock
RUN pip install --no-cache-dir -r server/requirements.lock
COPY server/ server/
RUN pip install --no-cache-dir --no-deps -e server
COPY proto/ proto/
COPY models/ models/
COPY --from=client /src/client/dist client/dist
RUN useradd --system --uid 10001 --home-dir /data mouthpiece && mkdir -p /data && chown mouthpiece /data
USER mouthpiece
ENV MOUTHPIECE_HOST=0.0.0.0 \
    MOUTHPIECE_PORT=8000 \
    MOUTHPIECE_DATA_DIR=/data \
    MOUTHPIECE_DEFAULT_MODEL_DIR=/app/models/default \
    MOUTHPIECE_CLIENT_DIST_DIR=/app/client/dist \
    PYTHONUNBUFFERED=1
VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
CMD ["mouthpiece", "serve"]
