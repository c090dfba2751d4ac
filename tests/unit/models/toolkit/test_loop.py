"""bluevla loop's offline parts on fabricated episode folders: labels reproduced from the same recorded inputs,
interrupted attempts' rows dropped, the trainer's refusal reported, the composed baselines, the report, resume."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from bluevla.models.features import FeatureRecorder, read_features
from bluevla.models.toolkit.loop import LoopConfig, check_resume, train
from bluevla.models.toolkit.loop_baselines import (
    ComplexityParts,
    complexity_episodes,
    complexity_threshold,
    composite_scores,
    oracle_episodes,
    sweep_thresholds,
)
from bluevla.models.toolkit.loop_labels import label_collection, write_label_inputs
from bluevla.models.toolkit.loop_report import _svg, markdown, row
from bluevla.models.toolkit.loop_runs import Episode, EpisodeStats, is_complete, read_stats

from outcome_builders import record, write_results

FRAMES = 6
DIM = 16


def _write_episode(out: Path, ep: Episode, success: bool, *, started: float, language: bool) -> Path:
    """An episode folder as `bluevla sim` leaves it: results, steps, summary (last), started.json."""
    folder = ep.folder(out)
    folder.mkdir(parents=True)
    rid = f"RouteScenario_{ep.scenario}_{ep.route}"
    write_results(folder / "results.json", [record(rid, success=success)])
    steps = [{"frame": f, "language": language, "server_ms": 100.0 + f, "loop_ms": 150.0 + f} for f in range(FRAMES)]
    (folder / "steps.jsonl").write_text("".join(json.dumps(s) + "\n" for s in steps))
    (folder / "started.json").write_text(json.dumps({"time": started}))
    (folder / "summary.json").write_text(json.dumps({"scenario": ep.scenario, "seed": ep.seed,
                                                     "routes": [{"route_id": rid, "error": None}]}))
    return folder


def _collection(out: Path) -> list[tuple[Episode, Path]]:
    """2 routes × 2 seeds × {language, direct}: language succeeds on route 0 and fails on route 1, direct always
    fails, so route 0 is labelled 1 and route 1 is 0. Each frame is recorded once per attempt: an interrupted
    earlier attempt left rows before its episode's start, and one frame was recorded twice."""
    rng = np.random.default_rng(0)
    episodes = []
    with FeatureRecorder(out / "collect" / "features", shard_rows=7, max_age_s=None) as recorder:
        for mode in ("language", "direct"):
            for seed in (1000, 1001):
                for route in (0, 1):
                    ep = Episode("collect", mode, "highway", seed, route)
                    start = 1000.0 + 100 * len(episodes)
                    folder = _write_episode(out, ep, mode == "language" and route == 0, started=start,
                                            language=mode == "language")
                    episodes.append((ep, folder))
                    rid = f"RouteScenario_highway_{route}"
                    meta = {"route_id": rid, "seed": seed, "mode": mode}
                    for f in range(3):  # the interrupted attempt: before `start`, never labelled
                        recorder.write(np.full(DIM, 99.0, np.float32), meta | {"frame": f, "time": start - 10 + f})
                    for f in range(FRAMES):
                        recorder.write(rng.standard_normal(DIM).astype(np.float32),
                                       meta | {"frame": f, "time": start + f, "x": 5.0 * f, "y": 2.0 * route,
                                               "yaw": 0.0, "speed": 20.0 + f, "acceleration": 0.1 * f,
                                               "steer": 0.01 * f})
                    if (mode, seed, route) == ("direct", 1001, 1):  # the same frame twice: the last one counts
                        recorder.write(rng.standard_normal(DIM).astype(np.float32),
                                       meta | {"frame": 2, "time": start + 50, "x": 10.0, "y": 2.0, "yaw": 0.0,
                                               "speed": 22.0, "acceleration": 0.2, "steer": 0.02})
    return episodes


def test_labels_are_reproduced_from_the_same_recorded_inputs(tmp_path):
    episodes = _collection(tmp_path)
    results = []
    for copy in ("first", "second"):
        manifest = write_label_inputs(episodes, tmp_path / "collect" / "features", tmp_path / copy)
        frames, summary = label_collection(manifest, tau=0.10)
        results.append((frames, summary, (tmp_path / copy / "labels.json").read_text()))
    (f1, s1, text1), (f2, s2, text2) = results
    assert text1 == text2 and s1["labels_sha256"] == s2["labels_sha256"] and s1["hidden_sha256"] == s2["hidden_sha256"]
    assert np.array_equal(f1.label, f2.label) and np.array_equal(f1.hidden, f2.hidden)
    assert {k: v["label"] for k, v in s1["route_labels"].items()} == {"RouteScenario_highway_0": 1,
                                                                      "RouteScenario_highway_1": 0}
    assert 0 < s1["positive_rows"] < s1["n_rows"]
    table = read_features(tmp_path / "first" / "features")
    assert len(table) == 8 * FRAMES  # one row per frame of each episode: stale and repeated rows gone
    assert not (table.hidden == 99.0).all(axis=1).any()
    repeated = (table.columns["mode"] == "direct") & (table.columns["seed"] == 1001) & \
        (table.columns["route_id"] == "RouteScenario_highway_1") & (table.columns["frame"] == 2)
    assert table.columns["x"][repeated].tolist() == [10.0]  # the later of the two recordings
    manifest = json.loads((tmp_path / "first" / "manifest.json").read_text())
    assert sorted((r["mode"], r["seed"]) for r in manifest["runs"]) == [
        ("direct", 1000), ("direct", 1001), ("language", 1000), ("language", 1001)]


def test_lost_features_name_the_episode(tmp_path):
    episodes = _collection(tmp_path)
    ep, folder = episodes[0]
    (folder / "started.json").write_text(json.dumps({"time": 1e12}))  # every recorded row predates it
    with pytest.raises(ValueError, match=f"0 recorded frames for the {FRAMES} frames of {folder}"):
        write_label_inputs(episodes, tmp_path / "collect" / "features", tmp_path / "labels")


def test_training_reports_one_class_and_reuses_a_gate_trained_on_the_same_labels(tmp_path):
    episodes = _collection(tmp_path)
    frames, labels = label_collection(write_label_inputs(episodes, tmp_path / "collect" / "features",
                                                         tmp_path / "labels"), tau=0.10)
    cfg = LoopConfig(out=tmp_path, epochs=3)
    first = train(cfg, frames, labels)
    assert first["status"] == "trained" and not first["reused"] and (tmp_path / "gate" / "learned.onnx").is_file()
    again = train(cfg, frames, labels)
    assert again["reused"] and again["sha256"] == first["sha256"]

    one_class = type(frames)(frames.hidden, np.zeros_like(frames.label), frames.route_id, frames.granularity)
    refused = train(cfg, one_class, labels | {"labels_sha256": "other"})
    assert refused["status"] == "not trained" and "labelled 0 (direct suffices)" in refused["reason"]
    assert not (tmp_path / "gate" / "learned.onnx").exists()  # no stale gate left to serve


def _stats(route: str, seed: int, success: bool, ds: float, language: bool) -> EpisodeStats:
    return EpisodeStats(route, "highway", seed, success, ds, "Completed" if success else "Failed", 4,
                        4 if language else 0, [200.0 if language else 100.0] * 4, [250.0] * 4)


def test_route_oracle_and_complexity_gate_are_composed_from_the_always_mode_runs():
    lang = [_stats("a", 1, True, 100, True), _stats("a", 2, False, 40, True),
            _stats("b", 1, False, 10, True), _stats("b", 2, False, 10, True)]
    direct = [_stats("a", 1, False, 50, False), _stats("a", 2, False, 50, False),
              _stats("b", 1, False, 10, False), _stats("b", 2, False, 10, False)]
    episodes, chosen = oracle_episodes(lang, direct)
    assert chosen == {"a": "language", "b": "direct"}  # a: SR 0.5 vs 0; b: a tie goes to direct
    assert [(e.route_id, e.seed, e.language_frames) for e in episodes] == [("a", 1, 4), ("a", 2, 4), ("b", 1, 0),
                                                                            ("b", 2, 0)]
    scores = {("a", 1): 7, ("a", 2): 2, ("b", 1): 5, ("b", 2): 1}
    assert complexity_threshold([1, 2, 5, 7], 0.5) == 3.5  # half the episodes at or above it
    assert complexity_threshold([2, 2, 2], 0.0) > 2  # none above
    picked = complexity_episodes(lang, direct, scores, threshold=5)
    assert [(e.route_id, e.seed, bool(e.language_frames)) for e in picked] == [
        ("a", 1, True), ("a", 2, False), ("b", 1, True), ("b", 2, False)]
    r = row("route oracle", "oracle", episodes, composed=True)
    assert r["language_ratio"] == 0.5 and r["success_rate"] == 25.0 and r["model_ms_per_frame"] == 150.0
    assert r["loop_ms_per_tick"] == 250.0 and r["driving_score"] == pytest.approx(40.0)


def test_sweep_thresholds_hit_their_ratios_and_are_not_repeated():
    columns = {"speed": np.arange(10.0), "acceleration": np.zeros(10), "steer": -np.arange(10.0) / 100}
    sweep = sweep_thresholds(columns, (0.2, 0.5))
    assert [e["ratio"] for e in sweep["speed"]] == [0.2, 0.5]
    assert [e["ratio"] for e in sweep["steering"]] == [0.2, 0.5]  # |steer|
    assert len(sweep["acceleration"]) == 1  # all equal: one threshold serves every ratio it can
    assert list(sweep_thresholds(columns, (0.2,), ("steering",))) == ["steering"]  # --sweep-kinds


def test_report_lists_every_row_and_escapes_bars(tmp_path):
    rows = [row("always direct", "direct", [_stats("a", 1, True, 100, False)]),
            row("|accel| ≥ 0.3 m/s²", "acceleration", [_stats("a", 1, False, 20, True)], threshold=0.3),
            row("learned", "mlp", [], note="not trained: all 4 frames are labelled 0")]
    report = {"config": {"backbone": "drive", "scenarios": ["highway"], "routes": 1, "max_steps": 5,
                         "threshold": 0.66},
              "seeds": {"collection": [1000], "evaluation": [1001]}, "wall_s": 12.0, "rows": rows,
              "labels": {"n_rows": 4, "positive_rows": 0, "route_labels": {"a": {"label": 0}},
                         "labels_sha256": "ab" * 32},
              "training": {"status": "not trained", "reason": "all 4 frames are labelled 0"}, "plot": "report.png"}
    text = markdown(report)
    table = [line for line in text.splitlines() if line.startswith("| ")]
    assert len(table) == 2 + len(rows) and all(line.count(" | ") == 6 for line in table)
    assert "\\|accel\\|" in text and "**not trained**: all 4 frames are labelled 0" in text
    ET.fromstring(_svg(rows))  # the fallback plot is well-formed SVG
    assert "wall time 12 s." in text
    assert "wall time 12 s (40 s over the folder's 3 runs)." in markdown({**report, "wall_s_total": 40.0,
                                                                         "runs_of_folder": 3})
    report["sensitivity"] = {"fixed_frames": 50, "rows": [
        {"parameter": "default", "status": "trained", "agreement": 1.0, "ratio": 0.2},
        {"parameter": "dilate_cells", "value": 0, "status": "trained", "agreement": 0.94, "ratio": 0.18,
         "rank_correlation": 0.97},
        {"parameter": "max_regions", "value": 1, "status": "trained", "agreement": 0.88, "ratio": 0.12,
         "rank_correlation": 0.9},
        {"parameter": "tau", "value": 1.0, "status": "not trained: one class"}]}
    line = next(x for x in markdown(report).splitlines() if x.startswith("- label sensitivity"))
    assert "over 2 one-parameter variants" in line and "88.0–94.0 % of 50 frames" in line
    assert "max_regions = 1" in line and "0.120–0.180" in line and "≥ 0.900" in line


def test_config_keeps_seeds_held_out_and_resume_refuses_other_settings(tmp_path):
    cfg = LoopConfig(out=tmp_path, seeds=2, eval_seeds=3)
    assert cfg.collection_seeds == [1000, 1001] and cfg.evaluation_seeds == [1002, 1003, 1004]
    with pytest.raises(ValueError, match="--first-seed: must be >= 1000"):
        LoopConfig(out=tmp_path, first_seed=999)
    with pytest.raises(ValueError, match="--sweep-kinds: unknown kind 'jerk'"):
        LoopConfig(out=tmp_path, sweep_kinds=("speed", "jerk"))
    with pytest.raises(ValueError, match="--scenarios: unknown scenario 'moon'"):
        LoopConfig(out=tmp_path, scenarios=("moon",))
    check_resume(cfg)
    check_resume(cfg)  # the same settings resume
    with pytest.raises(ValueError, match="routes 4 there, 5 now"):
        check_resume(LoopConfig(out=tmp_path, seeds=2, eval_seeds=3, routes=5))
    # more held-out seeds grow the evaluation; fewer, or other collection seeds, are other settings
    check_resume(LoopConfig(out=tmp_path, seeds=2, eval_seeds=5))
    assert json.loads((tmp_path / "loop.json").read_text())["identity"]["evaluation_seeds"] == list(range(1002, 1007))
    with pytest.raises(ValueError, match="evaluation_seeds"):
        check_resume(LoopConfig(out=tmp_path, seeds=2, eval_seeds=4))
    with pytest.raises(ValueError, match="collection_seeds"):
        check_resume(LoopConfig(out=tmp_path, seeds=3, eval_seeds=6))


def test_an_episode_is_complete_only_when_its_summary_says_it_drove(tmp_path):
    folder = _write_episode(tmp_path, Episode("eval", "direct", "highway", 1001, 0), True, started=1.0,
                            language=False)
    assert is_complete(folder) and read_stats(folder).frames == FRAMES
    (folder / "summary.json").write_text(json.dumps({"routes": [{"error": "ServerUnavailable: gone"}]}))
    assert not is_complete(folder)
    (folder / "summary.json").unlink()
    assert not is_complete(folder)


def test_complexity_composite_standardises_each_part_over_the_collection():
    parts = {"c1": ComplexityParts(1, 0, 10, 0), "c2": ComplexityParts(3, 0, 20, 2),
             "e1": ComplexityParts(3, 0, 10, 1)}
    scores = composite_scores(parts, ["c1", "c2"])
    # over c1, c2: sub-scenarios mean 2 std 1, density mean 15 std 5, opposing mean 1 std 1; weather constant: 0
    assert scores == pytest.approx({"c1": -3.0, "c2": 3.0, "e1": 0.0})
    # a part in metres or in vehicles weighs the same once standardised: density × 10 changes nothing
    tenfold = {k: ComplexityParts(p.sub_scenarios, p.weather, 10 * p.density, p.opposing) for k, p in parts.items()}
    assert composite_scores(tenfold, ["c1", "c2"]) == pytest.approx(scores)
    assert set(composite_scores(parts, ["c1"]).values()) == {0.0}  # one reference episode: nothing to standardise


def test_findings_say_whether_the_learned_gate_beats_random_at_its_ratio_and_the_kinematic_gates():
    from bluevla.models.toolkit.loop_report import findings

    def ok(gate, kind, ds, ratio, **extra):
        return {"gate": gate, "kind": kind, "status": "ok", "driving_score": ds, "language_ratio": ratio, **extra}

    rows = [ok("random (rate 0.200)", "random", 60.0, 0.2, paired_with="learned (θ = 0.3)"),
            ok("random (rate 0.000)", "random", 50.0, 0.0, paired_with="learned (θ = 0.66)"),
            ok("speed ≥ 10", "speed", 55.0, 0.25), ok("‖accel‖ ≥ 2", "acceleration", 58.0, 0.25),
            ok("learned (θ = 0.66)", "mlp", 50.0, 0.0), ok("learned (θ = 0.3)", "mlp", 61.0, 0.21),
            {"gate": "learned x", "kind": "mlp", "status": "not run"}]
    never, beats = findings(rows)
    assert "does **not** beat 3 of the 3" in never and "took language on no frame" in never
    assert beats.endswith("it beats them all.") and "random at that ratio 60.0" in beats
    assert "kinematic gates 55.0–58.0" in beats
