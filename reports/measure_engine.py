"""The engine measured in one run: the batched scheduler (--max-batch 8) against one frame at a time (--max-batch 1)
on the same machine, frames and sessions. Per server it starts its own `bluevla serve` on 127.0.0.1 and runs:

- closed-loop load at each session count: forced-language, forced-direct and gate passes, interleaved in rounds
  (throughput, p50/p90/p99 per branch; client − server overhead);
- head-of-line blocking: one forced-language session beside one forced-direct session, and each alone
  (`bluevla loadtest --mix language=1,direct=1`);
- the client − server overhead of a plain client (the standard library's http.client) per frame, msgpack and
  JSON with a base64 PNG;
- optionally `bluevla bench-model` on the same backbone (--bench-model).

    python reports/measure_engine.py --out reports/engine.json              # tiny, 1/2/4/8 sessions (~8 min here)
    python reports/measure_engine.py --backbone simlingo-1b --sessions 1,8 --duration 6 --bench-model \\
        --out runs/engine_gpu.json                                          # the GPU check (< 5 min on one GPU)

Writes JSON (every pass summary) and prints the README's table.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

from bluevla.clients.loadtest.frames import load_frames
from bluevla.clients.loadtest.mix import run_mix
from bluevla.clients.loadtest.runner import LoadtestConfig, run_loadtest
from bluevla.clients.serve_process import ServeProcess

BLUEVLA = Path(sys.executable).with_name("bluevla")


def camera_frames(url: str):
    """Synthetic frames of the size the served backbone expects (its /v1/info)."""
    import httpx

    info = httpx.get(f"{url}/v1/info", timeout=10.0, trust_env=False).json()
    return load_frames(frames_dir=None, source="synthetic", count=16, image_size=tuple(info["image_size"]), seed=0)[0]


def plain_overhead(url: str, frame, frames: int = 40) -> dict:
    """Client − server time (the reply's server_timing.request_ms) with the standard library's http.client, one
    keep-alive connection, direct frames: what a plain client sees, msgpack and JSON with a base64 PNG."""
    import base64
    import http.client
    from urllib.parse import urlsplit

    from bluevla.clients import protocol as P
    from bluevla.clients.latency import latency_summary

    host = urlsplit(url)
    conn = http.client.HTTPConnection(host.hostname, host.port, timeout=60)
    bodies = {
        "msgpack": (P.packb(P.observation_to_wire(frame.image, frame.speed, frame.target_points, mode="direct")),
                    P.CONTENT_TYPE_MSGPACK),
        "json_png": (json.dumps({"image": base64.b64encode(P.encode_png(frame.image)).decode(), "speed": frame.speed,
                                 "target_points": frame.target_points.tolist(), "mode": "direct"}).encode(),
                     "application/json"),
    }
    out = {}
    for name, (body, ctype) in bodies.items():
        gaps = []
        for i in range(frames + 5):
            start = time.perf_counter()
            conn.request("POST", "/v1/act", body=body, headers={"Content-Type": ctype})
            response = conn.getresponse()
            data = response.read()
            client_ms = (time.perf_counter() - start) * 1e3
            reply = P.unpackb(data) if name == "msgpack" else json.loads(data)
            if i >= 5:  # the first few warm the connection up
                gaps.append(client_ms - reply["server_timing"]["request_ms"])
        out[name] = {"body_bytes": len(body), "overhead_ms": latency_summary(gaps)}
    conn.close()
    return out


def measure_server(args, max_batch: int) -> dict:
    log = Path(args.logs) / f"serve_batch{max_batch}.log"
    serve = ["--backbone", args.backbone, "--max-batch", str(max_batch), "--queue-size", "16", "--log-level",
             "warning"]
    out: dict = {"max_batch": max_batch, "sessions": {}}
    with ServeProcess(serve, log, ready_timeout_s=args.ready_timeout) as server:
        frames = camera_frames(server.url)
        out["plain_client"] = plain_overhead(server.url, frames[0])
        for n in args.sessions:
            config = LoadtestConfig(url=server.url, sessions=n, duration_s=args.duration, rounds=args.rounds,
                                    warmup=2, timeout_s=120.0, modes=("language", "direct", "gate"))
            report = asyncio.run(run_loadtest(config, frames))
            out["sessions"][str(n)] = {mode: _short(p) for mode, p in report["passes"].items()}
            out["sessions"][str(n)]["speedup"] = {k: report.get(k) for k in (
                "speedup", "ideal_speedup", "server_speedup", "server_ideal_speedup", "paired_ideal_speedup")}
            print(f"  max_batch {max_batch}, {n} sessions: " + ", ".join(
                f"{m} {p['throughput']:.2f}/s" for m, p in report["passes"].items()), file=sys.stderr)
        config = LoadtestConfig(url=server.url, duration_s=args.mix_duration, rounds=args.rounds, warmup=2,
                                timeout_s=120.0)
        mix = asyncio.run(run_mix(config, frames, {"language": 1, "direct": 1}))
        out["head_of_line"] = {c: {"alone": _short(e["alone"]), "mixed": _short(e["mixed"]), "ratios": e["ratios"]}
                               for c, e in mix["classes"].items()}
    return out


def _short(p: dict) -> dict:
    return {k: p[k] for k in ("throughput", "frames", "errors", "activation_ratio", "tokens_per_language_frame")} | {
        "latency_ms": p["latency_ms"], "server_latency_ms": p["server_latency_ms"], "overhead_ms": p["overhead_ms"]}


def goals(runs: dict[int, dict], sessions: list[int]) -> dict:
    """The issue's ratios, all from this run."""
    batched, single = runs.get(8) or next(iter(runs.values())), runs.get(1)
    first, last = str(sessions[0]), str(sessions[-1])
    out = {
        "language_throughput_x": batched["sessions"][last]["language"]["throughput"]
        / batched["sessions"][first]["language"]["throughput"],
        "direct_p90_mixed_over_alone": batched["head_of_line"]["direct"]["ratios"]["latency_p90"],
        "overhead_p50_ms_loadtest_client": batched["sessions"][first]["direct"]["overhead_ms"]["p50"],
        "overhead_p50_ms_plain_client_msgpack": batched["plain_client"]["msgpack"]["overhead_ms"]["p50"],
        "overhead_p50_ms_plain_client_json_png": batched["plain_client"]["json_png"]["overhead_ms"]["p50"],
    }
    sp = batched["sessions"][first]["speedup"]
    if sp.get("speedup") and sp.get("ideal_speedup"):
        out["gate_speedup_over_ideal"] = sp["speedup"] / sp["ideal_speedup"]
    if single is not None:
        out["batch1_direct_p50_ms"] = single["sessions"][first]["direct"]["latency_ms"]["p50"]
        out["batched_direct_p50_ms"] = batched["sessions"][first]["direct"]["latency_ms"]["p50"]
        out["batch1_language_throughput_x"] = single["sessions"][last]["language"]["throughput"] \
            / single["sessions"][first]["language"]["throughput"]
        out["batch1_direct_p90_mixed_over_alone"] = single["head_of_line"]["direct"]["ratios"]["latency_p90"]
    return out


def table(result: dict) -> str:
    lines = ["| sessions | max batch | language /s | language p50 / p99 ms | direct /s | direct p50 / p99 ms "
             "| gate /s | gate p50 / p99 ms |", "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for n in result["config"]["sessions"]:
        for run in result["runs"]:
            cells = []
            for mode in ("language", "direct", "gate"):
                p = run["sessions"][str(n)][mode]
                lat = p["latency_ms"]
                cells += [f"{p['throughput']:.2f}", f"{lat['p50']:.0f} / {lat['p99']:.0f}"]
            lines.append(f"| {n} | {run['max_batch']} | " + " | ".join(cells) + " |")
    for run in result["runs"]:
        hol = run["head_of_line"]["direct"]
        lines.append(f"\nmax batch {run['max_batch']}: a direct session's p90 beside a language session "
                     f"{hol['mixed']['latency_ms']['p90']:.0f} ms vs {hol['alone']['latency_ms']['p90']:.0f} ms alone "
                     f"({hol['ratios']['latency_p90']:.2f}x)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backbone", default="tiny")
    p.add_argument("--sessions", default="1,2,4,8", help="closed-loop session counts [1,2,4,8]")
    p.add_argument("--batches", default="8,1", help="--max-batch values, one server each [8,1]")
    p.add_argument("--duration", type=float, default=12.0, help="measured seconds per pass [12]")
    p.add_argument("--mix-duration", type=float, default=24.0, help="seconds per head-of-line phase [24]")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--bench-model", action="store_true", help="also run bluevla bench-model on the backbone")
    p.add_argument("--ready-timeout", type=float, default=600.0)
    p.add_argument("--logs", default="runs/engine_logs")
    p.add_argument("--out", required=True, help="the JSON report")
    args = p.parse_args(argv)
    args.sessions = [int(x) for x in args.sessions.split(",")]
    Path(args.logs).mkdir(parents=True, exist_ok=True)
    started = time.time()
    runs = {}
    for b in (int(x) for x in args.batches.split(",")):
        runs[b] = measure_server(args, b)
    result = {"config": {**vars(args), "frames_source": "synthetic"}, "runs": list(runs.values()),
              "goals": goals(runs, args.sessions)}
    if args.bench_model:
        bench = Path(args.logs) / "bench_model.json"
        subprocess.run([str(BLUEVLA), "bench-model", "--backbone", args.backbone, "--frames", "5", "--warmup", "2",
                        "--json", str(bench)], check=True)
        result["bench_model"] = json.loads(bench.read_text())
    result["wall_s"] = time.time() - started
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(table(result))
    print(json.dumps(result["goals"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
