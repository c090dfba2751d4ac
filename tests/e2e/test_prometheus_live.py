"""A real Prometheus (Debian's package) scraping a real `bluevla serve`, started with deploy/Dockerfile's entry
command and environment: after known traffic, the recording rules of deploy/prometheus/rules.yml return what the
traffic implies, every rule evaluates without error, every Grafana expression runs and names only live series,
and the image's HEALTHCHECK command passes against the live server."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import time

import httpx
import pytest
import yaml

from deploy_support import (
    DEPLOY,
    as_query,
    dashboard_exprs,
    dockerfile_instructions,
    exec_form,
    exported_sample_names,
    load_dashboard,
    promql_metric_names,
    recorded_names,
)
from serve_support import MSGPACK, camera_frame, free_port, msgpack_body, scrape, serve_process, stop_process

pytestmark = pytest.mark.slow

LANGUAGE_FRAMES, DIRECT_FRAMES = 1, 4  # activation ratio 0.2; a tiny-backbone language frame is 100 tokens
SCRAPE_S = 1  # scrape and rule-evaluation interval for the test Prometheus


def image_entry() -> tuple[list[str], dict[str, str]]:
    """deploy/Dockerfile's ENTRYPOINT + CMD and the BLUEVLA_*/HF_* variables its runtime stage sets."""
    entry, cmd, env = [], [], {}
    for word, args in dockerfile_instructions(DEPLOY / "Dockerfile"):
        if word == "FROM":
            entry, cmd, env = [], [], {}  # only the last stage counts
        elif word == "ENTRYPOINT":
            entry = exec_form(args)
        elif word == "CMD":
            cmd = exec_form(args)
        elif word == "ENV":
            for pair in exec_form(args):
                key, _, val = pair.partition("=")
                if key.startswith(("BLUEVLA_", "HF_")):
                    env[key] = val
    return entry + cmd, env


def healthcheck_command() -> list[str]:
    for word, args in dockerfile_instructions(DEPLOY / "Dockerfile"):
        if word == "HEALTHCHECK":
            return exec_form(args[args.index("CMD") + 3:])
    raise AssertionError("deploy/Dockerfile has no HEALTHCHECK")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """(base URL, port) of `bluevla serve` started as the image starts it, on a free loopback port.
    The speed gate replaces the default gate only to skip its start-up calibration; every frame here forces
    its mode, so the gate does not change the traffic."""
    argv, image_env = image_entry()
    assert argv[0] == "bluevla"
    port = free_port()
    env = image_env | {"BLUEVLA_HOST": "127.0.0.1", "BLUEVLA_PORT": str(port),
                       "BLUEVLA_GATE_KIND": "speed", "BLUEVLA_LOG_LEVEL": "warning"}
    log = tmp_path_factory.mktemp("bluevla") / "serve.log"
    with serve_process(argv[1:], log, env=env, port=port, ready_timeout_s=240) as (base, _, _):
        yield base, port


@pytest.fixture(scope="module")
def prometheus(server, tmp_path_factory):
    """Base URL of a Prometheus on 127.0.0.1 running deploy/prometheus's scrape job and rules, aimed at `server`,
    scraping and evaluating every second; it has scraped bluevla (zero frames) before this returns."""
    binary = shutil.which("prometheus")
    if binary is None:
        pytest.skip("prometheus not found: install Debian's prometheus package (.ci/install-prometheus does)")
    _, port = server
    tmp = tmp_path_factory.mktemp("prometheus")
    config = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    config["global"].update(scrape_interval=f"{SCRAPE_S}s", evaluation_interval=f"{SCRAPE_S}s")
    config["rule_files"] = [str(DEPLOY / "prometheus" / f) for f in config["rule_files"]]
    (job,) = [j for j in config["scrape_configs"] if j["job_name"] == "bluevla"]
    job["static_configs"] = [{"targets": [f"127.0.0.1:{port}"]}]
    (tmp / "prometheus.yml").write_text(yaml.safe_dump(config))
    web_port = free_port()
    log = tmp / "prometheus.log"
    with open(log, "wb") as sink:
        proc = subprocess.Popen([binary, f"--config.file={tmp / 'prometheus.yml'}",
                                 f"--storage.tsdb.path={tmp / 'data'}",
                                 f"--web.listen-address=127.0.0.1:{web_port}", "--log.level=warn"],
                                stdout=sink, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{web_port}"
    try:
        deadline = time.monotonic() + 60
        while True:  # the first scrape can take seconds: wait until bluevla is up and its zero counters stored
            assert proc.poll() is None, f"prometheus exited:\n{log.read_text()}"
            assert time.monotonic() < deadline, f"prometheus never scraped bluevla:\n{log.read_text()}"
            try:
                up = query(base, 'up{job="bluevla"}')
                frames = query(base, 'sum(bluevla_frames_total{job="bluevla"})')
                if up and up[0][1] == 1 and frames:
                    break
            except (httpx.TransportError, ValueError):
                pass  # not listening yet, or 503 "Service Unavailable" (plain text) while its storage opens
            time.sleep(0.2)
        yield base
    finally:
        stop_process(proc)


def query(base: str, promql: str) -> list[tuple[dict, float]]:
    r = httpx.get(base + "/api/v1/query", params={"query": promql}, timeout=10)
    body = r.json()
    assert body["status"] == "success", f"{promql}: {body}"
    return [(s["metric"], float(s["value"][1])) for s in body["data"]["result"]]


def histogram_quantile(q: float, buckets: dict[float, float]) -> float:
    """Prometheus's histogram_quantile on cumulative bucket counts {upper bound: count} (linear inside a bucket;
    the +Inf bucket answers with the largest finite bound)."""
    bounds = sorted(buckets)
    counts = [buckets[b] for b in bounds]
    rank = q * counts[-1]
    b = next(i for i, c in enumerate(counts) if c >= rank)
    if b == len(bounds) - 1:
        return bounds[-2]
    start, count = (bounds[b - 1], counts[b] - counts[b - 1]) if b > 0 else (0.0, counts[0])
    return start + (bounds[b] - start) * ((rank - (counts[b - 1] if b > 0 else 0.0)) / count)


@pytest.fixture(scope="module")
def traffic(server, prometheus):
    """Sends the known frames, then waits until Prometheus has scraped all of them and evaluated the rules
    after that scrape. Returns the server's own /metrics samples at the end."""
    base, _ = server
    t0 = time.monotonic()
    image = camera_frame(7)
    modes = ["language"] * LANGUAGE_FRAMES + ["direct"] * DIRECT_FRAMES
    with httpx.Client(base_url=base, timeout=120) as c:
        for i, mode in enumerate(modes[::2] + modes[1::2]):  # language frames spread through the run
            r = c.post("/v1/act", content=msgpack_body(image, mode=mode, frame=i), headers=MSGPACK)
            assert r.status_code == 200, r.text
    traffic_s = time.monotonic() - t0
    # The 1 m rates are exact only while the window still holds the zero sample scraped before the traffic.
    assert traffic_s < 50, f"traffic took {traffic_s:.0f} s: too slow for the 1 m window checks"
    deadline = time.monotonic() + 30
    while query(prometheus, 'sum(bluevla_frames_total{job="bluevla"})')[0][1] < len(modes):
        assert time.monotonic() < deadline, "Prometheus never scraped the frames sent"
        time.sleep(0.2)
    time.sleep(2.5 * SCRAPE_S)  # at least two rule evaluations after that scrape
    return scrape(httpx.get(base + "/metrics", timeout=10).text)


def _recorded(prometheus: str, name: str, **labels: str) -> float:
    rows = [v for m, v in query(prometheus, name) if all(m.get(k) == val for k, val in labels.items())]
    assert len(rows) == 1, f"{name}{labels}: {rows}"
    return rows[0]


def test_activation_ratio_rules_match_the_traffic(prometheus, traffic) -> None:
    expected = LANGUAGE_FRAMES / (LANGUAGE_FRAMES + DIRECT_FRAMES)
    served = {b: traffic[("bluevla_frames_total", (("branch", b),))] for b in ("language", "direct")}
    assert served == {"language": LANGUAGE_FRAMES, "direct": DIRECT_FRAMES}
    for window in ("1m", "5m"):
        got = _recorded(prometheus, f"job:bluevla_language_activation_ratio:rate{window}", job="bluevla")
        assert abs(got - expected) <= 0.01, f"activation ratio over {window}: {got} vs {expected}"


def test_fps_rule_counts_the_frames_of_the_last_minute(prometheus, traffic) -> None:
    frames = LANGUAGE_FRAMES + DIRECT_FRAMES
    per_minute = 60 * _recorded(prometheus, "job:bluevla_fps:rate1m", job="bluevla")
    # rate() extrapolates the sampled span S by up to 1.1 scrape intervals at each end, so it reads up to
    # (S + 2.2 * SCRAPE_S) / S times the increase; `traffic` waits at least 2 scrapes past the last frame, so S >= 2
    # scrapes and the factor stays under 2.1 (clean-clone runs measured 6.37 and 7.51 for 5 frames)
    assert frames <= per_minute <= frames * (2 + 2.2) / 2, per_minute


def test_latency_quantile_rules_match_the_server_histograms(prometheus, traffic) -> None:
    for family, label, values in (("bluevla_request_duration_seconds", "branch", ("language", "direct")),
                                  ("bluevla_stage_duration_seconds", "stage", ("prefill", "decode_language"))):
        level = "job_branch" if label == "branch" else "job_stage"
        for value in values:
            buckets = {float(dict(labels)["le"]): v for (name, labels), v in traffic.items()
                       if name == family + "_bucket" and dict(labels).get(label) == value}
            assert buckets[math.inf] > 0, f"{family}{{{label}={value}}} has no observations"
            quantiles = ("p50", "p90", "p99") if label == "branch" else ("p50", "p99")
            for q in quantiles:
                got = _recorded(prometheus, f"{level}:{family}:{q}_5m", **{label: value})
                want = histogram_quantile(int(q[1:]) / 100, buckets)
                assert got == pytest.approx(want, rel=1e-6), f"{q} of {family}{{{label}={value}}}"


def test_every_rule_evaluates_cleanly(prometheus, traffic) -> None:
    body = httpx.get(prometheus + "/api/v1/rules", timeout=10).json()
    rules = [r for g in body["data"]["groups"] for r in g["rules"]]
    assert {r["name"] for r in rules if r["type"] == "alerting"} == {
        "BluevlaNoFrames", "BluevlaLatencyP99OverBudget", "BluevlaErrorRatioHigh", "BluevlaActivationRatioOutOfBand"}
    bad = [(r["name"], r.get("lastError")) for r in rules if r["health"] != "ok"]
    assert not bad, bad
    # 0.2 is inside the activation band; the tiny backbone is within the latency budgets only on fast machines
    firing = {r["name"] for r in rules if r["type"] == "alerting" and r["state"] != "inactive"}
    assert not firing & {"BluevlaActivationRatioOutOfBand", "BluevlaErrorRatioHigh", "BluevlaNoFrames"}


def test_dashboard_expressions_run_on_live_series(server, prometheus, traffic) -> None:
    base, _ = server
    live = exported_sample_names(httpx.get(base + "/metrics", timeout=10).text) | recorded_names()
    empty = []
    for title, expr in dashboard_exprs(load_dashboard()):
        unknown = promql_metric_names(expr) - live
        assert not unknown, f"{title}: {sorted(unknown)} not in the live /metrics nor recorded by rules.yml"
        if not query(prometheus, as_query(expr)):
            empty.append(title)
    # only failure panels may be empty: this traffic had no rejections, errors or disconnects
    assert set(empty) <= {"Rejections by reason", "Errors by kind", "Client disconnects"}, empty


def test_image_healthcheck_command_passes_on_the_live_server(server) -> None:
    _, port = server
    cmd = healthcheck_command()
    assert cmd[0] == "python3"
    cmd[0] = sys.executable  # the image's python3 is its venv's python, as this one is
    ok = subprocess.run(cmd, env=os.environ | {"BLUEVLA_PORT": str(port)}, capture_output=True, timeout=30)
    assert ok.returncode == 0, ok.stderr.decode()
    down = subprocess.run(cmd, env=os.environ | {"BLUEVLA_PORT": str(free_port())}, capture_output=True, timeout=30)
    assert down.returncode != 0
