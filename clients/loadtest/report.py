"""The load-test report as a console table, a JSON file and a latency-distribution plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def format_table(report: dict) -> str:
    """Per pass: frames, errors, ρ, FPS, throughput, client and server latency (ms); then the speedups."""
    header = (f"{'pass':<9}{'frames':>7}{'errors':>7}{'act.ratio':>10}{'fps':>7}{'thru/s':>8}"
              f"{'mean':>9}{'p50':>9}{'p90':>9}{'p99':>9}{'srv mean':>10}{'srv p50':>9}{'srv p99':>9}{'ovh':>7}")
    lines = [header, "-" * len(header)]
    for mode, p in report["passes"].items():
        lat, srv = p["latency_ms"], p["server_latency_ms"]
        ratio = "-" if p["activation_ratio"] is None else f"{p['activation_ratio']:.3f}"
        lines.append(
            f"{mode:<9}{p['frames']:>7}{p['errors']:>7}{ratio:>10}{p['fps']:>7.2f}{p['throughput']:>8.2f}"
            f"{_ms(lat['mean']):>9}{_ms(lat['p50']):>9}{_ms(lat['p90']):>9}{_ms(lat['p99']):>9}"
            f"{_ms(srv['mean']):>10}{_ms(srv['p50']):>9}{_ms(srv['p99']):>9}{_ms(p['queue_ms']['mean']):>7}"
            f"{_ms(p['overhead_ms']['mean']):>7}"
            f"{_ms(p.get('tokens_per_language_frame')):>9}")
    lines.append("(ms; mean..p99: client side, send → reply; srv: the server's own time, receive → reply (server_timing"
                 " request_ms); queue: mean wait for the worker, inside srv; ovh: mean client − srv, i.e. transport and"
                 " (de)serialisation; tok/lang: generated tokens per language frame)")
    retries = {mode: p["retries"] for mode, p in report["passes"].items() if "retries" in p}
    if retries:
        lines.append("client retries (sent again at once on a fresh connection, the first try had no reply): "
                     + ", ".join(f"{mode} {n}" for mode, n in retries.items()))
    if report.get("speedup") is not None:
        rho = report["passes"]["gate"]["activation_ratio"]
        lines.append(f"speedup (mean language / mean gate): {report['speedup']:.2f}x   "
                     f"ideal at rho={rho:.3f}: {report['ideal_speedup']:.2f}x   "
                     f"server-side: {report['server_speedup']:.2f}x (ideal {report['server_ideal_speedup']:.2f}x)")
        if report.get("paired_ideal_speedup") is not None:
            lines.append(f"ideal frame by frame (each frame's own language and direct cost): "
                         f"{report['paired_ideal_speedup']:.2f}x")
    for mode, counts in report.get("server_frames", {}).items():
        p = report["passes"][mode]
        client_frames = p["frames"] + p["warmup_frames"]
        client_language = p["language_frames"] + p["warmup_language_frames"]
        lines.append(f"server /metrics, {mode} pass: {counts['frames']:.0f} frames "
                     f"({counts['language_frames']:.0f} language) vs client {client_frames} ({client_language})"
                     " incl. warm-up")
    return "\n".join(lines)


def write_json(report: dict, path: str | Path) -> None:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, allow_nan=False, default=float) + "\n")


def write_plot(report: dict, path: str | Path) -> None:
    """PNG: client latency histogram per pass (log-spaced bins) and the empirical CDFs, client and server."""
    import matplotlib  # lazy: only --plot needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = report["samples"]
    values = [np.asarray(s["client_ms"], float) for s in samples.values() if s["client_ms"]]
    if not values:
        raise ValueError("--plot: no successful frames to plot")
    lo, hi = max(min(v.min() for v in values), 0.1), max(v.max() for v in values)
    bins = np.geomspace(lo * 0.9, hi * 1.1, 40)
    fig, (hist_ax, cdf_ax) = plt.subplots(1, 2, figsize=(12, 4.5))
    colours = {"gate": "tab:blue", "language": "tab:orange", "direct": "tab:green"}
    for mode, s in samples.items():
        client = np.sort(np.asarray(s["client_ms"], float))
        if not client.size:
            continue
        colour = colours.get(mode)
        mean = report["passes"][mode]["latency_ms"]["mean"]
        hist_ax.hist(client, bins=bins, histtype="step", linewidth=1.8, color=colour,
                     label=f"{mode} (mean {mean:.0f} ms)")
        cdf = np.arange(1, client.size + 1) / client.size
        cdf_ax.step(client, cdf, where="post", color=colour, label=f"{mode} client")
        server = np.sort(np.asarray(s["server_ms"], float))
        server = server[np.isfinite(server)]
        if server.size:
            cdf_ax.step(server, np.arange(1, server.size + 1) / server.size, where="post", color=colour,
                        linestyle="--", label=f"{mode} server")
    for ax in (hist_ax, cdf_ax):
        ax.set_xscale("log")
        ax.set_xlabel("latency per frame (ms)")
        ax.legend(fontsize=8)
    hist_ax.set_ylabel("frames")
    cdf_ax.set_ylabel("fraction of frames ≤ latency")
    title = "bluevla loadtest"
    if report.get("speedup") is not None:
        title += f": speedup {report['speedup']:.2f}x (ideal {report['ideal_speedup']:.2f}x)"
    fig.suptitle(title)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
