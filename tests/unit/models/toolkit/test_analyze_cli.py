"""`bluevla analyze results|impact` through the real dispatcher: console tables, --json schema, user errors."""

from __future__ import annotations

import json

from bluevla.service.cli import main

from outcome_builders import record, seed_outcomes, write_junctions, write_manifest, write_results

FILE_KEYS = {"path", "n_routes", "missing_routes", "driving_score", "success_rate", "route_completion",
             "infraction_score", "abilities"}
ABILITY_KEYS = {"Overtaking", "Merging", "Emergency_Brake", "Give_Way", "Traffic_Signs", "mean"}


def test_analyze_results_json_schema_on_the_release_file(shared_data, tmp_path, capsys):
    source = shared_data / "blue_release" / "bench2drive_merged_1.json"
    raw = json.loads(source.read_text())
    out = tmp_path / "results.json"
    rc = main(["analyze", "results", str(source), "--routes", str(shared_data / "blue_release" / "routes"),
               "--json", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "Traffic_Signs: SUCCESS ONLY" in printed and "MISMATCH" not in printed
    assert "bench2drive_merged_1.json" in printed and "220/220" in printed
    report = json.loads(out.read_text())
    assert {"files", "mean", "std"} <= set(report)
    (entry,) = report["files"]
    assert FILE_KEYS <= set(entry) and set(entry["abilities"]) == ABILITY_KEYS
    assert entry["path"] == str(source) and entry["n_routes"] == 220 and entry["missing_routes"] == []
    assert abs(entry["driving_score"] - raw["driving score"]) < 1e-9
    assert abs(entry["success_rate"] - 100 * raw["success rate"]) < 1e-9
    assert set(report["mean"]) >= {"driving_score", "success_rate", "route_completion", "infraction_score",
                                   "abilities"}
    assert report["mean"]["driving_score"] == entry["driving_score"] and report["std"]["driving_score"] == 0.0
    assert report["std_ddof"] == 0 and report["traffic_signs_rule"] == "success only"


def test_analyze_results_applies_a_junctions_file(tmp_path, capsys):
    records = [record("RouteScenario_7_rep0", scenario="T_Junction_1"),
               record("RouteScenario_8_rep0", scenario="T_Junction_2", status="Failed - Agent timed out",
                      score_route=90.0)]
    results = write_results(tmp_path / "r.json", records)
    junctions = write_junctions(tmp_path / "junctions.json", {"7": (200, 20), "8": (200, 20)})
    out = tmp_path / "report.json"
    assert main(["analyze", "results", str(results), "--junctions", str(junctions), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Bench2Drive 0.0.3 rule" in printed and "junctions.json" in printed
    report = json.loads(out.read_text())
    assert report["files"][0]["abilities"]["Traffic_Signs"] == 75.0  # (1 success + 2 junction passes) / 4
    assert main(["analyze", "results", str(results), "--junctions", str(tmp_path / "nope.json")]) == 2
    assert "--junctions: file not found" in capsys.readouterr().err


def test_analyze_results_reports_missing_routes(shared_data, tmp_path, capsys):
    source = shared_data / "blue_release" / "bench2drive_merged_1.json"
    raw = json.loads(source.read_text())
    dropped = raw["_checkpoint"]["records"].pop(5)["route_id"]
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps(raw))
    rc = main(["analyze", "results", str(partial), "--routes", str(shared_data / "blue_release" / "routes")])
    assert rc == 0
    printed = capsys.readouterr().out
    key = dropped.split("_")[1]
    assert f"missing routes (1): {key}" in printed
    assert "MISMATCH" in printed  # the file's top-level values still describe all 220 routes


def test_analyze_impact_json_schema(tmp_path, capsys):
    runs = [seed_outcomes(tmp_path, "language", s, {"1": True, "2": True}) for s in range(3)]
    runs += [seed_outcomes(tmp_path, "direct", s, {"1": False, "2": True}) for s in range(3)]
    manifest = write_manifest(tmp_path / "manifest.json", runs)
    out = tmp_path / "impact.json"
    assert main(["analyze", "impact", str(manifest), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "threshold" in printed and "sign_test" in printed and "helpful %" in printed
    report = json.loads(out.read_text())
    assert set(report) == {"routes", "summary"}
    assert set(report["routes"]) == {"RouteScenario_1_rep0", "RouteScenario_2_rep0"}
    for entry in report["routes"].values():
        assert {"threshold", "sign_test", "delta", "n_plus", "n_minus"} <= set(entry)
    assert report["routes"]["RouteScenario_1_rep0"]["sign_test"] == "helpful"
    assert report["summary"]["threshold"]["percent"] == {"helpful": 50.0, "neutral": 50.0, "harmful": 0.0}


def test_user_errors_exit_2_naming_the_file(tmp_path, capsys):
    assert main(["analyze", "results", str(tmp_path / "absent.json")]) == 2
    assert "absent.json" in capsys.readouterr().err
    (tmp_path / "m.json").write_text(json.dumps({"runs": [{"mode": "loud", "seed": 0, "results": "x.json"}]}))
    assert main(["analyze", "impact", str(tmp_path / "m.json")]) == 2
    assert "runs[0].mode" in capsys.readouterr().err
