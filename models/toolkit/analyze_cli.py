"""`bluevla analyze results|impact`: Bench2Drive metrics of result files; language impact per route.

Registration only builds parsers; the handlers import the analysis modules when they run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _write_json(report: dict, out: str | None) -> None:
    if out is None:
        return
    path = Path(out)
    if path.parent and not path.parent.is_dir():
        raise FileNotFoundError(f"--json: folder does not exist: {path.parent}")
    path.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {path}")


def _results(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.analyze_results import analyze_results, format_report

    report = analyze_results(args.files, routes_dir=args.routes, junctions_path=args.junctions,
                             ability_script=args.ability_script)
    print(format_report(report))
    _write_json(report, args.json)
    return 0


def _impact(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.impact import analyze_impact, format_impact

    report = analyze_impact(args.manifest, margin=args.margin, alpha=args.alpha)
    print(format_impact(report))
    _write_json(report, args.json)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from bluevla.models.toolkit.analyze_results import ABILITY_SCRIPTS, DEFAULT_ABILITY_SCRIPT

    analyze = subparsers.add_parser("analyze", help="analyse closed-loop results (metrics, language impact)")
    sub = analyze.add_subparsers(dest="analyze_command", metavar="ANALYSIS", required=True)

    results = sub.add_parser(
        "results",
        help="Bench2Drive driving score, success rate, route completion, infraction score, abilities",
        description="Per result file (means over the records present, as Bench2Drive's merge_route_json.py; "
                    "missing routes are listed and a ÷-expected figure is given beside) and mean ± population std "
                    "over files (sample std in the JSON).",
    )
    results.add_argument("files", nargs="+", metavar="FILE", help="leaderboard result JSON files")
    results.add_argument("--routes", metavar="DIR", default=None,
                         help="folder of Bench2Drive route XMLs: the expected routes and their scenario types")
    results.add_argument("--junctions", metavar="FILE", default=None,
                         help="per-route junction positions (python -m bluevla.clients.carla_agent junctions): "
                              "apply Bench2Drive's Traffic_Signs junction check; without it, success only")
    results.add_argument("--ability-script", choices=ABILITY_SCRIPTS, default=DEFAULT_ABILITY_SCRIPT,
                         help="version of Bench2Drive's ability script whose lists and Traffic_Signs rule to use "
                              f"(default {DEFAULT_ABILITY_SCRIPT})")
    results.add_argument("--json", metavar="OUT", default=None, help="write the report as JSON")
    results.set_defaults(func=_results)

    impact = sub.add_parser(
        "impact",
        help="helpful / neutral / harmful language per route (threshold method and sign test)",
        description="Reads a run manifest {\"runs\": [{\"mode\", \"seed\", \"results\", \"features\"}, …]}.",
    )
    impact.add_argument("manifest", metavar="MANIFEST", help="run manifest JSON")
    impact.add_argument("--margin", type=float, default=0.1, help="threshold method: |Δ| margin (default 0.1)")
    impact.add_argument("--alpha", type=float, default=0.15, help="sign test: one-sided level (default 0.15)")
    impact.add_argument("--json", metavar="OUT", default=None, help="write the report as JSON")
    impact.set_defaults(func=_impact)
