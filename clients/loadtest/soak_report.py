"""The soak's arithmetic and report: request outcomes and RSS samples → windows, RSS growth, latency drift, goals.

Pure numpy, so it is unit-tested on constructed samples; `loadtest/soak.py` makes the traffic. Growth and drift
are both measured after the warm-up (`warmup_s`, default one window): the baseline RSS is the first sample taken
at or after it, and drift compares the first and the last window that start at or after it.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from bluevla.clients.latency import latency_summary

RSS_GROWTH_LIMIT_PCT = 5.0  # issue 13's goal: RSS growth over the run below this
MIN_DRIFT_SAMPLES = 5  # a window needs this many frames of a branch to anchor that branch's drift
MAX_LISTED_ERRORS = 20  # errors listed one by one in the report (all are counted)
_MB = 2.0**20


@dataclass(frozen=True, slots=True)
class Outcome:
    """One request of the soak and what came of it."""

    t_s: float  # when it was sent, seconds after the soak's start
    transport: str  # http-msgpack | http-json | ws
    kind: str  # frame (a valid observation) | bad (a client mistake, 4xx expected) | disconnect (dropped mid-way)
    case: str  # frame: its mode; bad: the bad-input case; disconnect: dropped | replied (the reply beat the drop)
    status: str  # HTTP (or in-band) status as text, "dropped", or a client error kind (timeout, connection_lost)
    error: str | None = None  # None when the outcome is the expected one; else what went wrong
    branch: str | None = None  # frames: the branch the server took (language | direct)
    client_ms: float = math.nan  # frames: send → reply
    server_ms: float = math.nan  # frames: server_timing request_ms (receive → reply)
    detail: str = ""  # errors: the message


def rss_summary(samples: list[tuple[float, float | None]], warmup_s: float) -> dict:
    """RSS samples (t_s, bytes; None where a sample failed) → MB first, peak, last; the baseline (first sample at
    or after `warmup_s`), growth % (last vs baseline), peak growth %, and the least-squares slope after warm-up."""
    points = [(t, b) for t, b in samples if b is not None]
    out: dict = {"n": len(points), "failed": len(samples) - len(points), "first_mb": None,
                 "peak_mb": None, "last_mb": None, "baseline_mb": None, "baseline_t_s": None, "growth_pct": None,
                 "peak_growth_pct": None, "slope_mb_per_h": None}
    if not points:
        return out
    mb = [(t, b / _MB) for t, b in points]
    out.update(first_mb=mb[0][1], peak_mb=max(v for _, v in mb), last_mb=mb[-1][1])
    after = [(t, v) for t, v in mb if t >= warmup_s]
    if not after:
        return out
    base_t, base = after[0]
    out.update(baseline_mb=base, baseline_t_s=base_t, growth_pct=100.0 * (after[-1][1] - base) / base,
               peak_growth_pct=100.0 * (max(v for _, v in after) - base) / base)
    ts = np.array([t for t, _ in after])
    if len(after) >= 3 and np.ptp(ts) > 0:
        slope_per_s = np.polyfit(ts, np.array([v for _, v in after]), 1)[0]
        out["slope_mb_per_h"] = float(slope_per_s * 3600.0)
    return out


def _last_in(samples: list[tuple[float, float | None]], lo: float, hi: float) -> float | None:
    inside = [b for t, b in samples if lo <= t < hi and b is not None]
    return inside[-1] / _MB if inside else None


def windows(outcomes: list[Outcome], duration_s: float, window_s: float,
            server_rss: list[tuple[float, float | None]], client_rss: list[tuple[float, float | None]]) -> list[dict]:
    """Per window [k·window_s, (k+1)·window_s) of send times: answered frames, throughput, bad requests,
    disconnects, errors, latency per branch (client side), and the last RSS sample in the window (MB)."""
    count = max(1, math.ceil(duration_s / window_s - 1e-9))
    out = []
    for k in range(count):
        lo, end = k * window_s, min((k + 1) * window_s, duration_s)
        hi = end if k < count - 1 else math.inf  # the last window also takes anything sent at the deadline
        inside = [o for o in outcomes if lo <= o.t_s < hi]
        frames = [o for o in inside if o.kind == "frame" and o.error is None]
        out.append({
            "index": k, "start_s": lo, "end_s": end,
            "frames": len(frames), "throughput": len(frames) / (end - lo) if end > lo else 0.0,
            "bad": sum(o.kind == "bad" for o in inside), "disconnects": sum(o.kind == "disconnect" for o in inside),
            "errors": sum(o.error is not None for o in inside),
            "latency_ms": {branch: latency_summary([o.client_ms for o in frames if o.branch == branch])
                           for branch in ("language", "direct")},
            "server_rss_mb": _last_in(server_rss, lo, hi), "client_rss_mb": _last_in(client_rss, lo, hi),
        })
    return out


def latency_drift(window_list: list[dict], warmup_s: float, min_samples: int = MIN_DRIFT_SAMPLES) -> dict:
    """Per branch: last window p50 ÷ first window p50, over the windows that start at or after the warm-up and hold
    at least `min_samples` frames of that branch; all None when fewer than two such windows exist."""
    out = {}
    for branch in ("language", "direct"):
        usable = [w for w in window_list if w["start_s"] >= warmup_s and w["latency_ms"][branch]["n"] >= min_samples]
        if len(usable) < 2:
            out[branch] = {"first_window": None, "last_window": None, "first_p50_ms": None, "last_p50_ms": None,
                           "ratio": None}
            continue
        first, last = (w["latency_ms"][branch]["p50"] for w in (usable[0], usable[-1]))
        out[branch] = {"first_window": usable[0]["index"], "last_window": usable[-1]["index"],
                       "first_p50_ms": first, "last_p50_ms": last, "ratio": last / first if first > 0 else None}
    return out


def goals(errors: int, server_internal_errors: float | None, rss_growth_pct: float | None,
          limit_pct: float = RSS_GROWTH_LIMIT_PCT) -> dict:
    """The issue's goals: no error (client side, and no `internal` error counted by the server) and server RSS
    growth below `limit_pct`. A goal that could not be measured (no RSS, no /metrics) does not pass."""
    errors_ok = errors == 0 and server_internal_errors is not None and server_internal_errors == 0
    rss_ok = rss_growth_pct is not None and rss_growth_pct < limit_pct
    return {"errors": {"value": errors, "server_internal_errors": server_internal_errors, "limit": 0,
                       "pass": errors_ok},
            "rss_growth_pct": {"value": rss_growth_pct, "limit": limit_pct, "pass": rss_ok},
            "pass": errors_ok and rss_ok}


def tally(outcomes: list[Outcome]) -> dict:
    """Requests by kind, status, transport, mode, branch and bad-input case; the expected 4xx; disconnects; errors."""
    def count(items) -> dict:
        return dict(sorted(Counter(items).items()))

    frames = [o for o in outcomes if o.kind == "frame"]
    bad = [o for o in outcomes if o.kind == "bad"]
    drops = [o for o in outcomes if o.kind == "disconnect"]
    errors = [o for o in outcomes if o.error is not None]
    transports = sorted({o.transport for o in outcomes})
    return {
        "requests": {
            "total": len(outcomes), "by_kind": count(o.kind for o in outcomes),
            "by_status": count(o.status for o in outcomes),
            "by_transport": {t: count(o.kind for o in outcomes if o.transport == t) for t in transports},
            "frames_by_mode": count(o.case for o in frames),
            "frames_by_branch": count(o.branch for o in frames if o.branch is not None),
            "bad_by_case": {case: count(o.status for o in bad if o.case == case)
                            for case in sorted({o.case for o in bad})},
        },
        "expected_4xx": sum(o.error is None for o in bad),
        "disconnects": {"sent": len(drops), "dropped": sum(o.case == "dropped" for o in drops),
                        "replied_first": sum(o.case == "replied" for o in drops)},
        "errors": {"total": len(errors), "by_kind": count(o.error for o in errors),
                   "listed": [{"t_s": round(o.t_s, 3), "transport": o.transport, "kind": o.kind, "case": o.case,
                               "status": o.status, "error": o.error, "detail": o.detail[:300]}
                              for o in errors[:MAX_LISTED_ERRORS]]},
        "latency_ms": {branch: latency_summary([o.client_ms for o in frames if o.error is None and o.branch == branch])
                       for branch in ("language", "direct")},
        "server_latency_ms": {branch: latency_summary([o.server_ms for o in frames
                                                       if o.error is None and o.branch == branch])
                              for branch in ("language", "direct")},
    }


@dataclass
class SoakRecord:
    """What one soak run measured; `loadtest/soak.py` fills it, `build_report` turns it into the report."""

    outcomes: list[Outcome]
    server_rss: list[tuple[float, float | None]]  # (t_s, bytes) every rss_interval_s, and one after the end
    client_rss: list[tuple[float, float | None]]
    rss_source: str | None  # proc (the server's /proc/PID/status) | metrics (process_resident_memory_bytes) | None
    elapsed_s: float  # traffic start → the last session done
    counters_before: dict[str, float]  # the server's bluevla_*_total series ("name{labels}" → value), or {}
    counters_after: dict[str, float]
    retries: dict[str, int]  # per transport: frames the clients sent again (first try had no reply)
    server: dict  # the server's metadata (/v1/info)


def counter_deltas(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    """after − before for every series in `after` that moved."""
    return {k: v - before.get(k, 0.0) for k, v in sorted(after.items()) if v != before.get(k, 0.0)}


def build_report(config: dict, record: SoakRecord) -> dict:
    """The JSON report. `config` needs duration_s, window_s, warmup_s and rss_limit_pct."""
    duration, warmup = float(config["duration_s"]), float(config["warmup_s"])
    deltas = counter_deltas(record.counters_before, record.counters_after)
    scraped = bool(record.counters_after)
    internal = deltas.get('bluevla_errors_total{kind="internal"}', 0.0) if scraped else None
    counts = tally(record.outcomes)
    counts["disconnects"]["server_counted"] = (deltas.get("bluevla_client_disconnects_total", 0.0)
                                               if scraped else None)
    server_rss = rss_summary(record.server_rss, warmup)
    window_list = windows(record.outcomes, duration, float(config["window_s"]), record.server_rss, record.client_rss)
    return {
        "config": config,
        "server": record.server,
        "duration_s": record.elapsed_s,
        "planned_duration_s": duration,
        **counts,
        "retries": record.retries,
        "server_counters": deltas,  # /metrics deltas over the run (bluevla_errors_total counts client mistakes too)
        "rss": {"warmup_s": warmup, "growth": "last sample vs the first sample at or after warmup_s",
                "server": {"source": record.rss_source, **server_rss},
                "client": {"source": "proc", **rss_summary(record.client_rss, warmup)},
                "server_samples": [[round(t, 2), b] for t, b in record.server_rss],
                "client_samples": [[round(t, 2), b] for t, b in record.client_rss]},
        "windows": window_list,
        "latency_drift": latency_drift(window_list, warmup),
        "goals": goals(counts["errors"]["total"], internal, server_rss["growth_pct"], float(config["rss_limit_pct"])),
    }


def _num(value: float | None, fmt: str = ".1f") -> str:
    return "-" if value is None else format(value, fmt)


def format_summary(report: dict) -> str:
    """The console summary: counts, RSS, a line per window, drift, and the verdict."""
    req, dis, err = report["requests"], report["disconnects"], report["errors"]
    lines = [f"soak: {report['duration_s']:.0f} s, {req['total']} requests "
             f"({', '.join(f'{k} {n}' for k, n in req['by_kind'].items())}); expected 4xx {report['expected_4xx']}; "
             f"disconnects {dis['sent']} (dropped {dis['dropped']}, "
             f"server counted {_num(dis['server_counted'], '.0f')}); errors {err['total']}"
             + (f" {err['by_kind']}" if err["total"] else "")]
    for who in ("server", "client"):
        r = report["rss"][who]
        lines.append(f"RSS {who} ({r['source'] or 'unavailable'}): first {_num(r['first_mb'])} MB, "
                     f"peak {_num(r['peak_mb'])}, last {_num(r['last_mb'])}; after warm-up "
                     f"(baseline {_num(r['baseline_mb'])} MB at {_num(r['baseline_t_s'], '.0f')} s): growth "
                     f"{_num(r['growth_pct'], '+.2f')} %, peak {_num(r['peak_growth_pct'], '+.2f')} %, slope "
                     f"{_num(r['slope_mb_per_h'], '+.1f')} MB/h")
    header = (f"{'window':>6}{'start s':>9}{'frames':>8}{'thru/s':>8}{'lang p50':>10}{'lang p99':>10}"
              f"{'dir p50':>9}{'dir p99':>9}{'bad':>5}{'drop':>5}{'err':>5}{'srv MB':>9}")
    lines += [header, "-" * len(header)]
    for w in report["windows"]:
        lang, direct = w["latency_ms"]["language"], w["latency_ms"]["direct"]
        lines.append(f"{w['index']:>6}{w['start_s']:>9.0f}{w['frames']:>8}{w['throughput']:>8.2f}"
                     f"{_num(lang['p50']):>10}{_num(lang['p99']):>10}{_num(direct['p50']):>9}{_num(direct['p99']):>9}"
                     f"{w['bad']:>5}{w['disconnects']:>5}{w['errors']:>5}{_num(w['server_rss_mb']):>9}")
    drift = report["latency_drift"]
    lines.append("latency drift (p50, last / first window after warm-up): "
                 + ", ".join(f"{b} {_num(d['ratio'], '.2f')}x" for b, d in drift.items()))
    g = report["goals"]
    verdict = "PASS" if g["pass"] else "FAIL"
    lines.append(f"{verdict}: errors {g['errors']['value']} (server internal "
                 f"{_num(g['errors']['server_internal_errors'], '.0f')}; goal 0), server RSS growth "
                 f"{_num(g['rss_growth_pct']['value'], '+.2f')} % (goal < {g['rss_growth_pct']['limit']:g} %)")
    return "\n".join(lines)
