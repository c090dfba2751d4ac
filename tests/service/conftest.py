"""One in-process app over the real tiny policy, shared by the service tests (counters are compared as deltas)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from bluevla.service.app import create_app
from bluevla.service.settings import Settings

from serve_support import LIMIT_BYTES, camera_frame, wait_ready


@pytest.fixture(scope="session")
def frame():
    return camera_frame(0)


@pytest.fixture(scope="session")
def client(tiny_policy):
    app = create_app(Settings(max_body_bytes=LIMIT_BYTES), tiny_policy)
    with TestClient(app) as c:
        wait_ready(c)
        yield c
