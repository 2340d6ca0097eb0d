# oasis-serve with a mounted checkpoint, on one NVIDIA GPU.
#   OASIS_TOKEN=$(openssl rand -hex 16) OASIS_CKPT=/path/to/model.safetensors docker compose -f docker/compose.yaml up
# Robots connect to ws://<host>:8000/v1/stream (openpi clients: ws://<host>:8000) with that token.
services:
  oasis-serve:
    build:
      context: ..
      dockerfile: docker/server.Dockerfile
    image: oasis-serve:0.1.0
    environment:
      OASIS_TOKEN: "${OASIS_TOKEN:?set OASIS_TOKEN (clients send it as a bearer token)}"
    volumes:
      - type: bind
        source: "${OASIS_CKPT:?set OASIS_CKPT to the checkpoint file to serve}"
        target: /models/model.safetensors
        read_only: true
    ports:
      - "8000:8000"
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
