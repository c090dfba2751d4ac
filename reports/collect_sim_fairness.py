"""Collect the runs of measure_sim_fairness.sh into reports/sim_fairness.json (usage: python collect_sim_fairness.py
OUT_DIR [--update]). Success rate and driving score per scenario and policy, from each run's summary.json.
--update keeps the report's other rows and replaces only the scenario/policy runs found in OUT_DIR (a re-measure
of one driver in one scenario after a change that cannot reach the others)."""

import json
import sys
from collections import Counter
from pathlib import Path

args = [a for a in sys.argv[1:] if a != "--update"]
out = Path(args[0] if args else "/tmp/sim_fairness")
report_path = Path(__file__).with_name("sim_fairness.json")
previous = json.loads(report_path.read_text()) if "--update" in sys.argv else {}
table = previous.get("scenarios", {})
for summary_path in sorted(out.glob("*/summary.json")):
    summary = json.loads(summary_path.read_text())
    routes = summary["routes"]
    table.setdefault(summary["scenario"], {})[summary["policy"]] = {
        "success_rate": summary["success_rate"], "driving_score": summary["driving_score"],
        "episodes": len(routes), "seed": summary["seed"],
        "reset_seeds": [summary["seed"] * 1000, summary["seed"] * 1000 + len(routes) - 1],
        "statuses": dict(Counter(r["status"] for r in routes)),
    }
report = {
    **previous,
    "command": "OUT=/tmp/sim_fairness sh reports/measure_sim_fairness.sh && "
               "python reports/collect_sim_fairness.py /tmp/sim_fairness",
    "notes": "expert = clients/sim/expert.py Expert; lane-keeper = LaneKeeper at each scenario's reference speed "
             "(highway 25, merge 25, exit 20, intersection 9, roundabout 8, racetrack 10 m/s); run seed 1000, "
             "episodes 0..N-1 (reset seed 1000*1000 + episode); controller every 15 Hz tick, model at 5 Hz.",
    "scenarios": table,
}
report_path.write_text(json.dumps(report, indent=2) + "\n")
for scenario, row in table.items():
    print(scenario, {p: f"{100 * r['success_rate']:.0f}% of {r['episodes']}" for p, r in row.items()})
