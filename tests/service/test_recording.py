"""Feature recording: --record DIR writes each served frame's gate input and metadata (all, or opt-in frames)."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient

from bluevla.clients import protocol as P
from bluevla.models.features import read_features
from bluevla.service.app import create_app
from bluevla.service.settings import Settings

from serve_support import MSGPACK, msgpack_body, wait_ready

EGO = {"x": 12.5, "y": -3.0, "yaw": 0.25, "speed": 4.0, "acceleration": -0.5, "steer": 0.1,
       "acceleration_xyz": [-0.5, 1.2, 0.0]}


def _serve(settings, policy, bodies):
    with TestClient(create_app(settings, policy)) as c:
        wait_ready(c)
        replies = [c.post("/v1/act", content=body, headers=MSGPACK) for body in bodies]
        info = c.get("/v1/info").json()
    assert all(r.status_code == 200 for r in replies), [r.text for r in replies]
    return [P.unpackb(r.content) for r in replies], info  # the lifespan has closed (flushed) the recorder


def test_every_served_frame_is_recorded_with_its_metadata(tmp_path, tiny_policy, frame):
    bodies = [msgpack_body(frame, "direct", route_id="r12", seed=3, frame=0, ego=EGO),
              msgpack_body(frame, "language", route_id="r12", seed=3, frame=1, ego=EGO),
              msgpack_body(frame, "gate")]
    replies, info = _serve(Settings(record=tmp_path), tiny_policy, bodies)
    assert info["service"]["frames_recorded"] == 3
    table = read_features(tmp_path)
    assert len(table) == 3 and table.hidden.shape == (3, tiny_policy.hidden_size)
    cols = table.columns
    assert list(cols["route_id"]) == ["r12", "r12", ""] and list(cols["frame"]) == [0, 1, -1]
    assert list(cols["seed"]) == [3, 3, -1] and list(cols["mode"]) == ["direct", "language", "gate"]
    assert list(cols["branch"]) == [r["branch"] for r in replies]
    assert list(cols["request_id"]) == [r["request_id"] for r in replies]
    np.testing.assert_allclose(cols["gate_prob"], [r["gate_prob"] for r in replies], atol=1e-6)
    assert (cols["x"][0], cols["yaw"][1], cols["acceleration"][0], cols["steer"][1]) == (12.5, 0.25, -0.5, 0.1)
    np.testing.assert_allclose(cols["acceleration_l2"][:2], 1.3)  # the 3-D acceleration's norm, as the gate sees
    assert cols["speed"][2] == 4.0 and np.isnan(cols["x"][2])  # no ego: the observation's speed, no pose
    np.testing.assert_allclose(table.hidden[0], table.hidden[1], atol=1e-5)  # same frame, same prefill


def test_opt_in_mode_records_only_frames_that_ask(tmp_path, tiny_policy, frame):
    bodies = [msgpack_body(frame, "direct", frame=0), msgpack_body(frame, "direct", frame=1, record=True)]
    _serve(Settings(record=tmp_path, record_mode="opt-in"), tiny_policy, bodies)
    assert list(read_features(tmp_path).columns["frame"]) == [1]
