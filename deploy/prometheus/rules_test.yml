# Unit tests for rules.yml on synthetic series: `promtool test rules deploy/prometheus/rules_test.yml`.
rule_files:
  - rules.yml
evaluation_interval: 15s

tests:
  # 0.2 language + 0.8 direct frames per second: FPS 1, activation ratio 0.2; all direct requests take 50-100 ms.
  - interval: 15s
    input_series:
      - series: 'bluevla_frames_total{job="bluevla", instance="a:8000", branch="language"}'
        values: '0+3x40'
      - series: 'bluevla_frames_total{job="bluevla", instance="a:8000", branch="direct"}'
        values: '0+12x40'
      - series: 'bluevla_request_duration_seconds_bucket{job="bluevla", instance="a:8000", branch="direct", le="0.05"}'
        values: '0x40'
      - series: 'bluevla_request_duration_seconds_bucket{job="bluevla", instance="a:8000", branch="direct", le="0.1"}'
        values: '0+12x40'
      - series: 'bluevla_request_duration_seconds_bucket{job="bluevla", instance="a:8000", branch="direct", le="+Inf"}'
        values: '0+12x40'
      - series: 'bluevla_generated_tokens_total{job="bluevla", instance="a:8000"}'
        values: '0+150x40'
      - series: 'bluevla_model_info{job="bluevla", instance="a:8000", preset="tiny", gate_sha256="ab", threshold="0.66"}'
        values: '1x40'
    promql_expr_test:
      - expr: job:bluevla_fps:rate1m
        eval_time: 5m
        exp_samples:
          - labels: 'job:bluevla_fps:rate1m{job="bluevla"}'
            value: 1
      - expr: job:bluevla_language_activation_ratio:rate1m
        eval_time: 5m
        exp_samples:
          - labels: 'job:bluevla_language_activation_ratio:rate1m{job="bluevla"}'
            value: 0.2
      - expr: job:bluevla_language_activation_ratio:rate5m
        eval_time: 8m
        exp_samples:
          - labels: 'job:bluevla_language_activation_ratio:rate5m{job="bluevla"}'
            value: 0.2
      - expr: job_branch:bluevla_request_duration_seconds:p50_5m
        eval_time: 8m
        exp_samples:
          - labels: 'job_branch:bluevla_request_duration_seconds:p50_5m{job="bluevla", branch="direct"}'
            value: 0.07500000000000001  # 0.075 to the last bit Prometheus computes
      - expr: job_branch:bluevla_request_duration_seconds:p90_5m
        eval_time: 8m
        exp_samples:
          - labels: 'job_branch:bluevla_request_duration_seconds:p90_5m{job="bluevla", branch="direct"}'
            value: 0.095
      - expr: job_branch:bluevla_request_duration_seconds:p99_5m
        eval_time: 8m
        exp_samples:
          - labels: 'job_branch:bluevla_request_duration_seconds:p99_5m{job="bluevla", branch="direct"}'
            value: 0.0995
      - expr: job:bluevla_error_ratio:rate5m  # no errors yet: 0, not missing
        eval_time: 8m
        exp_samples:
          - labels: 'job:bluevla_error_ratio:rate5m{job="bluevla"}'
            value: 0
      - expr: job:bluevla_generated_tokens:rate1m
        eval_time: 5m
        exp_samples:
          - labels: 'job:bluevla_generated_tokens:rate1m{job="bluevla"}'
            value: 10
    alert_rule_test:  # traffic flows, latency and ratio inside their budgets: nothing fires
      - eval_time: 9m
        alertname: BluevlaNoFrames
        exp_alerts: []
      - eval_time: 9m
        alertname: BluevlaLatencyP99OverBudget
        exp_alerts: []
      - eval_time: 9m
        alertname: BluevlaActivationRatioOutOfBand
        exp_alerts: []

  # Only direct frames so far: the activation ratio is 0, not missing.
  - interval: 15s
    input_series:
      - series: 'bluevla_frames_total{job="bluevla", instance="a:8000", branch="direct"}'
        values: '0+3x10'
    promql_expr_test:
      - expr: job:bluevla_language_activation_ratio:rate1m
        eval_time: 2m
        exp_samples:
          - labels: 'job:bluevla_language_activation_ratio:rate1m{job="bluevla"}'
            value: 0

  # A loaded server that stops receiving frames at 2m: the alert is pending at 3m30s, firing from 4m.
  - interval: 15s
    input_series:
      - series: 'bluevla_frames_total{job="bluevla", instance="a:8000", branch="direct"}'
        values: '0+3x8 24x40'
      - series: 'bluevla_model_info{job="bluevla", instance="a:8000", preset="tiny", gate_sha256="ab", threshold="0.66"}'
        values: '1x48'
    alert_rule_test:
      - eval_time: 2m30s
        alertname: BluevlaNoFrames
        exp_alerts: []
      - eval_time: 4m15s
        alertname: BluevlaNoFrames
        exp_alerts:
          - exp_labels:
              severity: warning
              job: bluevla
              instance: a:8000
            exp_annotations:
              summary: "bluevla a:8000 served no frames for 1 minute while ready"
              description: "No client is sending frames, or every request fails before it is counted."

  # Direct requests all between 0.5 s and 1 s (p99 0.995 s > 0.5 s budget), 2 % of requests failing,
  # and 90 % of frames on the language branch.
  - interval: 15s
    input_series:
      - series: 'bluevla_frames_total{job="bluevla", instance="a:8000", branch="language"}'
        values: '0+9x100'
      - series: 'bluevla_frames_total{job="bluevla", instance="a:8000", branch="direct"}'
        values: '0+1x100'
      - series: 'bluevla_errors_total{job="bluevla", instance="a:8000", kind="internal"}'
        values: '0+0.2x100'
      - series: 'bluevla_request_duration_seconds_bucket{job="bluevla", instance="a:8000", branch="direct", le="0.5"}'
        values: '0x100'
      - series: 'bluevla_request_duration_seconds_bucket{job="bluevla", instance="a:8000", branch="direct", le="1"}'
        values: '0+1x100'
      - series: 'bluevla_request_duration_seconds_bucket{job="bluevla", instance="a:8000", branch="direct", le="+Inf"}'
        values: '0+1x100'
    promql_expr_test:
      - expr: job:bluevla_error_ratio:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:bluevla_error_ratio:rate5m{job="bluevla"}'
            value: 0.019607843137254916  # 0.2 / 10.2
    alert_rule_test:
      - eval_time: 3m
        alertname: BluevlaLatencyP99OverBudget
        exp_alerts: []  # over budget, but not yet for 5 m
      - eval_time: 12m
        alertname: BluevlaLatencyP99OverBudget
        exp_alerts:
          - exp_labels:
              severity: warning
              job: bluevla
              branch: direct
            exp_annotations:
              summary: "bluevla p99 latency of the direct branch is 995ms, over its budget"
              description: "Budgets are bluevla_config:p99_latency_budget_seconds in rules.yml."
      - eval_time: 12m
        alertname: BluevlaErrorRatioHigh
        exp_alerts:
          - exp_labels:
              severity: critical
              job: bluevla
            exp_annotations:
              summary: "bluevla error ratio 1.961% over the last 5 minutes"
              description: "See bluevla_errors_total by kind."
      - eval_time: 10m
        alertname: BluevlaActivationRatioOutOfBand
        exp_alerts: []  # out of band, but not yet for 15 m
      - eval_time: 24m
        alertname: BluevlaActivationRatioOutOfBand
        exp_alerts:
          - exp_labels:
              severity: warning
              job: bluevla
            exp_annotations:
              summary: "bluevla language-activation ratio 90% is outside its band"
              description: "The gate or its input drifted (camera, town, gate file); band is bluevla_config:activation_ratio_min/max."
