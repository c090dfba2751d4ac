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
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) in (
                "import_module",):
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


def _loaded_modules_after(names: list[str]) -> set[str]:
    """Every module in sys.modules after importing `names` in a fresh interpreter."""
    code = (
        "import importlib, json, sys\n"
        f"for name in {names!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def _loaded_after_importing(names: list[str]) -> set[str]:
    """Top-level package names loaded after importing `names`."""
    return {m.split(".")[0] for m in _loaded_modules_after(names)}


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


# --- the import graph between bluevla's own modules -------------------------------------------------------------

PACKAGE_DIRS = {"bluevla.models": "models", "bluevla.service": "service", "bluevla.clients": "clients"}


def module_files() -> dict[str, Path]:
    """bluevla module name → source file, for every module of the three packages."""
    out = {}
    for package, folder in PACKAGE_DIRS.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            parts = path.relative_to(REPO / folder).with_suffix("").parts
            name = ".".join((package, *parts)).removesuffix(".__init__")
            out[name] = path
    return out


def bluevla_imports(path: Path, known: set[str]) -> set[str]:
    """The bluevla modules `path` imports anywhere (a `from X import name` counts X.name when that is a module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("bluevla."))
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("bluevla"):
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in known)
    return found & known


def layer(name: str) -> str:
    if name.startswith("bluevla.models.toolkit"):
        return "toolkit"
    return name.split(".")[1]  # models | service | clients


# who may import whom: the service sits above the model core and the clients; the toolkit above the core
ALLOWED = {
    "clients": {"clients"},
    "models": {"models", "clients"},
    "toolkit": {"toolkit", "models", "clients"},
    "service": {"service", "models", "clients"},
}


def test_layers_import_only_downwards_and_the_graph_has_no_cycles():
    files = module_files()
    graph = {name: bluevla_imports(path, set(files)) for name, path in files.items()}
    wrong = {f"{a} → {b}" for a, deps in graph.items() for b in deps if layer(b) not in ALLOWED[layer(a)]}
    assert wrong == set()
    # cycles between modules (a package importing its own submodules lazily is not a cycle worth naming)
    edges = {a: {b for b in deps if not a.startswith(b + ".") and not b.startswith(a + ".")}
             for a, deps in graph.items()}
    state: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in edges[node]:
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " → ".join([*stack[stack.index(nxt):], nxt]))
            if nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for name in edges:
        if name not in state:
            visit(name, [name])


def test_serving_loads_no_toolkit_no_exporter():
    """The service and the policy (default gate included) need nothing from the offline toolkit, and no ONNX
    exporter (transformers itself imports parts of torch.onnx, so that name is not checked)."""
    loaded = _loaded_modules_after(["bluevla.service.app", "bluevla.models.policy", "bluevla.models.default_gate",
                                    "bluevla.models.reference", "bluevla.models.recording"])
    assert not any(m.startswith("bluevla.models.toolkit") for m in loaded)
    assert not any(m.startswith("onnxscript") for m in loaded)
    assert "bluevla.models.gate_mlp" in loaded  # the default gate's ONNX graph is written directly

