"""deploy/grafana/bluevla.json: valid JSON in Grafana's dashboard shape, every expression names only series the
service's real metrics registry exports or rules.yml records, and it covers what the issue promises."""

from __future__ import annotations

from deploy_support import dashboard_exprs, exported_sample_names, load_dashboard, promql_metric_names, recorded_names


def _service_metric_names() -> set[str]:
    from bluevla.service.metrics import ServiceMetrics

    text, _ = ServiceMetrics().render()
    return exported_sample_names(text.decode())


def test_dashboard_is_a_grafana_dashboard() -> None:
    dash = load_dashboard()
    assert dash["uid"] and dash["title"] and isinstance(dash["schemaVersion"], int)
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids)), "panel ids must be unique"
    for panel in dash["panels"]:
        assert {"x", "y", "w", "h"} <= panel["gridPos"].keys()
        for target in panel.get("targets", []):
            assert target["datasource"]["uid"] == "${datasource}", panel["title"]
    variables = {v["name"] for v in dash["templating"]["list"]}
    assert {"datasource", "job", "instance"} <= variables


def test_every_expression_uses_exported_or_recorded_series() -> None:
    known = _service_metric_names() | recorded_names()
    exprs = dashboard_exprs(load_dashboard())
    assert len(exprs) >= 15
    for title, expr in exprs:
        names = promql_metric_names(expr)
        assert names, f"{title}: no metric in {expr!r}"
        unknown = names - known
        assert not unknown, (f"{title}: {sorted(unknown)} neither exported by bluevla.service.metrics "
                             "nor recorded in rules.yml")


def test_dashboard_covers_the_promised_views() -> None:
    used = set().union(*(promql_metric_names(e) for _, e in dashboard_exprs(load_dashboard())))
    for needed in ("job_branch:bluevla_request_duration_seconds:p99_5m",  # latency per branch
                   "bluevla_stage_duration_seconds_bucket",  # per stage
                   "job:bluevla_fps:rate1m", "bluevla_fps",  # FPS
                   "job:bluevla_language_activation_ratio:rate5m",  # activation ratio
                   "bluevla_gate_probability_bucket",  # gate-probability distribution
                   "bluevla_requests_waiting",  # queue depth
                   "bluevla_requests_rejected_total",  # rejections
                   "bluevla_generated_tokens_total"):  # tokens per second
        assert needed in used, needed


def test_promql_name_extraction() -> None:
    expr = ('histogram_quantile(0.99, sum by (stage, le) (rate(bluevla_stage_duration_seconds_bucket'
            '{job=~"$job", le!="x"}[5m]))) > on () group_left bluevla_config:max offset 1m')
    assert promql_metric_names(expr) == {"bluevla_stage_duration_seconds_bucket", "bluevla_config:max"}
