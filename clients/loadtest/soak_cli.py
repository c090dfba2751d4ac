"""`bluevla soak`: registration, and the handler (it imports the soak machinery when it runs); with
`--serve-backbone` it starts its own `bluevla serve` on 127.0.0.1 and stops it by its PID."""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
from pathlib import Path

DESCRIPTION = """\
A soak test (a benchmark, not part of `make test`): --minutes N of mixed traffic against one service. Closed-loop
sessions, one request in flight each, over HTTP msgpack, HTTP JSON and the WebSocket, cycling through the gate,
language and direct modes, with a sprinkling of client mistakes (a 4xx is expected: counted as expected_4xx, not as
errors) and of requests dropped mid-way. The server's RSS is sampled (from /proc when its PID is known, else from
its /metrics) and this client's; latency p50/p99 per branch and throughput per window. The JSON report has the
counts by kind and status, the errors (5xx, lost connections, timeouts), RSS first/peak/last and its growth after
the warm-up, the latency drift (last / first window after the warm-up) and the verdict against the goals: no error
and server RSS growth below 5 %. Exit status 1 when a goal is missed."""


def register(subparsers) -> None:
    p = subparsers.add_parser("soak", help="soak test: N minutes of mixed traffic, RSS, errors, latency drift",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    target = p.add_mutually_exclusive_group()
    target.add_argument("--url", help="a running service (default http://127.0.0.1:8000)")
    target.add_argument("--serve-backbone", metavar="NAME",
                        help="start `bluevla serve --backbone NAME` on 127.0.0.1 for the soak, stopped by its PID")
    p.add_argument("--serve-log", help="with --serve-backbone: the server's output (default: beside --json)")
    p.add_argument("--server-pid", type=int, help="read a local server's RSS from /proc/PID (else: its /metrics)")
    load = p.add_argument_group("traffic")
    load.add_argument("--minutes", type=float, required=True, help="how long the traffic runs")
    load.add_argument("--sessions", type=int, default=3, help="closed-loop sessions (default %(default)s)")
    load.add_argument("--transports", default="http-msgpack,http-json,ws",
                      help="session k speaks the k-th of these, round robin (default %(default)s)")
    load.add_argument("--modes", default="gate,language,direct", help="modes each session cycles through")
    load.add_argument("--bad-fraction", type=float, default=0.05, help="share of client mistakes (default 0.05)")
    load.add_argument("--disconnect-fraction", type=float, default=0.02,
                      help="share of requests dropped mid-way (default 0.02)")
    load.add_argument("--think-ms", type=float, default=0.0, help="pause between a session's requests (default 0)")
    load.add_argument("--timeout", type=float, default=60.0, help="seconds per reply before it is an error")
    load.add_argument("--ready-timeout", type=float, default=300.0, help="seconds to wait for /readyz")
    load.add_argument("--seed", type=int, default=0, help="frames and request draws")
    src = p.add_argument_group("frames")
    src.add_argument("--frames-dir", help="directory of .png/.jpg/.npy frames (as bluevla loadtest)")
    src.add_argument("--source", choices=("auto", "sim", "synthetic"), default="synthetic",
                     help="without --frames-dir (default %(default)s)")
    src.add_argument("--distinct-frames", type=int, default=16, help="frames to cycle through (default %(default)s)")
    out = p.add_argument_group("measurement and output")
    out.add_argument("--window-s", type=float, default=60.0, help="latency/throughput window (default 60)")
    out.add_argument("--warmup-s", type=float,
                     help="RSS growth and drift are measured after this (default: a window, at most half the run)")
    out.add_argument("--rss-interval-s", type=float, default=5.0, help="RSS sampling period (default 5)")
    out.add_argument("--json", help="write the report here")
    out.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


@contextlib.contextmanager
def local_server(backbone: str, log: Path, ready_timeout_s: float):
    """`bluevla serve --backbone BACKBONE` on 127.0.0.1 and a free port; yields (URL, PID) once /readyz is 200;
    stops it by its PID afterwards (SIGTERM, the drain; SIGKILL after 60 s), or the kernel does if the soak dies."""
    from bluevla.clients.serve_process import ServeProcess

    server = ServeProcess(["--backbone", backbone, "--log-level", "warning"], log, ready_timeout_s=ready_timeout_s)
    try:
        server.start()
    except RuntimeError as exc:
        raise ValueError(f"--serve-backbone {backbone}: {exc}") from None
    try:
        yield server.url, server.proc.pid
    finally:
        server.stop()


def _progress_bar(duration_s: float):
    """A callback drawing a tqdm bar over the run's seconds, and a close function."""
    from tqdm import tqdm

    bar = tqdm(total=round(duration_s), desc="soak", file=sys.stderr, leave=False,
               bar_format="{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} s [{elapsed}]{postfix}")

    def update(status: dict) -> None:
        bar.n = min(round(status["elapsed_s"]), bar.total)
        rss = status["server_rss_mb"]
        bar.set_postfix_str(f"req {status['requests']} err {status['errors']} 4xx {status['expected_4xx']} "
                            f"srv {'-' if rss is None else f'{rss:.0f} MB'}")

    return update, bar.close


def run(args: argparse.Namespace) -> int:
    import asyncio
    from dataclasses import asdict, replace

    import httpx

    from bluevla.clients.loadtest.frames import as_png, load_frames
    from bluevla.clients.loadtest.report import write_json
    from bluevla.clients.loadtest.soak import SoakConfig, run_soak
    from bluevla.clients.loadtest.soak_report import build_report, format_summary
    from bluevla.clients.policy_client import (
        INFO_PATH,
        ClientError,
        ServerUnavailable,
        auth_headers,
        http_base,
        wait_for_ready,
    )

    window_s = args.window_s
    warmup_s = min(window_s, args.minutes * 30.0) if args.warmup_s is None else args.warmup_s
    config = SoakConfig(
        url=args.url or "http://127.0.0.1:8000", duration_s=args.minutes * 60.0, sessions=args.sessions,
        transports=tuple(t for t in args.transports.split(",") if t),
        modes=tuple(m for m in args.modes.split(",") if m), bad_fraction=args.bad_fraction,
        disconnect_fraction=args.disconnect_fraction, think_s=args.think_ms / 1000.0, window_s=window_s,
        warmup_s=warmup_s, rss_interval_s=args.rss_interval_s,
        timeout_s=args.timeout, ready_timeout_s=args.ready_timeout, seed=args.seed, server_pid=args.server_pid)
    config.check()  # before a server is started or waited for
    if args.distinct_frames < 1:
        raise ValueError(f"--distinct-frames: must be >= 1, got {args.distinct_frames}")
    if args.frames_dir and not Path(args.frames_dir).is_dir():
        raise FileNotFoundError(f"--frames-dir: {args.frames_dir} is not a directory")

    with contextlib.ExitStack() as stack:
        if args.serve_backbone:
            log = Path(args.serve_log or (Path(args.json).with_suffix(".serve.log") if args.json else
                                          Path(tempfile.mkdtemp(prefix="bluevla-soak-")) / "serve.log"))
            url, pid = stack.enter_context(local_server(args.serve_backbone, log, args.ready_timeout))
            config = replace(config, url=url, server_pid=pid)
        try:
            wait_for_ready(config.url, args.ready_timeout)
        except ServerUnavailable as exc:
            raise ValueError(f"--url: {exc}") from None
        with httpx.Client(base_url=http_base(config.url), timeout=10.0, trust_env=False,
                          headers=auth_headers()) as client:
            info = client.get(INFO_PATH).json()
        frames, source = load_frames(frames_dir=args.frames_dir, source=args.source, count=args.distinct_frames,
                                     image_size=tuple(info.get("image_size", (512, 1024))), seed=args.seed)
        progress, close = _progress_bar(config.duration_s) if not args.no_progress else (None, lambda: None)
        try:
            record = asyncio.run(run_soak(config, frames, as_png(frames), progress))
        except ClientError as exc:  # a session could not connect before the traffic started
            raise ValueError(f"--url: {exc}") from None
        finally:
            close()
    report = build_report({**asdict(config), "frames_source": source, "serve_backbone": args.serve_backbone}, record)
    print(format_summary(report))
    if args.json:
        write_json(report, args.json)
    return 0 if report["goals"]["pass"] else 1
