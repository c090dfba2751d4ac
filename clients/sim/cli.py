"""`bluevla sim`: registration only; the handler imports highway-env and the client inside itself."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from bluevla.clients.protocol import MODES
    from bluevla.clients.sim.scenarios import SCENARIOS  # numpy only: highway-env is imported when a run starts

    p = subparsers.add_parser(
        "sim", help="drive highway-env routes closed-loop through the service",
        description="Closed-loop driving on highway-env through a running `bluevla serve`. Writes DIR/results.json "
                    "(CARLA/Bench2Drive leaderboard format), DIR/manifest.json (gate toolkit), DIR/steps.jsonl "
                    "and DIR/summary.json. Scenarios: " + "; ".join(
                        f"{s.name}: {s.description}" for s in SCENARIOS.values()))
    p.add_argument("--url", default="http://127.0.0.1:8000", help="service URL [http://127.0.0.1:8000]")
    p.add_argument("--scenario", default="highway", choices=sorted(SCENARIOS), help="scenario [highway]")
    p.add_argument("--episodes", type=int, default=1, help="routes to drive (episode indices) [1]")
    p.add_argument("--first-episode", dest="first_episode", type=int, default=0,
                   help="index of the first route: the same index is the same route in every mode and seed [0]")
    p.add_argument("--seed", type=int, default=0, help="run seed: the traffic on every route [0]")
    p.add_argument("--mode", default="gate", choices=MODES, help="decision mode [gate]")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--max-steps", dest="max_steps", type=int, help="agent steps per route at most (5 per "
                   "simulated second); reaching it ends the route as a timeout [the route's time limit]")
    p.add_argument("--record", action="store_true",
                   help="ask the service to record gate features (it must run with --record DIR)")
    p.add_argument("--features", type=Path, metavar="DIR",
                   help="with --record: the service's --record DIR, written to the manifest as this run's features")
    p.add_argument("--video", type=Path, metavar="PATH", help="write the first route as .gif or .mp4")
    p.add_argument("--protocol", default="http", choices=("http", "ws"), help="HTTP POST or WebSocket [http]")
    p.add_argument("--manifest", type=Path, metavar="PATH",
                   help="also add this run to a shared manifest (created if missing)")
    p.add_argument("--timeout", dest="timeout_s", type=float, default=120.0, help="seconds per reply [120]")
    p.add_argument("--ready-timeout", dest="ready_timeout_s", type=float, default=300.0,
                   help="seconds to wait for the service's /readyz [300]")
    p.add_argument("--policy", default="service", choices=("service", "expert", "lane-keeper"),
                   help="who drives: the service, or without a server the privileged expert or the constant-speed "
                        "lane keeper baseline (clients/sim/expert.py); same output files [service]")
    p.add_argument("--lane-keeper-speed", dest="lane_keeper_speed", type=float, metavar="M_S",
                   help="the lane keeper's constant speed [each scenario's reference speed]")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.set_defaults(func=sim)


def sim(args: argparse.Namespace) -> int:
    import sys

    from bluevla.clients.policy_client import ClientError
    from bluevla.clients.sim.runner import SimSettings, format_summary, run

    settings = SimSettings(
        url=args.url, scenario=args.scenario, out=args.out, episodes=args.episodes, seed=args.seed, mode=args.mode,
        max_steps=args.max_steps, record=args.record, features=args.features, video=args.video, protocol=args.protocol,
        first_episode=args.first_episode, manifest=args.manifest, timeout_s=args.timeout_s,
        ready_timeout_s=args.ready_timeout_s, policy=args.policy, lane_keeper_speed=args.lane_keeper_speed)
    try:
        summary = run(settings, progress=args.progress)
    except RuntimeError as exc:  # the sim extra is missing
        print(f"bluevla sim: error: {exc}", file=sys.stderr)
        return 2
    except ClientError as exc:  # the service is not there or not ready
        print(f"bluevla sim: error: {args.url}: {exc}", file=sys.stderr)
        return 1
    print(format_summary(summary))
    print(f"wrote {args.out / 'results.json'} and {args.out / 'manifest.json'}")
    failed = [r for r in summary["routes"] if r.get("error")]
    return 1 if failed and len(failed) == len(summary["routes"]) else 0
