# Ray Serve config for `serve deploy deploy/ray-serve.yaml` on a running cluster (or `serve run deploy/ray-serve.yaml`).
# The application is built by oasis_server.fleet:build_app from the fleet config; http_options.host must be the
# fleet config's host (its token rule is checked against that one). For fleet.yaml's proxy: haproxy, start the
# cluster with RAY_SERVE_ENABLE_HA_PROXY=1 in its environment.
proxy_location: EveryNode
http_options:
  host: 127.0.0.1
  port: 8000
applications:
  - name: oasis
    route_prefix: /
    import_path: oasis_server.fleet:build_app
    args:
      config: deploy/fleet.yaml
