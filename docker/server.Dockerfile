# oasis-serve on an NVIDIA GPU host. Build from the repository root:
#   docker build -f docker/server.Dockerfile -t oasis-serve .
#   podman build --format docker -f docker/server.Dockerfile -t oasis-serve .   (buildah bud: --format docker too)
# podman and buildah write OCI images by default, and OCI has no HEALTHCHECK: without --format docker it is dropped.
# Run (the checkpoint is mounted, never baked in; a token is required to bind 0.0.0.0):
#   docker run --gpus all -p 8000:8000 -e OASIS_TOKEN=... -v $PWD/model.safetensors:/models/model.safetensors:ro oasis-serve
#   podman run --device nvidia.com/gpu=all ...   (the NVIDIA Container Toolkit's CDI devices)
# Another port: -e OASIS_PORT=9000 -p 9000:9000. The server listens on OASIS_PORT and the healthcheck probes it:
# do not pass --port. Arguments after the image name replace CMD (the default oasis-serve arguments below).
#
# torch and torchvision come from PyPI, pinned in requirements-torch.txt (which `make venv` installs too). Their
# wheels bring their own CUDA 13 and cuDNN libraries, so the base is plain Python (a CUDA base image would only add
# a second, unused copy) and the host needs an NVIDIA driver for CUDA 13 (580 or newer) and the NVIDIA Container
# Toolkit, which mounts the driver into the container (NVIDIA_DRIVER_CAPABILITIES: a plain base sets none, and
# the toolkit's default, utility, leaves CUDA out). NVIDIA_REQUIRE_CUDA makes `docker run --gpus` refuse a driver
# too old for CUDA 13 when the container starts. For an older driver, build a torch
# for an older CUDA from PyTorch's own index, the same versions as a +cu126 build:
#   --build-arg TORCH_INDEX_URL=<that index's cu126 URL> --build-arg NVIDIA_REQUIRE_CUDA="cuda>=12.6"
ARG PYTHON_IMAGE=python:3.11-slim
FROM ${PYTHON_IMAGE}

ARG TORCH_INDEX_URL=
ARG NVIDIA_REQUIRE_CUDA="cuda>=13.0"
ARG OASIS_PORT=8000

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility \
    NVIDIA_REQUIRE_CUDA=${NVIDIA_REQUIRE_CUDA} \
    OASIS_PORT=${OASIS_PORT}

WORKDIR /opt/oasis
# torch alone first: its 3 GB layer stays cached until its pins change.
COPY requirements-torch.txt ./
RUN pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} -r requirements-torch.txt
# Dependencies next (cached until a pyproject or the pins change), then the code.
COPY requirements-test.txt pyproject.toml README.md ./
COPY client/pyproject.toml client/
COPY client/oasis_client client/oasis_client
COPY oasis_server oasis_server
COPY configs configs
# requirements-torch.txt as constraints: nothing the packages pull in may move torch or torchvision off it.
RUN pip install -c requirements-torch.txt -c requirements-test.txt ./client . \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin oasis

USER oasis
EXPOSE ${OASIS_PORT}
# 200 only once the checkpoint is loaded and warmed up (compilation included), hence the long start period.
HEALTHCHECK --start-period=300s --interval=10s --timeout=5s --retries=3 \
    CMD ["python3", "-c", "import os, sys, urllib.request; url = f\"http://127.0.0.1:{os.environ['OASIS_PORT']}/readyz\"; sys.exit(urllib.request.urlopen(url, timeout=4).status != 200)"]
# SIGTERM (docker stop) drains: the inference in flight finishes, sessions close with 1001, exit 0.
STOPSIGNAL SIGTERM
# The shell only puts OASIS_PORT in; exec makes oasis-serve PID 1, so it gets the stop signal itself.
ENTRYPOINT ["/bin/sh", "-c", "exec oasis-serve --port \"$OASIS_PORT\" \"$@\"", "oasis-serve"]
CMD ["--ckpt", "/models/model.safetensors", "--host", "0.0.0.0", "--device", "cuda"]
