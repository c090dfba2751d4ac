"""deploy/Dockerfile, compose.yaml, k8s/ and ray/serve.yaml, parsed and held against the real service: its CLI
(`bluevla serve` parses the image's entry command), its settings (every BLUEVLA_* variable is a field; ports
agree), and its routes (probe and scrape paths exist). No Docker engine or cluster runs here; the image's entry
command, environment and HEALTHCHECK also run against a live server in tests/e2e/test_prometheus_live.py."""

from __future__ import annotations

import ast
import os
from pathlib import Path
from unittest import mock

import pytest
import yaml

from deploy_support import DEPLOY, REPO, dockerfile_instructions, exec_form

DOCKERFILE = DEPLOY / "Dockerfile"


class _Routes:
    """`path in routes`: the real app answers GET path with anything but 404 (its lifespan not started, so
    nothing loads: /healthz 200, /readyz 503 loading, /metrics 200)."""

    def __init__(self):
        from fastapi.testclient import TestClient

        from bluevla.service.app import create_app
        from bluevla.service.settings import Settings

        self._client = TestClient(create_app(Settings()))

    def __contains__(self, path: str) -> bool:
        return self._client.get(path).status_code != 404


@pytest.fixture(scope="module")
def routes() -> _Routes:
    table = _Routes()
    assert "/no-such-path" not in table
    return table


def _settings_from(env: dict[str, str], argv: list[str] | None = None):
    """What `bluevla serve ARGV` would run with under `env` (the process environment cleared of BLUEVLA_*)."""
    from bluevla.service.cli import build_parser
    from bluevla.service.settings import settings_from_args

    args = build_parser().parse_args(["serve", *(argv or [])])
    clean = {k: v for k, v in os.environ.items() if not k.startswith("BLUEVLA_")}
    with mock.patch.dict(os.environ, clean | env, clear=True):
        return settings_from_args(args)


def _fields() -> set[str]:
    from bluevla.service.settings import Settings

    return set(Settings.model_fields)


def _stages() -> list[list[tuple[str, str]]]:
    stages: list[list[tuple[str, str]]] = []
    for word, args in dockerfile_instructions(DOCKERFILE):
        if word == "FROM":
            stages.append([])
        if stages:
            stages[-1].append((word, args))
    return stages


def _image_env(stage: list[tuple[str, str]]) -> dict[str, str]:
    pairs = [p for word, args in stage if word == "ENV" for p in exec_form(args)]
    return dict(p.split("=", 1) for p in pairs)


# ---- container ---------------------------------------------------------------------------------------------------

def test_dockerfile_is_multi_stage_cpu_torch_by_default() -> None:
    top = {args.split("=")[0]: args.split("=", 1)[1] for word, args in dockerfile_instructions(DOCKERFILE)[:1]
           if word == "ARG"}
    assert top == {"BASE_IMAGE": "python:3.11-slim-bookworm"}
    build, runtime = _stages()
    assert build[0] == ("FROM", "${BASE_IMAGE} AS build") and runtime[0] == ("FROM", "${BASE_IMAGE} AS runtime")
    build_args = dict(a.split("=", 1) for w, a in build if w == "ARG")
    import torch

    assert build_args["TORCH_VERSION"] == torch.__version__.split("+")[0] == "2.13.0"
    assert build_args["TORCH_INDEX_URL"].endswith("/whl/cpu")
    assert any(w == "COPY" and a.startswith("--from=build /opt/bluevla") for w, a in runtime)
    for word, args in build + runtime:
        if word == "COPY" and not args.startswith("--from"):
            for src in args.split()[:-1]:
                assert (REPO / src).exists(), f"COPY {src}: not in the repository"


def test_dockerfile_extras_exist_and_context_ignores_the_venv() -> None:
    import tomllib

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert "ray" in extras  # --build-arg EXTRAS="[ray]"
    ignored = (DEPLOY / "Dockerfile.dockerignore").read_text().split()
    assert ".venv" in ignored and ".git" in ignored


def test_image_runs_bluevla_serve_as_a_non_root_user(routes: _Routes) -> None:
    _, runtime = _stages()
    users = [a for w, a in runtime if w == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert any(w == "RUN" and "useradd" in a and "--uid 10001" in a and users[-1] in a for w, a in runtime)
    entry = exec_form(next(a for w, a in runtime if w == "ENTRYPOINT"))
    cmd = exec_form(next(a for w, a in runtime if w == "CMD"))
    assert entry[:2] == ["bluevla", "serve"]
    env = {k: v for k, v in _image_env(runtime).items() if k.startswith("BLUEVLA_")}
    assert {k.removeprefix("BLUEVLA_").lower() for k in env} <= _fields()
    settings = _settings_from(env, entry[2:] + cmd)  # the CLI accepts the entry command; env reaches Settings
    exposed = [int(a.split("/")[0]) for w, a in runtime if w == "EXPOSE"]
    assert exposed == [settings.port] and settings.host == "0.0.0.0" and settings.backbone == "drive"
    health = next(a for w, a in runtime if w == "HEALTHCHECK")
    assert "/healthz" in health and "/healthz" in routes
    assert any(w == "VOLUME" and "/models" in a for w, a in runtime)


def test_compose_runs_bluevla_and_prometheus_with_the_deploy_files() -> None:
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    bluevla, prom = compose["services"]["bluevla"], compose["services"]["prometheus"]
    context = (DEPLOY / bluevla["build"]["context"]).resolve()
    assert context == REPO and (context / bluevla["build"]["dockerfile"]) == DOCKERFILE
    published = {int(p.rsplit(":", 1)[1]) for p in bluevla["ports"]}
    _, runtime = _stages()
    port = int(_image_env(runtime)["BLUEVLA_PORT"])
    assert {port, 9090} <= published
    assert {k.removeprefix("BLUEVLA_").lower() for k in bluevla["environment"]} <= _fields()
    # Prometheus shares bluevla's network namespace, so prometheus.yml's 127.0.0.1 target is bluevla
    assert prom["network_mode"] == "service:bluevla"
    mounts = dict(v.split(":")[:2] for v in prom["volumes"] if v.startswith("./"))
    assert (DEPLOY / "prometheus") == (DEPLOY / next(k for k, v in mounts.items() if v == "/etc/prometheus")).resolve()
    assert "--config.file=/etc/prometheus/prometheus.yml" in prom["command"]
    scrape = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())["scrape_configs"]
    (job,) = [j for j in scrape if j["job_name"] == "bluevla"]
    assert job["static_configs"][0]["targets"] == [f"127.0.0.1:{port}"] and job["metrics_path"] == "/metrics"


# ---- Kubernetes --------------------------------------------------------------------------------------------------

def _k8s() -> list[dict]:
    docs = []
    for path in sorted((DEPLOY / "k8s").glob("*.yaml")):
        docs += [d for d in yaml.safe_load_all(path.read_text()) if d]
    return docs


def test_kustomization_lists_existing_manifests() -> None:
    kust = yaml.safe_load((DEPLOY / "k8s" / "kustomization.yaml").read_text())
    assert kust["resources"] and all((DEPLOY / "k8s" / r).is_file() for r in kust["resources"])


@pytest.mark.parametrize("name", ["bluevla", "bluevla-gpu"])
def test_deployment_probes_ports_and_scrape_annotations_match_the_service(name: str, routes: _Routes) -> None:
    (dep,) = [d for d in _k8s() if d["kind"] == "Deployment" and d["metadata"]["name"] == name]
    template = dep["spec"]["template"]
    assert dep["spec"]["selector"]["matchLabels"].items() <= template["metadata"]["labels"].items()
    (container,) = template["spec"]["containers"]
    env = {e["name"]: e["value"] for e in container["env"]}
    assert {k.removeprefix("BLUEVLA_").lower() for k in env if k.startswith("BLUEVLA_")} <= _fields()
    settings = _settings_from({k: v for k, v in env.items() if k.startswith("BLUEVLA_")})
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert ports == {"http": settings.port} and settings.port == 8000 and settings.host == "0.0.0.0"
    probes = {kind: container[kind]["httpGet"] for kind in ("startupProbe", "livenessProbe", "readinessProbe")}
    assert probes["livenessProbe"]["path"] == "/healthz" and probes["readinessProbe"]["path"] == "/readyz"
    for probe in probes.values():
        assert probe["path"] in routes and ports[probe["port"]] == settings.port
    notes = template["metadata"]["annotations"]
    assert notes["prometheus.io/scrape"] == "true" and int(notes["prometheus.io/port"]) == settings.port
    assert notes["prometheus.io/path"] == "/metrics" and "/metrics" in routes
    assert template["spec"]["securityContext"]["runAsNonRoot"] is True
    assert template["spec"]["securityContext"]["runAsUser"] == 10001  # the image's user
    resources = container["resources"]
    assert "cpu" in resources["requests"] and "memory" in resources["requests"]
    gpus = resources["limits"].get("nvidia.com/gpu")
    assert (gpus == 1) if name.endswith("gpu") else gpus is None


@pytest.mark.parametrize("name", ["bluevla", "bluevla-gpu"])
def test_deployment_is_hardened_and_its_grace_period_covers_the_drain(name: str) -> None:
    (dep,) = [d for d in _k8s() if d["kind"] == "Deployment" and d["metadata"]["name"] == name]
    pod = dep["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert pod["automountServiceAccountToken"] is False
    assert pod["securityContext"]["seccompProfile"] == {"type": "RuntimeDefault"}
    ctx = container["securityContext"]
    assert ctx["readOnlyRootFilesystem"] is True and ctx["allowPrivilegeEscalation"] is False
    assert ctx["capabilities"]["drop"] == ["ALL"]
    mounts = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    assert "emptyDir" in volumes[mounts["/tmp"]]  # the one writable path
    env = {e["name"]: e["value"] for e in container["env"] if e["name"].startswith("BLUEVLA_")}
    settings = _settings_from(env)
    assert pod["terminationGracePeriodSeconds"] >= settings.drain_timeout_s + 10


def test_network_policy_admits_only_the_service_port_and_no_egress() -> None:
    docs = _k8s()
    (policy,) = [d for d in docs if d["kind"] == "NetworkPolicy"]
    (svc,) = [d for d in docs if d["kind"] == "Service"]
    assert policy["spec"]["podSelector"]["matchLabels"].items() <= svc["spec"]["selector"].items()
    assert set(policy["spec"]["policyTypes"]) == {"Ingress", "Egress"} and policy["spec"]["egress"] == []
    ports = [p["port"] for rule in policy["spec"]["ingress"] for p in rule["ports"]]
    assert ports == [p["port"] for p in svc["spec"]["ports"]]
    kust = yaml.safe_load((DEPLOY / "k8s" / "kustomization.yaml").read_text())
    assert "networkpolicy.yaml" in kust["resources"]


def test_compose_runs_read_only_without_capabilities_and_waits_for_the_drain() -> None:
    service = yaml.safe_load((DEPLOY / "compose.yaml").read_text())["services"]["bluevla"]
    assert service["read_only"] is True and service["cap_drop"] == ["ALL"] and "/tmp" in service["tmpfs"]
    assert "no-new-privileges:true" in service["security_opt"]
    from bluevla.service.settings import Settings

    assert int(service["stop_grace_period"].removesuffix("s")) >= Settings().drain_timeout_s + 10


def test_ray_replica_metrics_bind_loopback_unless_told() -> None:
    import inspect

    pytest.importorskip("ray", reason="the ray extra is not installed")
    from deploy.ray_serve import build_app

    assert inspect.signature(build_app).parameters["metrics_host"].default == "127.0.0.1"
    assert '"0.0.0.0"' not in (DEPLOY / "ray_serve.py").read_text()


def test_service_and_servicemonitor_reach_the_pods() -> None:
    docs = _k8s()
    (svc,) = [d for d in docs if d["kind"] == "Service"]
    (monitor,) = [d for d in docs if d["kind"] == "ServiceMonitor"]
    for dep in (d for d in docs if d["kind"] == "Deployment"):
        labels = dep["spec"]["template"]["metadata"]["labels"]
        assert svc["spec"]["selector"].items() <= labels.items(), dep["metadata"]["name"]
        names = {p["name"] for c in dep["spec"]["template"]["spec"]["containers"] for p in c["ports"]}
        assert all(p["targetPort"] in names for p in svc["spec"]["ports"])
    assert monitor["spec"]["selector"]["matchLabels"].items() <= svc["metadata"]["labels"].items()
    svc_ports = {p["name"]: p["port"] for p in svc["spec"]["ports"]}
    assert svc_ports == {"http": 8000}
    assert all(e["port"] in svc_ports and e["path"] == "/metrics" for e in monitor["spec"]["endpoints"])


# ---- Ray Serve config --------------------------------------------------------------------------------------------

def test_serve_yaml_points_at_the_deployment_with_valid_settings() -> None:
    from bluevla.service.settings import Settings

    config = yaml.safe_load((DEPLOY / "ray" / "serve.yaml").read_text())
    (app,) = config["applications"]
    module, attr = app["import_path"].split(":")
    source = REPO / Path(*module.split(".")).with_suffix(".py")
    tree = ast.parse(source.read_text())
    defined = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    assert attr in defined, f"{app['import_path']}: no {attr} in {source}"
    args = dict(app["args"])
    args.pop("metrics_port", None)
    Settings(**args)  # the application's args are valid settings
    (deployment,) = app["deployments"]
    assert deployment["name"] == "bluevla" and '@serve.deployment(\n    name="bluevla"' in source.read_text()
    assert deployment["num_replicas"] >= 1 or "autoscaling_config" in deployment
    assert deployment["max_ongoing_requests"] >= 1 and deployment["max_queued_requests"] >= 1
    assert config["http_options"]["port"] == Settings().port
