# KubeRay RayService: the fleet on Kubernetes (kubectl apply -f deploy/kuberay-rayservice.yaml, with the KubeRay
# operator installed). The image is docker/fleet.Dockerfile's; the checkpoint and deploy/fleet.yaml come from a
# volume (here a PersistentVolumeClaim named oasis-models holding model.safetensors and fleet.yaml, whose host must
# be 0.0.0.0 and which needs the token, from the secret oasis-token). Size: one GPU worker pod per replica.
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: oasis-fleet
spec:
  serveConfigV2: |
    proxy_location: EveryNode
    http_options:
      host: 0.0.0.0
      port: 8000
    applications:
      - name: oasis
        route_prefix: /
        import_path: oasis_server.fleet:build_app
        args:
          config: /models/fleet.yaml
  rayClusterConfig:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        num-gpus: "0"
      template:
        spec:
          containers:
            - name: ray-head
              image: oasis-fleet:0.1.0
              resources:
                limits: {cpu: "2", memory: 8Gi}
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8000, name: serve}
              env:
                - name: OASIS_TOKEN
                  valueFrom: {secretKeyRef: {name: oasis-token, key: token}}
                - {name: RAY_SERVE_ENABLE_HA_PROXY, value: "1"}  # fleet.yaml's proxy: haproxy
              volumeMounts:
                - {name: models, mountPath: /models, readOnly: true}
          volumes:
            - name: models
              persistentVolumeClaim: {claimName: oasis-models}
    workerGroupSpecs:
      - groupName: gpu
        replicas: 2
        minReplicas: 1
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: oasis-fleet:0.1.0
                resources:
                  limits: {cpu: "4", memory: 24Gi, nvidia.com/gpu: "1"}
                env:
                  - name: OASIS_TOKEN
                    valueFrom: {secretKeyRef: {name: oasis-token, key: token}}
                  - {name: RAY_SERVE_ENABLE_HA_PROXY, value: "1"}
                volumeMounts:
                  - {name: models, mountPath: /models, readOnly: true}
            volumes:
              - name: models
                persistentVolumeClaim: {claimName: oasis-models}
