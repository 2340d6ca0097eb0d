# oasis-robot, the thin robot-side client (numpy, websockets, msgpack; no torch). Build from the repository root:
#   docker build -f docker/client.Dockerfile -t oasis-robot .      (podman / buildah: the same; no healthcheck here)
# Run the mock robot against a server (host networking keeps the loopback / LAN latency of the bare metal):
#   docker run --rm --network host -e OASIS_TOKEN=... oasis-robot run --server ws://GPU_HOST:8000 --robot mock
# A real arm with its own config and cameras (franky needs the 'franka' extra and a PREEMPT_RT host kernel):
#   docker build -f docker/client.Dockerfile --build-arg EXTRAS=cameras,franka -t oasis-robot:franka .
#   docker run --rm --network host --device /dev/video0 --device /dev/video1 --cap-add SYS_NICE \
#     -v $PWD/my-fr3.yaml:/opt/oasis/fr3.yaml:ro oasis-robot:franka \
#     run --server ws://GPU_HOST:8000 --robot franka --config fr3.yaml --instruction "put the cup on the plate"
# Kinova's kortex_api wheel is not on PyPI: install it into a derived image (pip install kortex_api-*.whl).
FROM python:3.11-slim

# cameras: OpenCV (headless) for USB cameras and --jpeg; add franka (franky) or rerun as needed.
ARG EXTRAS=cameras

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/oasis
# The client package only; the robot configs so `--robot NAME` finds configs/robot/<file> without --config.
# The versions the project is tested with (requirements-test.txt), as in the server image.
COPY requirements-test.txt ./
COPY client/pyproject.toml client/
COPY client/oasis_client client/oasis_client
COPY configs/robot configs/robot
RUN pip install -c requirements-test.txt "./client[${EXTRAS}]" \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin --groups video oasis

USER oasis
# docker stop (SIGTERM) is handled like Ctrl-C: the robot holds, the connection closes, then the process exits.
ENTRYPOINT ["oasis-robot"]
CMD ["--help"]
