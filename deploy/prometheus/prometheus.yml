# Prometheus for one bluevla server: `prometheus --config.file=deploy/prometheus/prometheus.yml`.
# Rule files are resolved relative to this file. The target is the default `bluevla serve` address
# (127.0.0.1:8000); compose.yaml runs Prometheus in bluevla's network namespace so the same address works there.
global:
  scrape_interval: 5s        # one frame takes ~0.05-2 s; 5 s keeps the 1 m rates smooth at low cost
  evaluation_interval: 5s    # recording and alerting rules
  external_labels:
    service: bluevla

rule_files:
  - rules.yml

scrape_configs:
  - job_name: bluevla
    metrics_path: /metrics
    scheme: http
    static_configs:
      - targets: ["127.0.0.1:8000"]
