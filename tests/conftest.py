"""Shared fixtures. Tests build small real models themselves; released artifacts come from ../shared."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing in the suite may reach a model hub
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("BLUEVLA_SHARED", REPO.parent / "shared"))


LANES = ("unit", "service", "e2e")  # tests/<lane>/…: the folder is the marker (`pytest -m unit`)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        lane = Path(item.fspath).relative_to(REPO / "tests").parts[0]
        if lane in LANES:
            item.add_marker(getattr(pytest.mark, lane))
    if os.environ.get("PYTEST_XDIST_WORKER"):
        _refuse_shared_node_ids(items)


def _refuse_shared_node_ids(items: list[pytest.Item]) -> None:
    """Under pytest-xdist, tests that share a node id (schemathesis's operations) would run one of them, silently."""
    counts = Counter(item.nodeid for item in items)
    shared = sorted(nodeid for nodeid, k in counts.items() if k > 1)
    if shared:
        raise pytest.UsageError(f"{shared[0]}: {counts[shared[0]]} tests share this node id and pytest-xdist would "
                                "run only one of them; run its file without -n (make test does)")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data: the released BLUE gate, a Bench2Drive result file, routes, ability lists."""
    data = SHARED / "data"
    if not data.is_dir():
        pytest.skip(f"released artifacts not found at {data} (set BLUEVLA_SHARED to the shared/ folder)")
    return data


@pytest.fixture(scope="session")
def tiny_policy():
    """The embedded default policy (tiny backbone, default gate), built once per test session."""
    from bluevla.models import load_policy

    return load_policy(backbone="tiny")
