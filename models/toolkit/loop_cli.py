"""`bluevla loop`: collect → labels → train → export → evaluate every gate → report, in one resumable command.

Registration only; the loop (torch, highway-env, subprocesses) is imported inside the handler.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bluevla.clients.protocol import DEFAULT_THRESHOLD
from bluevla.models.gate_baselines import KINEMATIC_KINDS


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _names(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "loop", help="BLUE's workflow end to end: collect, label, train, export, evaluate every gate, report",
        description="Starts its own bluevla serve processes on 127.0.0.1 (one per gate), drives bluevla sim "
                    "routes through them, and writes OUT/report.json, OUT/report.md and a plot. Collection seeds "
                    "are FIRST_SEED … FIRST_SEED+SEEDS-1, evaluation seeds the next EVAL_SEEDS. Run it again with "
                    "the same --out to resume: complete routes are skipped.")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="the loop's folder (resumable)")
    p.add_argument("--backbone", default="drive", help="preset or backbone directory every server serves [drive]")
    p.add_argument("--scenarios", type=_names, default=("highway",), help="comma-separated scenarios [highway]")
    p.add_argument("--routes", type=int, default=4, metavar="N", help="routes (episode indices 0..N-1) [4]")
    p.add_argument("--seeds", type=int, default=2, metavar="K", help="collection seeds, each in both modes [2]")
    p.add_argument("--eval-seeds", dest="eval_seeds", type=int, default=2, metavar="K",
                   help="held-out evaluation seeds, after the collection seeds [2]")
    p.add_argument("--first-seed", dest="first_seed", type=int, default=1000,
                   help="first collection seed, >= 1000 (the backbone's training data uses the seeds below) [1000]")
    p.add_argument("--max-steps", dest="max_steps", type=int,
                   help="agent steps per route at most, for smoke runs [the route's time limit]")
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD,
                   help=f"θ of the learned gate [{DEFAULT_THRESHOLD}, the paper's]")
    p.add_argument("--tau", type=float, default=0.10, help="route label: mean(SR_lang - SR_direct) > tau [0.1]")
    p.add_argument("--sweep-ratios", dest="sweep_ratios", type=_floats, default=(0.1, 0.25, 0.5),
                   help="activation ratios on the collection's frames that set the speed / acceleration / steering "
                        "thresholds [0.1,0.25,0.5]")
    p.add_argument("--sweep-kinds", dest="sweep_kinds", type=_names, default=KINEMATIC_KINDS,
                   help="the kinematic gates swept, each on a server per threshold; the others' rows say 'not "
                        f"swept' [{','.join(KINEMATIC_KINDS)}]")
    p.add_argument("--epochs", type=int, default=100, help="gate training epochs [100]")
    p.add_argument("--learned-ratios", dest="learned_ratios", type=_floats, default=(),
                   help="also evaluate the learned gate at the θ giving these language ratios on the collection's "
                        "frames, each with random at its closed-loop ratio (a serving convenience beside θ) [none]")
    p.add_argument("--clients", type=int, default=1, metavar="N",
                   help="simulator clients driving collection episodes at once, served together by the batched "
                        "engine; the evaluation drives one at a time so latencies compare [1]")
    p.add_argument("--device", help="the servers' torch device [theirs: auto]")
    p.add_argument("--timeout", dest="timeout_s", type=float, default=120.0, help="seconds per reply [120]")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.set_defaults(func=loop)


def loop(args: argparse.Namespace) -> int:
    import sys

    from bluevla.models.toolkit.loop import LoopConfig, run_loop
    from bluevla.models.toolkit.loop_report import format_table

    cfg = LoopConfig(out=args.out, backbone=args.backbone, scenarios=args.scenarios, routes=args.routes,
                     seeds=args.seeds, eval_seeds=args.eval_seeds, first_seed=args.first_seed,
                     max_steps=args.max_steps, threshold=args.threshold, tau=args.tau,
                     sweep_ratios=args.sweep_ratios, sweep_kinds=args.sweep_kinds, epochs=args.epochs,
                     device=args.device, timeout_s=args.timeout_s,
                     clients=args.clients, learned_ratios=args.learned_ratios)
    try:
        report = run_loop(cfg, progress=args.progress)
    except RuntimeError as exc:  # a server that would not start or failed while driving
        print(f"bluevla loop: error: {exc}", file=sys.stderr)
        return 1
    print(format_table(report))
    if report["training"]["status"] != "trained":
        print(f"learned gate not trained: {report['training']['reason']}")
    print(f"wrote {args.out / 'report.json'}, {args.out / 'report.md'} and {args.out / report['plot']} "
          f"in {report['wall_s']:.0f} s")
    return 0
