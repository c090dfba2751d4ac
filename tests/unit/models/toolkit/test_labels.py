"""Labels: route labels over seeds, critical regions on the grid, redundancy cleaning, the mixed dataset."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bluevla.models.features import FeatureRecorder, FeatureTable
from bluevla.models.toolkit.label_regions import Track, find_critical_regions
from bluevla.models.toolkit.labels import (
    LabelConfig,
    RunData,
    build_dataset,
    build_labeled,
    clean_redundant,
    label_runs,
    route_labels,
)
from bluevla.models.toolkit.outcomes import RouteOutcome

from outcome_builders import record, write_manifest, write_results

NO_LOCATION = {"scenario_timeouts": ["Agent timed out a scenario"]}  # a failure that locates nothing


def _outcome(key: str, success: bool) -> RouteOutcome:
    return RouteOutcome(f"RouteScenario_{key}_rep0", key, "Accident_1", "Completed",
                        {} if success else {"scenario_timeouts": ("Agent timed out a scenario",)}, 100.0, 1.0, 100.0)


def test_route_labels_over_seeds():
    plan = {"a": ([1, 1, 1], [0, 0, 0]), "b": ([1, 1, 0], [1, 0, 1]), "c": ([1, 0, 0], [0, 0, 0]),
            "d": ([0, 0, 0], [1, 1, 1])}
    runs = []
    for seed in range(3):
        runs.append(RunData("language", seed, tuple(_outcome(k, bool(v[0][seed])) for k, v in plan.items())
                            + (_outcome("e", True),)))
        runs.append(RunData("direct", seed, tuple(_outcome(k, bool(v[1][seed])) for k, v in plan.items())))
    runs.append(RunData("gate", 0, tuple(_outcome(k, False) for k in plan)))  # not a mode of the label
    labels, unlabeled = route_labels(runs, tau=0.10)
    assert {k: v["label"] for k, v in labels.items()} == {"a": 1, "b": 0, "c": 1, "d": 0}
    assert labels["c"]["delta"] == pytest.approx(1 / 3) and labels["a"]["n_direct"] == 3
    assert unlabeled == {"e": "no direct-mode record"}
    # exactly τ is not above τ: 4/10 − 3/10 (floating point would make it 0.10000000000000003)
    ten = [RunData("language", s, (_outcome("x", s < 4),)) for s in range(10)]
    ten += [RunData("direct", s, (_outcome("x", s < 3),)) for s in range(10)]
    assert route_labels(ten, tau=0.10)[0]["x"]["label"] == 0


def test_cleaning_constant_segment_keeps_four_of_ten_evenly():
    kept = clean_redundant(np.ones((10, 8)))
    assert len(kept) == max(2, math.ceil(math.sqrt(10))) == 4
    assert kept.tolist() == [0, 3, 6, 9]


def test_cleaning_segments():
    assert clean_redundant(np.eye(5)).tolist() == [0, 1, 2, 3, 4]  # no similar neighbours: all kept
    a, b, c = np.eye(3)
    frames = np.stack([a, a, a, b, b, c])  # segments of 3, 2 and 1
    assert clean_redundant(frames).tolist() == [0, 2, 3, 4, 5]
    angles = 0.05 * np.arange(20)  # neighbours at cos 0.99875, ends 0.95 rad apart: still one chained segment
    kept = clean_redundant(np.stack([np.cos(angles), np.sin(angles)], axis=1))
    assert len(kept) == 5 and kept[0] == 0 and kept[-1] == 19
    assert clean_redundant(np.ones((1, 4))).tolist() == [0]


def _sweep(speed_at=None, yaw_at=None, mode="language"):
    """Points every metre over [0, 50)² (a raster sweep); speed 5 m/s, yaw 0, except where the callbacks say."""
    g = np.arange(50) + 0.5
    x, y = (a.ravel() for a in np.meshgrid(g, g, indexing="ij"))
    speed = np.full(x.shape, 5.0) if speed_at is None else speed_at(x, y)
    yaw = np.zeros(x.shape) if yaw_at is None else yaw_at(x, y)
    return Track(mode, x, y, yaw, speed, np.zeros(x.shape))


def _in_cell(x, y, ix, iy, size=5.0):
    return (x // size == ix) & (y // size == iy)


def test_injected_speed_difference_marks_its_cell():
    slow = _sweep(lambda x, y: np.where(_in_cell(x, y, 3, 7), 1.0, 5.0))
    regions = find_critical_regions([slow, _sweep(mode="direct")], {}, LabelConfig(dilate_cells=0))
    assert regions.mask.shape == (10, 10)
    assert np.argwhere(regions.mask).tolist() == [[3, 7]]
    assert regions.channels["speed"][3, 7] == 1.0 and regions.peaks == (0.25,)
    inside = regions.contains(np.array([17.0, 22.0, np.nan]), np.array([37.0, 37.0, 37.0]))
    assert inside.tolist() == [True, False, False]
    grown = find_critical_regions([slow, _sweep(mode="direct")], {}, LabelConfig(dilate_cells=1))
    assert sorted(map(tuple, np.argwhere(grown.mask))) == [(i, j) for i in (2, 3, 4) for j in (6, 7, 8)]


def test_heading_and_infraction_channels_and_region_count():
    turned = _sweep(yaw_at=lambda x, y: np.where(_in_cell(x, y, 1, 1), np.pi / 2, 0.0))
    regions = find_critical_regions([turned, _sweep(mode="direct")], {}, LabelConfig(dilate_cells=0))
    assert not regions.mask.any()  # heading alone (weight 0.5 of 4) scores 0.125, under the default 0.25
    regions = find_critical_regions([turned, _sweep(mode="direct")], {},
                                    LabelConfig(dilate_cells=0, region_threshold=0.1))
    assert np.argwhere(regions.mask).tolist() == [[1, 1]] and regions.peaks == (0.125,)
    assert regions.channels["heading"][1, 1] == 1.0
    # a direct-mode collision at (32, 12): the infraction kernel (σ 1 m) lands on cell (6, 2)
    cfg = LabelConfig(dilate_cells=0, infraction_sigma_m=1.0)
    crash = {"direct": [np.array([[32.0, 12.0]])], "language": [np.zeros((0, 2))]}
    regions = find_critical_regions([_sweep(), _sweep(mode="direct")], crash, cfg)
    assert np.argwhere(regions.mask).tolist() == [[6, 2]]
    # two speed spots (differences 4 and 2 m/s), only speed weighted: max_regions keeps the stronger one
    two = _sweep(lambda x, y: np.where(_in_cell(x, y, 2, 2), 1.0, np.where(_in_cell(x, y, 8, 8), 3.0, 5.0)))
    only_speed = dict(weight_acceleration=0, weight_heading=0, weight_spread=0, weight_infraction=0,
                      dilate_cells=0, region_threshold=0.4)
    both = find_critical_regions([two, _sweep(mode="direct")], {}, LabelConfig(**only_speed))
    assert np.argwhere(both.mask).tolist() == [[2, 2], [8, 8]] and both.peaks == (1.0, 0.5)
    one = find_critical_regions([two, _sweep(mode="direct")], {}, LabelConfig(**only_speed, max_regions=1))
    assert np.argwhere(one.mask).tolist() == [[2, 2]]


def _table(frames_by_route: dict[str, dict], seed: int, mode: str, rng: np.random.Generator, dim: int = 16):
    hidden, cols = [], {k: [] for k in ("route_id", "seed", "frame", "x", "y", "yaw", "speed", "acceleration",
                                        "mode", "gate_prob", "language")}
    for route, track in frames_by_route.items():
        n = len(track["x"])
        hidden.append(track.get("hidden", rng.standard_normal((n, dim))))
        cols["route_id"] += [route] * n
        cols["seed"] += [seed] * n
        cols["frame"] += list(range(n))
        for name in ("x", "y", "speed"):
            cols[name] += list(track[name])
        cols["yaw"] += [0.0] * n
        cols["acceleration"] += [0.0] * n
        cols["mode"] += [mode] * n
        cols["gate_prob"] += [0.5] * n
        cols["language"] += [False] * n
    return FeatureTable(hidden=np.concatenate(hidden).astype(np.float32),
                        columns={k: np.asarray(v) for k, v in cols.items()})


def _line(slow_language: bool, mode: str) -> dict:
    """100 frames along y = 2.5, x = 0.5 … 99.5; language slows to 0 m/s in x ∈ [50, 55) when asked."""
    x = np.arange(100) + 0.5
    speed = np.where((x >= 50) & (x < 55) & slow_language & (mode == "language"), 0.0, 5.0)
    return {"x": x, "y": np.full(100, 2.5), "speed": speed}


def test_label_runs_mixes_route_and_frame_labels():
    rng = np.random.default_rng(0)
    runs = []
    for seed in range(3):
        for mode in ("language", "direct"):
            outcomes = (_outcome("1", mode == "language"), _outcome("2", True))  # 1 helpful, 2 neutral
            frames = {"RouteScenario_1_rep0": _line(True, mode), "2": _line(False, mode)}  # spellings differ
            runs.append(RunData(mode, seed, outcomes, _table(frames, seed, mode, rng)))
    data, report = label_runs(runs)
    assert {k: v["label"] for k, v in report.route_labels.items()} == {"1": 1, "2": 0}
    assert data.hidden.shape == (2400, 16) and data.hidden.dtype == np.float32
    assert data.label.dtype == np.float32 and set(np.unique(data.granularity)) == {"route", "frame"}
    route_rows, frame_rows = data.granularity == "route", data.granularity == "frame"
    assert route_rows.sum() == frame_rows.sum() == 1200 and report.frames_kept == 1200
    assert data.label[route_rows & (data.route_id == "1")].tolist() == [1.0] * 600
    assert data.label[data.route_id == "2"].sum() == 0
    # frame labels: 1 only in the critical cell x ∈ [50, 55) grown by one cell: x ∈ [45, 60), 15 frames × 6 runs
    assert data.label[frame_rows & (data.route_id == "1")].sum() == 90
    assert report.critical_cells == {"1": 3, "2": 0}


def test_label_runs_cleans_and_skips_unlocated_positive_routes():
    rng = np.random.default_rng(1)
    runs = []
    for mode in ("language", "direct"):
        track = {"x": np.full(10, np.nan), "y": np.full(10, np.nan), "speed": np.full(10, 3.0),
                 "hidden": np.ones((10, 16))}  # 10 identical frames, no positions recorded
        runs.append(RunData(mode, 0, (_outcome("7", mode == "language"),), _table({"7": track}, 0, mode, rng)))
    data, report = label_runs(runs)
    assert report.frames_recorded == 20 and report.frames_kept == 8  # 4 of each run's 10
    assert set(data.granularity) == {"route"}  # y_r = 1 with no critical cell: no frame rows
    assert data.label.tolist() == [1.0] * 8


def test_label_config_validates():
    with pytest.raises(ValueError, match="weights"):
        LabelConfig(weight_speed=-1.0)
    with pytest.raises(ValueError, match="granularities"):
        LabelConfig(granularities=("segment",))
    with pytest.raises(ValueError, match="cell_size_m"):
        LabelConfig(cell_size_m=0)


def test_build_dataset_from_manifest_with_recorded_features(tmp_path):
    """Runs recorded into one shared folder are told apart by the seed and mode columns."""
    rng = np.random.default_rng(2)
    with FeatureRecorder(tmp_path / "features", shard_rows=64) as recorder:
        runs = []
        for seed in range(2):
            for mode in ("language", "direct"):
                name = f"{mode}{seed}.json"
                write_results(tmp_path / name, [
                    record("RouteScenario_1_rep0", success=mode == "language", infractions=None
                           if mode == "language" else NO_LOCATION),
                    record("RouteScenario_2_rep0"),
                ])
                runs.append({"mode": mode, "seed": seed, "results": name, "features": "features"})
                for route in ("RouteScenario_1_rep0", "RouteScenario_2_rep0"):
                    track = _line(route.endswith("1_rep0"), mode)
                    for i in range(100):
                        recorder.write(rng.standard_normal(16), {
                            "route_id": route, "seed": seed, "frame": i, "x": track["x"][i], "y": 2.5, "yaw": 0.0,
                            "speed": track["speed"][i], "acceleration": 0.0, "mode": mode})
    manifest = write_manifest(tmp_path / "manifest.json", runs)
    data = build_dataset(manifest)
    assert len(data) == 1600 and data.hidden.shape == (1600, 16)
    assert sorted(set(data.route_id)) == ["1", "2"]
    frame_rows = data.granularity == "frame"
    assert data.label[frame_rows].sum() == 15 * 4  # each run's route-1 frames in x ∈ [45, 60)
    _, report = build_labeled(manifest)
    assert report.rows == {"route": 800, "frame": 800}
