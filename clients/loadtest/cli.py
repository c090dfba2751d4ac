"""`bluevla loadtest`: registration only; the handler imports the load-test machinery when it runs."""

from __future__ import annotations

import argparse

DESCRIPTION = """\
Send the same workload three times to a running service: mode gate, then forced language, then forced direct.
Report per pass mean/p50/p90/p99 latency (client side and the server's own server_timing), achieved FPS,
throughput, language-activation ratio and errors; then speedup = mean latency(language) / mean latency(gate)
next to the ideal speedup 1 / (rho + (1 - rho) * T_direct / T_language) from the per-mode means at the gate
pass's activation ratio rho. Closed loop: --sessions N [--fps F]. Open loop: --rate R [--max-concurrency C].
Bounded by --frames N or --duration S per pass (default --frames 30). The passes are interleaved in --rounds
rounds (gate, language, direct, gate, ...) so that a change in background load hits all three alike.
Mixed workload: --mix language=1,direct=3 --duration S runs session classes (each forcing one mode) together
and each class alone, interleaved, and reports per class latency percentiles and throughput, mixed vs alone."""


def register(subparsers) -> None:
    p = subparsers.add_parser("loadtest", help="load-test a running service in gate/language/direct mode",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the service (default %(default)s)")
    p.add_argument("--protocol", choices=("http", "ws"), default="http", help="POST /v1/act or /v1/ws")
    p.add_argument("--format", dest="fmt", choices=("msgpack", "json"), default="msgpack", help="HTTP body encoding")
    src = p.add_argument_group("frames")
    src.add_argument("--frames-dir",
                     help="directory of .png/.jpg/.npy frames (optional NAME.json: speed, target_points)")
    src.add_argument("--source", choices=("auto", "sim", "synthetic"), default="auto",
                     help="without --frames-dir: highway-env frames (auto: when installed) or synthesised ones")
    src.add_argument("--distinct-frames", type=int, default=16, help="frames to cycle through (default %(default)s)")
    load = p.add_argument_group("workload")
    load.add_argument("--sessions", type=int, default=1, help="closed loop: concurrent sessions (default 1)")
    load.add_argument("--fps", type=float, help="closed loop: frames/s per session (default: as fast as replies come)")
    load.add_argument("--modes", default="gate,language,direct",
                      help="the passes, comma-separated, in the order each round sends them (default %(default)s)")
    load.add_argument("--mix", help="mixed closed-loop classes, e.g. language=1,direct=3 (needs --duration): "
                      "together and each alone, percentiles per class")
    load.add_argument("--rate", type=float, help="open loop: Poisson arrivals per second")
    load.add_argument("--max-concurrency", type=int, default=4, help="open loop: frames in flight at most (default 4)")
    bound = load.add_mutually_exclusive_group()
    bound.add_argument("--frames", type=int, help="measured frames per pass (default 30)")
    bound.add_argument("--duration", type=float, help="measured seconds per pass")
    load.add_argument("--warmup", type=int, default=2, help="frames per pass not measured (default 2)")
    load.add_argument("--rounds", type=int, default=10,
                      help="interleave the passes in this many rounds so load drift hits all three alike; "
                           "1 runs them one after another (default 10)")
    load.add_argument("--timeout", type=float, default=60.0, help="seconds per reply before it counts as an error")
    load.add_argument("--ready-timeout", type=float, default=120.0, help="seconds to wait for /readyz")
    load.add_argument("--seed", type=int, default=0, help="frames and Poisson schedule seed")
    out = p.add_argument_group("output")
    out.add_argument("--json", help="write the report here")
    out.add_argument("--plot", help="write a PNG of the latency distribution per pass")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import asyncio
    import sys
    from pathlib import Path

    from tqdm import tqdm

    from bluevla.clients.loadtest.frames import as_png, load_frames
    from bluevla.clients.loadtest.mix import format_mix_table, parse_mix, run_mix
    from bluevla.clients.loadtest.report import format_table, write_json, write_plot
    from bluevla.clients.loadtest.runner import LoadtestConfig, run_loadtest
    from bluevla.clients.policy_client import ServerUnavailable, wait_for_ready

    mix = parse_mix(args.mix) if args.mix is not None else None
    if mix is not None and args.duration is None:
        raise ValueError("--mix needs --duration: the classes must stop together, which a frame count cannot do")
    if mix is not None and args.plot:
        raise ValueError("--plot draws the three passes; it is not available with --mix")
    if args.rate is not None and (args.sessions != 1 or args.fps is not None):
        raise ValueError("--rate (open loop) cannot be combined with --sessions/--fps (closed loop)")
    if args.distinct_frames < 1:
        raise ValueError(f"--distinct-frames: must be >= 1, got {args.distinct_frames}")
    frames_bound = args.frames if args.frames is not None or args.duration is not None else 30
    config = LoadtestConfig(
        url=args.url, protocol=args.protocol, fmt=args.fmt, sessions=args.sessions, fps=args.fps, rate=args.rate,
        max_concurrency=args.max_concurrency, frames=frames_bound, duration_s=args.duration, warmup=args.warmup,
        rounds=args.rounds,
        timeout_s=args.timeout, ready_timeout_s=args.ready_timeout, seed=args.seed,
        modes=tuple(m.strip() for m in args.modes.split(",") if m.strip()),
    )
    config.check()
    if args.frames_dir and not Path(args.frames_dir).is_dir():  # before waiting on the server
        raise FileNotFoundError(f"--frames-dir: {args.frames_dir} is not a directory")
    try:
        wait_for_ready(args.url, args.ready_timeout)
    except ServerUnavailable as exc:
        raise ValueError(f"--url: {exc}") from None
    import httpx

    from bluevla.clients.policy_client import API_KEY_ENV, INFO_PATH, auth_headers, http_base

    with httpx.Client(base_url=http_base(args.url), timeout=10.0, trust_env=False, headers=auth_headers()) as client:
        response = client.get(INFO_PATH)
        if response.status_code in (401, 403):
            raise ValueError(f"--url: {args.url} refused {INFO_PATH} ({response.status_code}): set {API_KEY_ENV} "
                             "to the server's API key")
        info = response.json()
    image_size = tuple(info.get("image_size", (512, 1024)))
    frames, source = load_frames(frames_dir=args.frames_dir, source=args.source, count=args.distinct_frames,
                                 image_size=image_size, seed=args.seed)
    if args.protocol == "http" and args.fmt == "json":
        frames = as_png(frames)

    bars: dict[str, tqdm] = {}

    def on_frame(mode: str) -> None:
        if mode not in bars:
            for bar in bars.values():
                bar.close()
            bars[mode] = tqdm(total=config.frames, desc=f"loadtest {mode}", unit="frame", file=sys.stderr,
                              leave=False)
        bars[mode].update()

    try:
        if mix is not None:
            report = asyncio.run(run_mix(config, frames, mix, on_frame))
        else:
            report = asyncio.run(run_loadtest(config, frames, on_frame))
    finally:
        for bar in bars.values():
            bar.close()
    report["frames_source"] = source
    print(format_mix_table(report) if mix is not None else format_table(report))
    if args.json:
        write_json(report, args.json)
    if args.plot:
        write_plot(report, args.plot)
    return 0
