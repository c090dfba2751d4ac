"""Helpers for the deploy/ tests: metric names in PromQL expressions and in a /metrics page, the Grafana
dashboard's expressions, and a small Dockerfile reader. Imported as `deploy_support` (tests/ is on sys.path
because tests/conftest.py lives there)."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"

_PROMQL_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "and", "or", "unless",
                    "offset", "inf", "nan", "atan2"}


def promql_metric_names(expr: str) -> set[str]:
    """The metric (series) names an expression selects: identifiers that are not functions, keywords,
    label names inside {...} or grouping lists, range durations, or string contents."""
    text = re.sub(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'', '""', expr)  # strings
    text = re.sub(r"\{[^}]*\}", "", text)  # label matchers
    text = re.sub(r"\[[^\]]*\]", "", text)  # ranges and subqueries
    text = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", text)
    names = set()
    for m in re.finditer(r"(?<![\w.$:])([a-zA-Z_:][a-zA-Z0-9_:]*)(?![\w:])(?!\s*\()", text):
        if m.group(1).lower() not in _PROMQL_KEYWORDS:
            names.add(m.group(1))
    return names


def exported_sample_names(metrics_text: str) -> set[str]:
    """Every series name a Prometheus text page can be queried by, from its `# TYPE` lines (families with no
    samples yet, such as a labelled counter before its first increment, count too)."""
    names = set()
    for line in metrics_text.splitlines():
        parts = line.split()
        if len(parts) != 4 or parts[:2] != ["#", "TYPE"]:
            continue
        name, kind = parts[2], parts[3]
        if kind == "counter":
            base = name.removesuffix("_total")
            names |= {base + "_total", base + "_created"}
        elif kind == "histogram":
            names |= {name + s for s in ("_bucket", "_sum", "_count", "_created")}
        elif kind == "summary":
            names |= {name, name + "_sum", name + "_count", name + "_created"}
        else:
            names.add(name)
    return names


def load_dashboard() -> dict:
    return json.loads((DEPLOY / "grafana" / "bluevla.json").read_text())


def dashboard_exprs(dashboard: dict) -> list[tuple[str, str]]:
    """(panel title, PromQL) for every target of every panel, rows' nested panels included."""
    out = []
    stack = list(dashboard["panels"])
    while stack:
        panel = stack.pop(0)
        stack.extend(panel.get("panels", []))
        for target in panel.get("targets", []):
            out.append((panel["title"], target["expr"]))
    return out


def as_query(expr: str, *, rate_interval: str = "1m") -> str:
    """A dashboard expression with Grafana's variables filled in, ready for Prometheus's HTTP API."""
    return expr.replace("$__rate_interval", rate_interval).replace('"$job"', '".*"').replace('"$instance"', '".*"')


def recorded_names() -> set[str]:
    import yaml

    groups = yaml.safe_load((DEPLOY / "prometheus" / "rules.yml").read_text())["groups"]
    return {rule["record"] for group in groups for rule in group["rules"] if "record" in rule}


def dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order, continuation lines joined and comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):
            continue  # a comment inside a continued instruction
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = (pending + line).strip()
        pending = ""
        word, _, rest = full.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def exec_form(args: str) -> list[str]:
    """A JSON exec-form argument list (["a", "b"]); shell form is split like a shell would."""
    args = args.strip()
    return json.loads(args) if args.startswith("[") else shlex.split(args)
