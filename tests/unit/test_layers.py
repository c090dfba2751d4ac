"""Layer boundaries: clients/ stays light (no torch, onnxruntime, fastapi, transformers, starlette), and models/
never pulls in the web stack. Checked twice: statically over every module's imports (including imports inside
functions), and dynamically by importing every module in a fresh interpreter and looking at sys.modules."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CLIENTS_FORBIDDEN = {"torch", "onnxruntime", "fastapi", "transformers", "starlette"}
MODELS_FORBIDDEN = {"fastapi", "starlette", "uvicorn", "prometheus_client"}


def imported_roots(path: Path) -> set[str]:
    """Top-level package names a module imports anywhere (module level, functions, try blocks)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    roots: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module":
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                roots.add(node.args[0].value.split(".")[0])
    return roots


def modules(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


@pytest.mark.parametrize(("package", "forbidden"), [("clients", CLIENTS_FORBIDDEN), ("models", MODELS_FORBIDDEN)])
def test_no_forbidden_imports_in_source(package, forbidden):
    files = modules(package)
    assert files, f"no modules found under {package}/"
    offenders = {str(p.relative_to(REPO)): sorted(imported_roots(p) & forbidden) for p in files}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_ast_check_sees_imports_inside_functions(tmp_path):
    sneaky = tmp_path / "sneaky.py"
    sneaky.write_text("def f():\n    import torch.nn\n    from fastapi import FastAPI\n")
    assert {"torch", "fastapi"} <= imported_roots(sneaky)


def _loaded_after_importing(names: list[str]) -> set[str]:
    code = (
        "import importlib, json, sys\n"
        f"for name in {names!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_importing_every_clients_module_loads_no_heavy_stack():
    names = ["bluevla." + ".".join(p.relative_to(REPO).with_suffix("").parts) for p in modules("clients")]
    names = [n.removesuffix(".__init__") for n in names]
    loaded = _loaded_after_importing(names)
    assert "bluevla.clients.controller" in names and "bluevla.clients.loadtest.runner" in names
    assert loaded & CLIENTS_FORBIDDEN == set()


def test_importing_models_loads_no_web_stack():
    names = ["bluevla." + ".".join(p.relative_to(REPO).with_suffix("").parts) for p in modules("models")]
    names = [n.removesuffix(".__init__") for n in names]
    loaded = _loaded_after_importing(names)
    assert loaded & MODELS_FORBIDDEN == set()
