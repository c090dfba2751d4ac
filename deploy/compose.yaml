# bluevla + Prometheus (the rules and scrape config of deploy/prometheus). From the repository root:
#   docker compose -f deploy/compose.yaml up --build
# bluevla on http://127.0.0.1:8000, Prometheus on http://127.0.0.1:9090. Not exercised here (no Docker engine).
name: bluevla
services:
  bluevla:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        BASE_IMAGE: python:3.11-slim-bookworm
        TORCH_INDEX_URL: https://download.pytorch.org/whl/cpu
    image: bluevla:cpu
    environment:
      BLUEVLA_BACKBONE: ${BLUEVLA_BACKBONE:-drive}  # the trained default; or /models/<dir> from the volume below
      # BLUEVLA_GATE: /models/gate.onnx
    volumes:
      - ${BLUEVLA_MODELS:-../runs/models}:/models:ro
    ports:
      - "127.0.0.1:8000:8000"  # bluevla
      - "127.0.0.1:9090:9090"  # Prometheus, which shares this container's network namespace
    restart: unless-stopped
    stop_grace_period: 40s  # >= the drain timeout (30 s) + 10 s: queued frames are answered before exit
    read_only: true
    tmpfs: [/tmp]
    cap_drop: [ALL]
    security_opt: [no-new-privileges:true]
  prometheus:
    image: prom/prometheus:v2.42.0  # the version the tests run (Debian bookworm's prometheus package)
    # In bluevla's network namespace, the scrape target of prometheus.yml (127.0.0.1:8000) is bluevla itself.
    network_mode: service:bluevla
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --web.listen-address=0.0.0.0:9090
    depends_on:
      bluevla:
        condition: service_started
    restart: unless-stopped
volumes:
  prometheus-data: {}
