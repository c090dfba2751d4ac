"""Feature recording: round trip, sharding, crash safety (half-written shards ignored), threads."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from bluevla.models.features import FeatureRecorder, read_features


def _meta(i: int) -> dict:
    return {
        "route_id": f"r{i % 3}",
        "seed": i % 2,
        "frame": i,
        "x": 1.5 * i,
        "y": -0.5 * i,
        "yaw": 0.01 * i,
        "speed": np.float32(2.0 + i),  # numpy scalars are accepted
        "acceleration": 0.1 * i,
        "mode": "gate",
        "gate_prob": i / 10.0,
        "language": i % 4 == 0,
        "branch": "language" if i % 4 == 0 else "direct",
        "request_id": f"req-{i}",
    }


def test_round_trip_across_shards(tmp_path):
    rng = np.random.default_rng(0)
    hidden = rng.standard_normal((10, 16)).astype(np.float32)
    with FeatureRecorder(tmp_path, shard_rows=4) as recorder:
        for i in range(10):
            recorder.write(hidden[i], _meta(i))
    shards = sorted(p.name for p in tmp_path.iterdir())
    assert len(shards) == 3 and all(name.endswith(".parquet") for name in shards)  # 4 + 4 + 2 rows

    table = read_features(tmp_path)
    assert len(table) == 10
    np.testing.assert_array_equal(table.hidden, hidden)
    assert table.hidden.dtype == np.float32
    np.testing.assert_array_equal(table.columns["frame"], np.arange(10))
    assert list(table.columns["route_id"][:4]) == ["r0", "r1", "r2", "r0"]
    np.testing.assert_allclose(table.columns["speed"], 2.0 + np.arange(10))
    assert table.columns["language"].dtype == bool and table.columns["language"].sum() == 3
    assert np.all(np.isfinite(table.columns["time"]))  # filled in when the row did not give it
    assert np.all(np.isnan(table.columns["steer"]))  # never given: NaN, not 0


def test_missing_values_read_back_as_sentinels(tmp_path):
    with FeatureRecorder(tmp_path) as recorder:
        recorder.write(np.zeros(4, np.float32), {"mode": "direct", "gate_prob": 0.2})
    table = read_features(tmp_path)
    assert table.columns["route_id"][0] == "" and table.columns["seed"][0] == -1
    assert np.isnan(table.columns["x"][0]) and table.columns["mode"][0] == "direct"


def test_half_written_shard_is_ignored(tmp_path):
    recorder = FeatureRecorder(tmp_path, shard_rows=2)
    for i in range(3):  # one finished shard + one buffered row (lost if the process dies now)
        recorder.write(np.full(8, i, np.float32), _meta(i))
    finished = next(tmp_path.glob("features-*.parquet"))
    # What a kill in the middle of a shard write leaves: a truncated temporary beside the finished shard.
    (tmp_path / f".{finished.name.replace('000000', '000001')}.tmp").write_bytes(finished.read_bytes()[:100])
    table = read_features(tmp_path)
    assert len(table) == 2
    np.testing.assert_array_equal(table.hidden[:, 0], [0, 1])


def test_bad_rows_are_refused(tmp_path):
    recorder = FeatureRecorder(tmp_path)
    recorder.write(np.zeros(8, np.float32), {})
    with pytest.raises(ValueError, match="hidden"):
        recorder.write(np.zeros(9, np.float32), {})
    with pytest.raises(ValueError, match="unknown keys"):
        recorder.write(np.zeros(8, np.float32), {"routeid": "typo"})
    recorder.close()
    with pytest.raises(ValueError, match="closed"):
        recorder.write(np.zeros(8, np.float32), {})
    with pytest.raises(FileNotFoundError):
        read_features(tmp_path / "absent")


def test_concurrent_writers_lose_nothing(tmp_path):
    recorder = FeatureRecorder(tmp_path, shard_rows=7)

    def writer(worker: int) -> None:
        for i in range(50):
            recorder.write(np.full(4, worker, np.float32), {"frame": i, "request_id": f"{worker}-{i}"})

    threads = [threading.Thread(target=writer, args=(w,)) for w in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    recorder.close()
    table = read_features(tmp_path)
    assert len(table) == 200 and len(set(table.columns["request_id"])) == 200
    for worker in range(4):  # each row's hidden state still belongs to its own metadata
        rows = np.char.startswith(table.columns["request_id"].astype(str), f"{worker}-")
        assert np.all(table.hidden[rows] == worker)


def test_rows_reach_disk_by_age_under_light_traffic(tmp_path, monkeypatch):
    import bluevla.models.features as F

    clock = [1000.0]
    monkeypatch.setattr(F.time, "monotonic", lambda: clock[0])
    rec = F.FeatureRecorder(tmp_path, shard_rows=256, max_age_s=10.0)
    rec.write(np.ones(8, np.float32), {"frame": 0})
    clock[0] += 5.0
    rec.write(np.ones(8, np.float32), {"frame": 1})
    assert rec.rows_written == 0  # younger than 10 s: still buffered
    clock[0] += 5.0
    rec.write(np.ones(8, np.float32), {"frame": 2})
    assert rec.rows_written == 3  # the oldest row turned 10 s: a short shard is written
    assert list(F.read_features(tmp_path).columns["frame"]) == [0, 1, 2]
    rec.write(np.ones(8, np.float32), {"frame": 3})
    assert rec.rows_written == 3  # the age clock restarted with the new shard
    rec.close()
