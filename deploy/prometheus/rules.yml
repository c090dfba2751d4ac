# bluevla recording and alerting rules (`promtool check rules deploy/prometheus/rules.yml`).
# Recorded names follow Prometheus's level:metric:operations convention; all values are in base units.
# Tested by `promtool test rules deploy/prometheus/rules_test.yml` and against a live server in
# tests/e2e/test_prometheus.py.
groups:
  # The knobs the alerts compare against: edit the numbers here (one place, no templating).
  # Budgets are for a GPU deployment of the SimLingo-1B backbone; a CPU deployment needs larger ones.
  - name: bluevla-config
    rules:
      - record: bluevla_config:p99_latency_budget_seconds
        expr: vector(0.5)
        labels:
          branch: direct
      - record: bluevla_config:p99_latency_budget_seconds
        expr: vector(5)
        labels:
          branch: language
      - record: bluevla_config:error_ratio_max
        expr: vector(0.01)
      # The paper's gate sends 21.4 % of Bench2Drive frames to language; far outside this band the gate or its
      # input has drifted (new camera, new town, a different gate file).
      - record: bluevla_config:activation_ratio_min
        expr: vector(0.05)
      - record: bluevla_config:activation_ratio_max
        expr: vector(0.5)

  - name: bluevla-recording
    rules:
      # Frames served per second (both branches).
      - record: job:bluevla_fps:rate1m
        expr: sum by (job) (rate(bluevla_frames_total[1m]))
      # Language frames / all frames. `or ... * 0` keeps the ratio defined (0) before the first language frame.
      - record: job:bluevla_language_activation_ratio:rate1m
        expr: |
          (
              sum by (job) (rate(bluevla_frames_total{branch="language"}[1m]))
            or
              sum by (job) (rate(bluevla_frames_total[1m])) * 0
          )
          / sum by (job) (rate(bluevla_frames_total[1m]))
      - record: job:bluevla_language_activation_ratio:rate5m
        expr: |
          (
              sum by (job) (rate(bluevla_frames_total{branch="language"}[5m]))
            or
              sum by (job) (rate(bluevla_frames_total[5m])) * 0
          )
          / sum by (job) (rate(bluevla_frames_total[5m]))
      # Request latency per branch (language | direct).
      - record: job_branch:bluevla_request_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (job, branch, le) (rate(bluevla_request_duration_seconds_bucket[5m])))
      - record: job_branch:bluevla_request_duration_seconds:p90_5m
        expr: histogram_quantile(0.90, sum by (job, branch, le) (rate(bluevla_request_duration_seconds_bucket[5m])))
      - record: job_branch:bluevla_request_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, branch, le) (rate(bluevla_request_duration_seconds_bucket[5m])))
      # Per-stage latency (preprocess, vision, prefill, gate, decode_language, decode_action).
      - record: job_stage:bluevla_stage_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (job, stage, le) (rate(bluevla_stage_duration_seconds_bucket[5m])))
      - record: job_stage:bluevla_stage_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, stage, le) (rate(bluevla_stage_duration_seconds_bucket[5m])))
      # Generated language tokens per second.
      - record: job:bluevla_generated_tokens:rate1m
        expr: sum by (job) (rate(bluevla_generated_tokens_total[1m]))
      # Failed requests / (served frames + failed requests); 0, not missing, before the first error.
      - record: job:bluevla_error_ratio:rate5m
        expr: |
          (sum by (job) (rate(bluevla_errors_total[5m])) or sum by (job) (rate(bluevla_frames_total[5m])) * 0)
          /
          (
              sum by (job) (rate(bluevla_frames_total[5m]))
            +
              (sum by (job) (rate(bluevla_errors_total[5m])) or sum by (job) (rate(bluevla_frames_total[5m])) * 0)
          )

  - name: bluevla-alerts
    rules:
      # Zero frames over the last minute while the model is loaded, held for 1 m so a replica that just became
      # ready (or a scrape gap) gets a minute of grace.
      - alert: BluevlaNoFrames
        expr: |
          sum by (job, instance) (increase(bluevla_frames_total[1m])) == 0
          and on (job, instance) max by (job, instance) (bluevla_model_info) == 1
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "bluevla {{ $labels.instance }} served no frames for 1 minute while ready"
          description: "No client is sending frames, or every request fails before it is counted."
      - alert: BluevlaLatencyP99OverBudget
        expr: |
          job_branch:bluevla_request_duration_seconds:p99_5m
          > on (branch) group_left bluevla_config:p99_latency_budget_seconds
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "bluevla p99 latency of the {{ $labels.branch }} branch is {{ $value | humanizeDuration }}, over its budget"
          description: "Budgets are bluevla_config:p99_latency_budget_seconds in rules.yml."
      - alert: BluevlaErrorRatioHigh
        expr: job:bluevla_error_ratio:rate5m > on () group_left bluevla_config:error_ratio_max
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "bluevla error ratio {{ $value | humanizePercentage }} over the last 5 minutes"
          description: "See bluevla_errors_total by kind."
      - alert: BluevlaActivationRatioOutOfBand
        expr: |
          (job:bluevla_language_activation_ratio:rate5m < on () group_left bluevla_config:activation_ratio_min)
          or
          (job:bluevla_language_activation_ratio:rate5m > on () group_left bluevla_config:activation_ratio_max)
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "bluevla language-activation ratio {{ $value | humanizePercentage }} is outside its band"
          description: "The gate or its input drifted (camera, town, gate file); band is bluevla_config:activation_ratio_min/max."
