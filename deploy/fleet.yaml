# oasis-fleet's config (oasis_server/fleet.py, FleetConfig): one checkpoint, served by several replicas behind Ray
# Serve's proxy. `oasis-fleet --config deploy/fleet.yaml` runs it on this machine (or `--address` a Ray cluster);
# deploy/ray-serve.yaml and deploy/kuberay-rayservice.yaml name this file for `serve deploy` and KubeRay.
checkpoint: /models/model.safetensors  # relative paths are relative to this file
# One replica per GPU: each holds the model and batches its own sessions. Fixed count, or autoscaling on sessions.
# `kill -HUP` a running oasis-fleet to follow this file again (replicas, autoscaling, checkpoint): the replicas are
# replaced one by one, each drained first.
replicas: 2
# Or replicas that follow the open sessions, target_sessions per replica: Serve averages them over look_back_period_s
# and adds a replica once more have stood for upscale_delay_s, removes one after downscale_delay_s of fewer (its
# sessions reconnect to another replica and go on). New replicas take the model's load and warm-up to answer.
# autoscaling: {min_replicas: 1, max_replicas: 8, target_sessions: 8, upscale_delay_s: 30, downscale_delay_s: 600,
#               look_back_period_s: 30}
gpus_per_replica: 1
cpus_per_replica: 2
device: cuda
dtype: auto
compile: "off"
rate_hz: 20
max_sessions: 8  # per replica; a session stays on its replica for the WebSocket's life
max_batch: 8
# haproxy: Ray Serve's HAProxy ingress (leastconn: a new session goes to the replica with the fewest; under 1 ms a
# frame); serve: Serve's Python proxy (milliseconds a frame). On a cluster you start yourself (ray start, KubeRay) set
# RAY_SERVE_ENABLE_HA_PROXY=1 in its environment for haproxy; oasis-fleet sets it for the cluster it starts.
proxy: haproxy
# The proxy binds loopback unless told otherwise; any other address needs a token (here, or env OASIS_TOKEN) or
# insecure: true. Under Ray Serve's own config (ray-serve.yaml) keep http_options.host equal to this host.
host: 127.0.0.1
port: 8000
# token: set OASIS_TOKEN in the environment instead of writing it here
drain_timeout_s: 20  # a replica scaled down or replaced waits this long for its sessions to end, then stops
