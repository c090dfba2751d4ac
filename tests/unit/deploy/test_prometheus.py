"""deploy/prometheus: Prometheus's own checker accepts the config and rules, and the rules' unit tests
(synthetic series → recorded values and alerts, deploy/prometheus/rules_test.yml) pass under promtool."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

PROM_DIR = Path(__file__).resolve().parents[3] / "deploy" / "prometheus"


@pytest.fixture(scope="module")
def promtool() -> str:
    path = shutil.which("promtool")
    if path is None:
        pytest.skip("promtool not found: install Debian's prometheus package (.ci/run does) to check deploy/prometheus")
    return path


def _run(promtool: str, *args: str) -> str:
    proc = subprocess.run([promtool, *args], cwd=PROM_DIR, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, f"promtool {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout + proc.stderr


def test_promtool_check_config(promtool: str) -> None:
    out = _run(promtool, "check", "config", "prometheus.yml")
    assert "1 rule files found" in out


def test_promtool_check_rules(promtool: str) -> None:
    out = _run(promtool, "check", "rules", "rules.yml")
    assert "SUCCESS" in out


def test_promtool_rule_unit_tests(promtool: str) -> None:
    out = _run(promtool, "test", "rules", "rules_test.yml")
    assert "SUCCESS" in out


def test_rules_cover_the_promised_series() -> None:
    """The recording and alerting rules the README documents exist (names are what dashboards query)."""
    groups = yaml.safe_load((PROM_DIR / "rules.yml").read_text())["groups"]
    records = {r["record"] for g in groups for r in g["rules"] if "record" in r}
    alerts = {r["alert"] for g in groups for r in g["rules"] if "alert" in r}
    for window in ("1m", "5m"):
        assert f"job:bluevla_language_activation_ratio:rate{window}" in records
    for q in ("p50", "p90", "p99"):
        assert f"job_branch:bluevla_request_duration_seconds:{q}_5m" in records
    assert "job:bluevla_fps:rate1m" in records
    assert alerts == {"BluevlaNoFrames", "BluevlaLatencyP99OverBudget", "BluevlaErrorRatioHigh",
                      "BluevlaActivationRatioOutOfBand"}
