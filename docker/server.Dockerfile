# oasis-serve on an NVIDIA GPU host. Build from the repository root:
#   docker build -f docker/server.Dockerfile -t oasis-serve .
# Run (the checkpoint is mounted, never baked in; a token is required to bind 0.0.0.0):
#   docker run --gpus all -p 8000:8000 -e OASIS_TOKEN=... -v $PWD/model.safetensors:/models/model.safetensors:ro oasis-serve
ARG CUDA_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04
FROM ${CUDA_IMAGE}

# torch from PyPI bundles its CUDA libraries; the base image brings the driver-side runtime and cuDNN.
ARG TORCH_SPEC="torch==2.14.1"
ARG TORCH_INDEX_URL=https://pypi.org/simple

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH

RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv \
    && pip install --index-url "${TORCH_INDEX_URL}" "${TORCH_SPEC}"

WORKDIR /opt/oasis
# Dependencies first (cached until a pyproject or the pins change), then the code.
COPY requirements-test.txt pyproject.toml README.md ./
COPY client/pyproject.toml client/
COPY client/oasis_client client/oasis_client
COPY oasis_server oasis_server
COPY configs configs
RUN pip install -c requirements-test.txt ./client . \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin oasis

USER oasis
EXPOSE 8000
# 200 only once the checkpoint is loaded and warmed up (compilation included), hence the long start period.
HEALTHCHECK --start-period=300s --interval=10s --timeout=5s --retries=3 \
    CMD ["python3", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status != 200)"]
# SIGTERM (docker stop) drains: the inference in flight finishes, sessions close with 1001, exit 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["oasis-serve"]
CMD ["--ckpt", "/models/model.safetensors", "--host", "0.0.0.0", "--port", "8000", "--device", "cuda"]
