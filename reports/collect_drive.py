"""Collect the runs of measure_drive.sh into reports/drive_model.json (usage: python collect_drive.py OUT_DIR
[REPORT]; REPORT: another file, for a candidate measured with BACKBONE=DIR before shipping it).

Per scenario and mode: success rate, driving score and route completion (from each run's results.json, as
`bluevla analyze results` computes them), language-activation ratio and latency; the expert and lane keeper from
reports/sim_fairness.json (same run seed, its first N routes); commentary accuracy (eval_text.json) and bench-model
latencies (bench.json) when present in OUT_DIR; per route, the routes where direct and language outcomes differ;
per scenario and mode, the routes that did not succeed, with their status and composed score (to compare two
candidates route by route: the same run seed drives the same traffic). A run that went on with `--first-episode`
(another folder, e.g. OUT/drive/exit-language-10) is listed under its mode's `more_routes`, and its routes count
in the comparison of the modes.
"""

import json
import sys
from collections import Counter
from pathlib import Path

from bluevla.clients.leaderboard import is_success

out = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/drive_eval")
here = Path(__file__).parent
report_path = Path(sys.argv[2]) if len(sys.argv) > 2 else here / "drive_model.json"
shipped = report_path.resolve() == (here / "drive_model.json").resolve()
served: dict = {}
fair = json.loads((here / "sim_fairness.json").read_text())["scenarios"]
table: dict = {}
runs: dict = {}
per_route: dict = {}
for summary_path in sorted(out.glob("*/*/summary.json")):
    summary = json.loads(summary_path.read_text())
    records = json.loads((summary_path.parent / "results.json").read_text())["_checkpoint"]["records"]
    completion = [r["scores"]["score_route"] for r in records]
    scenario, mode = summary["scenario"], summary["mode"]
    served.setdefault(summary_path.parent.parent.name, {"backbone": summary.get("backbone"),
                                                        "camera_view": summary.get("camera_view")})
    label = summary_path.parent.parent.name  # drive: the trained preset; tiny: the random one (direct mode)
    if label != "drive":
        mode = f"{label}-random-{mode}"
    first = min(int(r["route_id"].rsplit("_", 1)[-1]) for r in records)
    runs.setdefault((scenario, mode), []).append((first, {
        "success_rate": summary["success_rate"], "driving_score": summary["driving_score"],
        "route_completion": sum(completion) / len(completion), "episodes": len(records), "seed": summary["seed"],
        "statuses": dict(Counter(r["status"] for r in records)),
        "activation_ratio": summary["activation_ratio"], "client_latency_ms": summary["client_latency_ms"],
        "server_latency_ms": summary["server_latency_ms"],  # the policy alone; client = + queue behind 3 sims
        "failed_routes": {r["route_id"].rsplit("_", 1)[-1]: [r["status"], round(r["scores"]["score_composed"], 1)]
                          for r in records if not is_success(r["status"], r["infractions"])},
    }))
    for r in records if label == "drive" else ():
        per_route.setdefault(scenario, {}).setdefault(r["route_id"], {})[mode] = r["status"]
for (scenario, mode), found in runs.items():  # a run from route 0, and any that went on with --first-episode
    (_, row), *more = sorted(found, key=lambda run: run[0])
    if more:
        row["more_routes"] = [{"first_route": first, **{k: run[k] for k in ("success_rate", "driving_score",
                                                                           "episodes", "failed_routes")}}
                              for first, run in more]
    table.setdefault(scenario, {})[mode] = row
for scenario, row in table.items():
    for policy in ("expert", "lane-keeper"):
        if policy in fair.get(scenario, {}):
            row[policy] = {k: fair[scenario][policy][k] for k in ("success_rate", "driving_score", "episodes")}
differs = {s: [rid for rid, m in routes.items() if "direct" in m and "language" in m and m["direct"] != m["language"]]
           for s, routes in per_route.items()}
report = {
    "command": ("OUT=/tmp/drive_eval sh reports/measure_drive.sh && python reports/collect_drive.py /tmp/drive_eval"
                if shipped else f"OUT={out} MODES=direct N_tiny=0 BACKBONE=DIR VAL=WORK/val sh "
                f"reports/measure_drive.sh && python reports/collect_drive.py {out} {report_path}"),
    "notes": ("drive preset (models/weights/drive)" if shipped else
              "a candidate backbone (measure_drive.sh BACKBONE=DIR), not the shipped weights,") +
             " served by bluevla serve; run seed 1000 (reset seeds 1000000 + episode), disjoint from the training "
             "seeds (0-59; the racetrack close starts, 100-999) and held-out shards 90-93. expert / lane-keeper rows "
             "are reports/sim_fairness.json (30 routes, same seed); tiny-random-direct: the random tiny preset.",
    "served": served,
    "scenarios": table,
    "routes_where_direct_and_language_differ": differs,
}
for name in ("eval_text.json", "bench.json"):
    if (out / name).is_file():
        report[name.removesuffix(".json")] = json.loads((out / name).read_text())
report_path.write_text(json.dumps(report, indent=2) + "\n")
for scenario, row in table.items():
    print(scenario, {m: f"SR {100 * r['success_rate']:.0f}% of {r['episodes']}" for m, r in row.items()})
