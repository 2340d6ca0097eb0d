# oasis-serve with a mounted checkpoint, on one NVIDIA GPU.
#   OASIS_TOKEN=$(openssl rand -hex 16) OASIS_CKPT=/path/to/model.safetensors docker compose -f docker/compose.yaml up
# Robots connect to ws://<host>:8000/v1/stream (openpi clients: ws://<host>:8000) with that token; OASIS_PORT picks
# another port (the server, the published port and the image's healthcheck all follow it).
# podman compose builds an OCI image, which drops the healthcheck: build it first with
# podman build --format docker (docker/server.Dockerfile says how).
services:
  oasis-serve:
    build:
      context: ..
      dockerfile: docker/server.Dockerfile
    image: oasis-serve:0.1.0
    environment:
      OASIS_TOKEN: "${OASIS_TOKEN:?set OASIS_TOKEN (clients send it as a bearer token)}"
      OASIS_PORT: "${OASIS_PORT:-8000}"
    volumes:
      - type: bind
        source: "${OASIS_CKPT:?set OASIS_CKPT to the checkpoint file to serve}"
        target: /models/model.safetensors
        read_only: true
    ports:
      - "${OASIS_PORT:-8000}:${OASIS_PORT:-8000}"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    stop_signal: SIGTERM
    stop_grace_period: 30s  # the drain needs at most the inference in flight plus the close handshakes
    restart: unless-stopped
