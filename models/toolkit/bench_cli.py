"""`bluevla bench-model`: in-process latency of every mode × strategy on the same synthetic frames.

Reports the latency summary (`bluevla.clients.latency`: n, mean, p50, p90, p99) per (strategy, mode), tokens
generated, and the ratios of medians (p50) that matter:
language/direct (what the gate saves per frame it sends direct) and reference/fused (what the shared prefill
and the KV cache save). Ratios come from one run on the same frames, so machine noise mostly cancels.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from bluevla.clients.latency import latency_summary
from bluevla.clients.protocol import Mode

# The protocol's three modes, cheapest first: the order they are timed in and the table's (and README's) rows.
BENCH_ORDER: tuple[Mode, ...] = ("direct", "language", "gate")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-model", help="benchmark the policy in-process: modes × strategies on the same frames")
    p.add_argument("--backbone", default="tiny", help="preset (tiny, simlingo-1b, drive) or a backbone directory")
    p.add_argument("--gate", default=None, help="gate .onnx (default: the embedded untrained gate)")
    p.add_argument("--threshold", type=float, default=None)
    p.add_argument("--frames", type=int, default=3, help="frames per (strategy, mode)")
    p.add_argument("--warmup", type=int, default=1, help="untimed frames first")
    p.add_argument("--max-new-tokens", type=int, default=None, help="language budget (default: the preset's, 100)")
    p.add_argument("--strategies", default="fused,reference", help="comma list of fused, reference")
    p.add_argument("--seed", type=int, default=0, help="synthetic frame seed")
    p.add_argument("--json", dest="json_out", default=None, help="write the results here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from bluevla.clients.synthetic import synthetic_frames
    from bluevla.models import STRATEGIES, load_policy
    from bluevla.models.reference import ReferencePolicy
    from bluevla.models.types import Frame

    if args.frames < 1:
        raise ValueError("--frames must be at least 1")
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    for s in strategies:
        if s not in STRATEGIES:
            raise ValueError(f"--strategies: unknown strategy {s!r}")
    t0 = time.perf_counter()
    policy = load_policy(args.backbone, args.gate, args.threshold, max_new_tokens=args.max_new_tokens)
    load_s = time.perf_counter() - t0
    frames = synthetic_frames(args.frames + args.warmup, seed=args.seed, image_size=tuple(policy.cfg.camera_size))
    warm, timed = frames[: args.warmup], frames[args.warmup :]
    # both strategies over the same backbone and gate
    policies = {"fused": policy, "reference": ReferencePolicy(policy.model, policy.gate,
                                                              max_new_tokens=policy.max_new_tokens)}
    for f in warm:
        policy.infer(Frame(f.image, f.speed, f.target_points, mode="language"))

    results: dict[str, dict] = {}
    bar = tqdm(total=len(strategies) * len(BENCH_ORDER) * len(timed), desc="bench-model", file=sys.stderr)
    for strategy in strategies:
        for mode in BENCH_ORDER:
            lat, tokens, stages, lang = [], [], [], 0
            for f in timed:
                d = policies[strategy].infer(Frame(f.image, f.speed, f.target_points, mode=mode))
                lat.append(d.timings.total)
                tokens.append(d.generated_tokens)
                stages.append(d.timings.as_dict())
                lang += d.language
                bar.update()
            results.setdefault(strategy, {})[mode] = {
                "latency_ms": latency_summary(lat),
                "tokens_mean": float(np.mean(tokens)),
                "language_frames": lang,
                "stage_ms_median": {k: float(np.median([s[k] for s in stages])) for k in stages[0]},
            }
    bar.close()

    def med(strategy: str, mode: str) -> float:
        return results[strategy][mode]["latency_ms"]["p50"]

    ratios: dict[str, float] = {}
    for s in strategies:
        ratios[f"{s}_language_over_direct"] = med(s, "language") / med(s, "direct")
    if {"fused", "reference"} <= set(strategies):
        for mode in BENCH_ORDER:
            ratios[f"reference_over_fused_{mode}"] = med("reference", mode) / med("fused", mode)
    report = {
        "backbone": policy.cfg.name,
        "parameters": policy.info().parameters,
        "gate": dataclasses.asdict(policy.gate.info()),  # a dataclass: JSON needs the dict
        "frames": len(timed),
        "max_new_tokens": policy.max_new_tokens,
        "load_seconds": load_s,
        "results": results,
        "ratios": ratios,
    }
    print(format_table(report))
    if args.json_out:
        Path(args.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json_out).write_text(json.dumps(report, indent=2) + "\n")
    return 0


def format_table(report: dict) -> str:
    lines = [f"backbone {report['backbone']} ({report['parameters'] / 1e6:.1f}M params), "
             f"{report['frames']} frames, ≤{report['max_new_tokens']} new tokens",
             f"{'strategy':<10} {'mode':<9} {'median ms':>10} {'p90 ms':>9} {'tokens':>7}"]
    for strategy, modes in report["results"].items():
        for mode, r in modes.items():
            lat = r["latency_ms"]
            lines.append(f"{strategy:<10} {mode:<9} {lat['p50']:>10.1f} {lat['p90']:>9.1f} {r['tokens_mean']:>7.1f}")
    lines += [f"{k}: {v:.2f}×" for k, v in report["ratios"].items()]
    return "\n".join(lines)
