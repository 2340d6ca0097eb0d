# The image KubeRay runs for oasis-fleet: the server image (docker/server.Dockerfile) with Ray Serve added.
#   docker build -f docker/server.Dockerfile -t oasis-serve:0.1.0 .
#   docker build -f docker/fleet.Dockerfile -t oasis-fleet:0.1.0 .
# KubeRay starts the Ray processes itself (ray start ...), so the image has no entrypoint of its own.
ARG BASE_IMAGE=oasis-serve:0.1.0
FROM ${BASE_IMAGE}
USER root
# wget: KubeRay's readiness and liveness probes call it
RUN apt-get update && apt-get install -y --no-install-recommends wget && rm -rf /var/lib/apt/lists/* \
    && pip install "ray[serve]==2.61.0"
USER oasis
ENTRYPOINT []
CMD ["bash"]
