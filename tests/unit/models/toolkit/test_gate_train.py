"""Gate training on synthetic features with known labels: route-disjoint split, separation, seeding, export."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bluevla.models.features import FeatureRecorder
from bluevla.models.toolkit.gate_train import (
    TrainConfig,
    TrainingData,
    load_features_with_labels,
    split_routes,
    train_gate,
)
from bluevla.service.cli import main

D = 896


def clusters(n_routes: int = 40, frames: int = 20, shift: float = 0.08, seed: int = 0) -> TrainingData:
    """Two Gaussian clusters in 896-d, one per route label; half the routes positive (means ±shift per dim:
    centres 2·shift·√d ≈ 4.8 σ apart, so a linear direction separates them, but no single dimension does)."""
    rng = np.random.default_rng(seed)
    direction = rng.choice([-1.0, 1.0], D)
    hidden, label, route = [], [], []
    for r in range(n_routes):
        y = float(r % 2)
        hidden.append(rng.standard_normal((frames, D)) + (2 * y - 1) * shift * direction)
        label += [y] * frames
        route += [f"route_{r:03d}"] * frames
    return TrainingData(np.concatenate(hidden).astype(np.float32), np.asarray(label, np.float32), np.asarray(route))


FAST = TrainConfig(epochs=15, batch_size=128, val_fraction=0.25, seed=0)


def test_split_is_route_disjoint_and_stratified():
    data = clusters()
    train, val = split_routes(data.route_id, data.label, 0.25, seed=0)
    assert not set(train) & set(val) and len(train) + len(val) == 40 and len(val) == 10
    val_labels = {data.label[data.route_id == r][0] for r in val}
    assert val_labels == {0.0, 1.0}
    assert split_routes(data.route_id, data.label, 0.25, seed=0) == (train, val)
    assert split_routes(data.route_id, data.label, 0.0, seed=0)[1] == []


def test_small_split_keeps_both_classes_in_training():
    # 1 positive and 5 negative routes: the positive one stays in training, 1 of 5 negatives is held out
    route = np.repeat([f"r{i}" for i in range(6)], 3)
    label = np.repeat([1.0, 0, 0, 0, 0, 0], 3).astype(np.float32)
    train, val = split_routes(route, label, 0.2, seed=0)
    assert "r0" in train and len(val) == 1 and val[0] != "r0"
    with pytest.raises(ValueError, match="1 positive and 1 negative routes.*--val-fraction 0"):
        split_routes(np.array(["a", "b"]), np.array([1.0, 0.0], np.float32), 0.5, seed=0)


def test_release_recipe_is_the_default():
    config = TrainConfig()
    assert config.val_fraction == 0.0 and config.epochs == 100 and config.batch_size == 512
    data = clusters(n_routes=6, frames=4)
    result, threshold = train_gate(data, TrainConfig(epochs=2, batch_size=8), progress=False)
    assert threshold == 0.66 and result.val_routes == [] and result.val_metrics is None
    assert len(result.train_routes) == 6 and result.train_metrics["n"] == 24  # every frame trained on
    assert len(result.losses) == 2  # the last epoch's model, no selection


def test_single_class_training_data_is_refused():
    data = clusters(n_routes=4, frames=3)
    ones = TrainingData(data.hidden, np.ones_like(data.label), data.route_id)
    with pytest.raises(ValueError, match=r"training data: all 12 frames are labelled 1 \(language helps\)"):
        train_gate(ones, TrainConfig(epochs=1), progress=False)
    zeros = TrainingData(data.hidden, np.zeros_like(data.label), data.route_id)
    with pytest.raises(ValueError, match="labelled 0"):
        train_gate(zeros, TrainConfig(epochs=1), progress=False)


@pytest.fixture(scope="module")
def trained():
    return train_gate(clusters(), FAST, progress=False)


def test_training_separates_clusters_on_held_out_routes(trained):
    result, threshold = trained
    assert threshold == 0.66
    assert result.val_metrics["auc"] > 0.9
    assert result.val_metrics["n"] == 10 * 20 and not set(result.val_routes) & set(result.train_routes)
    assert result.losses[-1] < result.losses[0]
    # a gate from shuffled labels does not separate held-out routes: the AUC above is not an artefact
    data = clusters()
    shuffled = TrainingData(data.hidden, np.random.default_rng(5).permutation(data.label), data.route_id)
    noise, _ = train_gate(shuffled, FAST, progress=False)
    assert noise.val_metrics["auc"] < 0.8


def test_training_is_seeded():
    data = clusters(n_routes=8, frames=10)
    config = TrainConfig(epochs=3, batch_size=16, val_fraction=0.25, seed=4)
    a, _ = train_gate(data, config, progress=False)
    b, _ = train_gate(data, config, progress=False)
    assert a.losses == b.losses and np.array_equal(a.val_probs, b.val_probs)


def test_threshold_chosen_on_validation(trained):
    data = clusters()
    _, by_ratio = train_gate(data, FAST, progress=False, target_ratio=0.3)
    result, by_f1 = train_gate(data, FAST, progress=False, choose_threshold="f1")
    assert result.val_metrics["f1"] >= 0.9 and 0.0 < by_f1 < 1.0
    probs = trained[0].val_probs  # same seed, same data: the same model as the one the ratio was chosen on
    assert abs(np.mean(probs >= by_ratio) - 0.3) <= 1 / len(probs)
    with pytest.raises(ValueError, match="held-out routes"):
        train_gate(data, TrainConfig(epochs=1, val_fraction=0.0), progress=False, choose_threshold="f1")


def test_features_directory_with_route_labels(tmp_path):
    data = clusters(n_routes=6, frames=5)
    with FeatureRecorder(tmp_path, shard_rows=16) as recorder:
        for i, (h, r) in enumerate(zip(data.hidden, data.route_id)):
            recorder.write(h, {"route_id": str(r), "frame": i % 5})
    labels = {f"route_{r:03d}": r % 2 for r in range(5)}  # route_005 unlabelled: left out
    (tmp_path / "labels.json").write_text(json.dumps(labels))
    loaded = load_features_with_labels(tmp_path)
    assert len(loaded.label) == 25 and "route_005" not in set(loaded.route_id)  # random frames: nothing redundant
    np.testing.assert_array_equal(loaded.hidden, data.hidden[:25])
    np.testing.assert_array_equal(loaded.label, data.label[:25])


def test_features_directory_is_cleaned_like_the_manifest_path(tmp_path):
    """9 identical frames of one route and seed form one segment: max(2, ⌈9^0.5⌉) = 3 kept (frames 0, 4, 8), as
    labels.clean_redundant keeps them; another seed's frames are a segment of their own."""
    from bluevla.models.toolkit.labels import clean_redundant

    rng = np.random.default_rng(1)
    still, other = rng.standard_normal(D).astype(np.float32), rng.standard_normal(D).astype(np.float32)
    with FeatureRecorder(tmp_path) as recorder:
        for frame in reversed(range(9)):  # written out of order: cleaning follows the frame column
            recorder.write(still, {"route_id": "a", "seed": 0, "mode": "direct", "frame": frame})
        for frame in range(4):
            recorder.write(other, {"route_id": "a", "seed": 1, "mode": "direct", "frame": frame})
            recorder.write(rng.standard_normal(D).astype(np.float32),
                           {"route_id": "b", "seed": 0, "mode": "direct", "frame": frame})
    (tmp_path / "labels.json").write_text(json.dumps({"a": 1, "b": 0}))
    loaded = load_features_with_labels(tmp_path)
    assert len(clean_redundant(np.stack([still] * 9))) == 3
    assert (loaded.route_id == "a").sum() == 3 + 2 and (loaded.route_id == "b").sum() == 4
    kept_all = load_features_with_labels(tmp_path, cleaning_threshold=1.5)  # no pair that similar: all kept
    assert len(kept_all.label) == 9 + 4 + 4


def test_train_cli_writes_checked_gate_and_report(tmp_path):
    data = clusters()
    npz = tmp_path / "frames.npz"
    np.savez(npz, hidden=data.hidden, label=data.label, route_id=data.route_id)
    out, report_path = tmp_path / "gate.onnx", tmp_path / "train.json"
    argv = ["gate", "train", "--features", str(npz), "--out", str(out), "--epochs", "15", "--batch-size", "128",
            "--val-fraction", "0.25", "--json", str(report_path), "--no-progress"]
    assert main(argv) == 0
    report = json.loads(report_path.read_text())
    assert report["val"]["auc"] > 0.9 and report["config"]["weight_decay"] == 0.05 and report["threshold"] == 0.66
    from bluevla.models.gate import load_onnx_gate

    gate = load_onnx_gate(out)
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["source"]["type"] == "trained" and gate.sha256 == report["gate"]["sha256"]
    held_out = np.isin(data.route_id, report["val_routes"])
    from bluevla.models.toolkit.gate_metrics import roc_auc

    assert roc_auc(data.label[held_out], gate.probabilities(data.hidden[held_out])) == pytest.approx(
        report["val"]["auc"], abs=1e-6
    )
    np.savez(tmp_path / "bad.npz", hidden=data.hidden)
    assert main(["gate", "train", "--features", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "x.onnx")]) == 2
    np.savez(tmp_path / "ones.npz", hidden=data.hidden, label=np.ones_like(data.label), route_id=data.route_id)
    assert main(["gate", "train", "--features", str(tmp_path / "ones.npz"), "--out", str(tmp_path / "y.onnx"),
                 "--no-progress"]) == 2
    assert not (tmp_path / "y.onnx").exists()


def test_train_cli_from_outcome_manifest(tmp_path):
    """Recorded features + closed-loop outcomes → labels (bluevla.models.toolkit.labels) → gate: the labelled
    routes separate."""
    manifest = _helpful_routes_manifest(tmp_path)
    report_path = tmp_path / "report.json"
    assert main(["gate", "train", "--manifest", str(manifest), "--out", str(tmp_path / "g.onnx"), "--epochs", "15",
                 "--batch-size", "128", "--val-fraction", "0.34", "--json", str(report_path), "--no-progress"]) == 0
    report = json.loads(report_path.read_text())
    assert report["val"]["positives"] > 0 and report["val"]["auc"] > 0.9


def _helpful_routes_manifest(tmp_path):
    """12 routes × 2 seeds × 2 modes: language succeeds on the even routes where direct collides; the hidden
    states carry the route's kind along one direction, as a backbone's would."""
    from outcome_builders import record, write_manifest, write_results

    rng = np.random.default_rng(0)
    direction = rng.choice([-1.0, 1.0], D)
    helpful = {r for r in range(12) if r % 2 == 0}
    runs = []
    for mode in ("language", "direct"):
        for seed in (0, 1):
            records, folder = [], tmp_path / f"features_{mode}_{seed}"
            with FeatureRecorder(folder) as recorder:
                for r in range(12):
                    records.append(record(f"RouteScenario_{r}_rep0", success=mode == "language" or r not in helpful))
                    for frame in range(15):
                        h = rng.standard_normal(D) + (0.08 if r in helpful else -0.08) * direction
                        recorder.write(h.astype(np.float32), {
                            "route_id": f"RouteScenario_{r}_rep0", "seed": seed, "frame": frame, "mode": mode,
                            "x": 0.7 * frame, "y": -2.5, "yaw": 0.0, "speed": 5.0, "acceleration": 0.0})
            write_results(tmp_path / f"{mode}_{seed}.json", records)
            runs.append({"mode": mode, "seed": seed, "results": f"{mode}_{seed}.json", "features": folder.name})
    return write_manifest(tmp_path / "manifest.json", runs)


def test_label_parameters_reach_the_labels_and_bad_ones_are_named(tmp_path, capsys):
    from bluevla.models.toolkit.gate_train import load_manifest_dataset
    from bluevla.models.toolkit.label_sensitivity import parse_label_overrides

    manifest = _helpful_routes_manifest(tmp_path)
    mixed = load_manifest_dataset(manifest)
    route_only = load_manifest_dataset(manifest, label_overrides=parse_label_overrides(["granularities=route"]))
    assert len(route_only.label) * 2 == len(mixed.label)  # mixing doubles every kept frame
    assert parse_label_overrides(["dilate-cells=2", "region_threshold=0.3"]) == {"dilate_cells": 2,
                                                                                "region_threshold": 0.3}
    for bad, named in (["cell_size=3"], "cell_size_m"), (["dilate_cells=1.5"], "integer"), (["granularities=x"],
                                                                                              "granularities"):
        with pytest.raises(ValueError, match=named):
            parse_label_overrides(bad)
    argv = ["gate", "train", "--features", str(tmp_path / "features_direct_0"), "--label", "max_regions=2",
            "--out", str(tmp_path / "g.onnx")]
    assert main(argv) == 2 and "--manifest only" in capsys.readouterr().err


def test_sensitivity_retrains_per_variant_and_compares_on_the_same_frames(tmp_path):
    from bluevla.models.toolkit.gate_train import TrainConfig
    from bluevla.models.toolkit.label_sensitivity import markdown, sensitivity

    manifest = _helpful_routes_manifest(tmp_path)
    report = sensitivity(manifest, variations={"granularities": (("route",),), "tau": (1.0,)},
                         train_config=TrainConfig(epochs=15, batch_size=128))
    default, route_only, strict = report["rows"]
    assert default["parameter"] == "default" and default["agreement"] == 1.0 and default["rank_correlation"] == 1.0
    assert default["auc_default_labels"] > 0.9 and report["fixed_frames"] > 0
    assert route_only["status"] == "trained" and route_only["rows"] * 2 == default["rows"]
    assert 0.5 < route_only["agreement"] <= 1.0
    # tau 1.0: no route can gain more than that from language, so every label is 0 and no gate can be trained
    assert strict["positive_rows"] == 0 and strict["status"].startswith("not trained")
    assert "| granularities | route |" in markdown(report)
    assert default["top_overlap"] == 1.0 and 0.0 <= route_only["top_overlap"] <= 1.0


def test_top_overlap_compares_the_frames_each_gate_ranks_highest():
    from bluevla.models.toolkit.label_sensitivity import top_overlap

    ref = np.arange(10.0)  # top 20 %: frames 9, 8
    assert top_overlap(ref[::-1].copy(), ref) == 0.0  # the reverse ranking shares none
    assert top_overlap(np.array([0, 1, 2, 3, 4, 5, 6, 7, 99, 8.0]), ref) == 1.0  # same two, other order
    assert top_overlap(np.array([0, 1, 2, 3, 4, 5, 6, 50, 99, 8.0]), ref) == 0.5
    assert top_overlap(np.zeros(2), np.zeros(2)) is None  # 20 % of 2 frames rounds to none


def test_sensitivity_cli_writes_json_and_markdown_and_names_a_bad_vary(tmp_path, capsys):
    manifest = _helpful_routes_manifest(tmp_path)
    out = tmp_path / "sens.json"
    assert main(["gate", "sensitivity", "--manifest", str(manifest), "--vary", "dilate_cells=0,2", "--epochs", "3",
                 "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert [(r["parameter"], r["value"]) for r in report["rows"]] == [("default", None), ("dilate_cells", 0),
                                                                      ("dilate_cells", 2)]
    assert out.with_suffix(".md").read_text().startswith("Label sensitivity")
    assert main(["gate", "sensitivity", "--manifest", str(manifest), "--vary", "dilate=1"]) == 2
    assert "dilate_cells" in capsys.readouterr().err  # the known keys are named
