"""`bluevla loop` end to end at the smallest scale that has two routes: the drive backbone served by real `bluevla
serve` processes, 2 highway routes, collection seed 1000, evaluation seed 1001, 3 agent steps per route.

Three steps of 3 agent steps all end as timeouts, so every route is labelled 0 and the trainer refuses one class:
the report must say so and still carry every other row. Run again, the loop resumes (starts no server) and
labels the same inputs identically. Then one collection outcome is rewritten (language succeeds on route 0, a
fabricated but well-formed result) and the resumed loop trains, serves and evaluates the learned gate, driving
only the configurations that are new."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from serve_support import BLUEVLA

pytest.importorskip("highway_env")
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]  # about a minute on an idle 2-core machine

# --sweep-kinds speed: one kinematic server (each costs a server start); --clients 2: the four collection
# episodes go two at a time, each a bluevla sim process of its own
ARGS = ["--routes", "2", "--seeds", "1", "--eval-seeds", "1", "--max-steps", "3", "--sweep-ratios", "0.25",
        "--sweep-kinds", "speed", "--clients", "2", "--epochs", "5", "--no-progress"]
KINDS = ["language", "direct", "random", "speed", "acceleration", "steering", "complexity", "oracle", "mlp"]


def _loop(out: Path) -> tuple[subprocess.CompletedProcess, dict]:
    done = subprocess.run([str(BLUEVLA), "loop", "--out", str(out), *ARGS], capture_output=True, text=True,
                          timeout=1100, env=os.environ | {"HF_HUB_OFFLINE": "1"})
    assert done.returncode == 0, done.stdout + done.stderr
    return done, json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    out = tmp_path_factory.mktemp("loop")
    return out, *_loop(out)


def test_one_class_labels_are_reported_and_every_other_row_is_measured(first):
    out, done, report = first
    assert [r["kind"] for r in report["rows"]] == KINDS
    assert report["training"]["status"] == "not trained" and report["sensitivity"] is None
    assert "a gate needs both classes" in report["training"]["reason"]
    assert "learned gate not trained" in done.stdout
    assert "**not trained**" in (out / "report.md").read_text() and (out / report["plot"]).stat().st_size > 1000
    learned = report["rows"][-1]
    assert learned["status"] == "not run" and learned["language_ratio"] is None
    by_kind = {r["kind"]: r for r in report["rows"]}
    assert by_kind["language"]["language_ratio"] == 1.0 and by_kind["direct"]["language_ratio"] == 0.0
    for r in report["rows"][:-1]:
        if r["kind"] in ("acceleration", "steering"):  # not in --sweep-kinds: a row that says so, no server
            assert r["status"] == "not run" and r["note"] == "not swept (--sweep-kinds)", r
            continue
        assert r["status"] == "ok" and r["episodes"] == 2 and r["frames"] == 6, r
        assert 0 < r["model_ms_per_frame"] < r["loop_ms_per_tick"], r  # the step holds the request and the physics
    assert by_kind["random"]["threshold"] == 0.214  # no learned gate: BLUE's ratio
    assert {s["config"] for s in report["servers"]} == {"collect", "random_0.2140", *(
        f"{kind}_{e['threshold']:.6g}" for kind, entries in report["sweep"].items() for e in entries)}
    seeds = report["seeds"]
    assert seeds == {"collection": [1000], "evaluation": [1001]}
    assert {int(p.parent.name[1:]) for p in (out / "collect").glob("*/highway/*/r0")} == {1000}
    # --clients 2: collection episodes overlapped in time (started.json before, summary.json last)
    spans = sorted((json.loads((f / "started.json").read_text())["time"], (f / "summary.json").stat().st_mtime)
                   for f in (out / "collect").glob("*/highway/s1000/r*"))
    assert len(spans) == 4 and any(b[0] < a[1] for a, b in zip(spans, spans[1:]))


def test_a_second_run_resumes_without_driving_and_reproduces_the_labels(first):
    out, _, report = first
    _, again = _loop(out)
    assert again["servers"] == []  # every route was complete
    assert again["runs_of_folder"] == 2 and again["wall_s_total"] == pytest.approx(report["wall_s"] + again["wall_s"])
    assert again["labels"]["labels_sha256"] == report["labels"]["labels_sha256"]
    assert again["labels"]["hidden_sha256"] == report["labels"]["hidden_sha256"]
    assert [r["success_rate"] for r in again["rows"]] == [r["success_rate"] for r in report["rows"]]


def test_with_two_label_classes_the_learned_gate_is_trained_served_and_evaluated(first):
    out, _, report = first
    results = out / "collect" / "language" / "highway" / "s1000" / "r0" / "results.json"
    data = json.loads(results.read_text())
    rec = data["_checkpoint"]["records"][0]
    rec["status"] = "Completed"
    rec["infractions"] = {kind: [] for kind in rec["infractions"]}
    rec["scores"] = {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0}
    results.write_text(json.dumps(data))

    _, trained = _loop(out)
    labels = {k: v["label"] for k, v in trained["labels"]["route_labels"].items()}
    assert labels == {"RouteScenario_highway_0": 1, "RouteScenario_highway_1": 0}
    assert trained["training"]["status"] == "trained" and (out / trained["training"]["gate"]).is_file()
    learned = trained["rows"][-1]
    assert learned["kind"] == "mlp" and learned["status"] == "ok" and learned["episodes"] == 2
    ratio = learned["language_ratio"]
    random_row = next(r for r in trained["rows"] if r["kind"] == "random")
    assert random_row["threshold"] == pytest.approx(ratio)  # random at the learned gate's closed-loop ratio
    started = {s["config"] for s in trained["servers"]}
    assert f"learned_{trained['training']['sha256'][:12]}" in started and not started & {"collect", *(
        f"{kind}_{e['threshold']:.6g}" for kind, entries in report["sweep"].items() for e in entries)}
    # the learned gate's sensitivity to the frame-label parameters: every default variant tried, on the same frames
    sens = trained["sensitivity"]
    assert sens["rows"][0]["parameter"] == "default" and sens["rows"][0]["agreement"] == 1.0
    assert len(sens["rows"]) == 1 + 14 and (out / "labels" / "sensitivity.md").is_file()
    assert "- label sensitivity" in (out / "report.md").read_text()
    # resumed on the same labels, the measurement is kept, not retrained
    written = (out / "labels" / "sensitivity.json").stat().st_mtime_ns
    _, again = _loop(out)
    assert again["sensitivity"] == sens and (out / "labels" / "sensitivity.json").stat().st_mtime_ns == written
