"""The base install is the light client: a wheel of this tree, installed into a fresh virtual environment with its
own dependencies only, adds exactly one import name (`bluevla`), pulls no torch, and its client library drives a
real `bluevla serve` (started from the full environment) over HTTP and WebSocket."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from serve_support import serve_process

REPO = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "transformers", "onnxruntime", "fastapi", "uvicorn", "starlette", "prometheus_client")

CLIENT_SCRIPT = f"HEAVY = {HEAVY!r}\n" + r"""
import importlib.util, json, sys
import numpy as np
from bluevla.clients.http_client import HttpPolicy
from bluevla.clients.ws_client import WebsocketPolicy

url = sys.argv[1]
obs = {"image": np.zeros((512, 1024, 3), np.uint8), "speed": 4.0,
       "target_points": np.array([[5.0, 0.0], [10.0, 0.0]], np.float32), "mode": "direct"}
with HttpPolicy(url) as http:
    a = http.infer(obs)
with WebsocketPolicy(url) as ws:
    b = ws.infer(obs)
print(json.dumps({
    "http_route": np.asarray(a["route"]).shape, "ws_route": np.asarray(b["route"]).shape,
    "same": bool(np.allclose(a["route"], b["route"], atol=1e-5)), "branch": [a["branch"], b["branch"]],
    "heavy_loaded": sorted(m for m in sys.modules if m.split(".")[0] in HEAVY),
    "heavy_installed": sorted(m for m in HEAVY if importlib.util.find_spec(m) is not None),
}))
"""


@pytest.fixture(scope="module")
def base_env(tmp_path_factory):
    """A fresh venv with the wheel of this tree and the base dependencies (from the package index)."""
    tmp = tmp_path_factory.mktemp("base-install")
    source = tmp / "source"  # a clean copy: a build/ folder in the checkout could carry deleted modules along
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, source / name)
    for name in ("models", "service", "clients"):
        shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    wheels = tmp / "wheels"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(wheels), str(source)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    (wheel,) = wheels.glob("bluevla-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    installed = subprocess.run([str(python), "-m", "pip", "install", "-q", str(wheel)], capture_output=True,
                               text=True, timeout=600)
    if installed.returncode != 0 and "Could not find a version" in installed.stderr:
        pytest.skip(f"the package index is not reachable for the base dependencies: {installed.stderr[-300:]}")
    assert installed.returncode == 0, installed.stderr
    return wheel, python


def test_the_wheel_adds_one_import_name(base_env):
    wheel, _ = base_env
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        top_level = z.read(next(n for n in names if n.endswith(".dist-info/top_level.txt"))).decode().split()
        requires = [line for line in z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
                    .splitlines() if line.startswith("Requires-Dist:") and "extra ==" not in line]
    roots = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert roots == {"bluevla"} and top_level == ["bluevla"]
    base = sorted(line.split()[1].split(">")[0].split("=")[0].split("<")[0] for line in requires)
    assert base == ["httpx", "msgpack", "numpy", "pydantic", "websockets"]


def test_base_install_has_no_torch_and_the_client_drives_a_real_server(base_env, tmp_path):
    _, python = base_env
    with serve_process(["serve", "--log-level", "warning"], tmp_path / "serve.log") as (base, _proc, _seen):
        out = subprocess.run([str(python), "-c", CLIENT_SCRIPT, base], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["heavy_installed"] == [] and report["heavy_loaded"] == []
    assert report["http_route"] == report["ws_route"] == [20, 2]
    assert report["same"] and report["branch"] == ["direct", "direct"]


def test_base_install_says_which_extra_a_command_needs(base_env):
    _, python = base_env
    cli = python.with_name("bluevla")
    out = subprocess.run([str(cli), "serve", "--port", "0"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "pip install 'bluevla[serve]'" in out.stderr, out.stderr
