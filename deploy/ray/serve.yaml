# bluevla on Ray Serve. From the repository root (where `deploy` is importable):
#   serve run deploy/ray/serve.yaml
# On a multi-node cluster: the same file, `serve deploy deploy/ray/serve.yaml --address http://HEAD:8265`
# (docs/deploy.md, "Ray Serve"). Application args are bluevla.service.settings.Settings fields.
proxy_location: EveryNode   # one HTTP proxy per node; put a load balancer in front of the nodes
http_options:
  host: 127.0.0.1           # 0.0.0.0 to accept traffic from other machines
  port: 8000
applications:
  - name: bluevla
    route_prefix: /
    import_path: deploy.ray_serve:app_builder
    args:
      backbone: drive       # preset (drive: the trained default) or a directory present on every node
      # gate: /models/gate.onnx   # a gate file present on every node; default: the backbone's default gate
      queue_size: 8         # frames one replica lets wait for its worker (more get 429 from the replica)
      # metrics_port: 9100  # each replica serves /metrics on 9100 + its rank on the node, for Prometheus
      # metrics_host: 0.0.0.0  # where those bind (default 127.0.0.1: a Prometheus on the same node only)
    deployments:
      - name: bluevla
        num_replicas: 2
        # Or scale on load instead of a fixed count (a WebSocket session is one ongoing request):
        # autoscaling_config: {min_replicas: 1, max_replicas: 8, target_ongoing_requests: 2}
        max_ongoing_requests: 8   # per replica, at once
        max_queued_requests: 16   # waiting for a replica; beyond this Ray answers 503
        ray_actor_options:
          num_cpus: 1             # GPU replicas: num_gpus: 1 (one policy per GPU)
