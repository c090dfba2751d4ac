"""The mixed workload, `bluevla loadtest --mix language=1,direct=3`: classes of closed-loop sessions, each class
forcing one mode, sending at the same time; and for comparison each class alone. Both are interleaved in rounds
(each class alone, then all together, every round) so background drift hits them alike. Per class: throughput
and client latency percentiles alone and mixed, and their ratios: how much the language sessions slow the direct
ones beside them (head-of-line blocking) and what batching gives the language ones.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import asdict, replace

from bluevla.clients.loadtest.frames import LoadFrame
from bluevla.clients.loadtest.runner import LoadtestConfig, _PassRunner, open_client
from bluevla.clients.protocol import MODES


def parse_mix(text: str) -> dict[str, int]:
    """"language=1,direct=3" → {"language": 1, "direct": 3}; a clear error naming --mix otherwise."""
    mix: dict[str, int] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        mode, sep, count = part.partition("=")
        mode = mode.strip()
        if not sep or mode not in MODES:
            raise ValueError(f"--mix: expected MODE=SESSIONS with MODE one of {'|'.join(MODES)}, got {part!r}")
        if mode in mix:
            raise ValueError(f"--mix: {mode} given twice")
        try:
            mix[mode] = int(count)
        except ValueError:
            raise ValueError(f"--mix: {mode}'s session count must be an integer, got {count!r}") from None
        if mix[mode] < 1:
            raise ValueError(f"--mix: {mode} needs at least one session, got {mix[mode]}")
    if not mix:
        raise ValueError("--mix: give at least one class, e.g. language=1,direct=3")
    return mix


async def run_mix(config: LoadtestConfig, frames: list[LoadFrame], mix: dict[str, int],
                  on_frame: Callable[[str], None] | None = None) -> dict:
    """Every class alone and all classes together, `config.rounds` times, `config.duration_s / rounds` seconds
    each → the report (per class: `alone`, `mixed` pass summaries and `ratios`)."""
    if config.duration_s is None:
        raise ValueError("--mix needs --duration: the classes must stop together, which a frame count cannot do")
    if config.open_loop:
        raise ValueError("--mix is closed loop: it cannot be combined with --rate")
    config = replace(config, frames=None, modes=tuple(mix))
    config.check()
    if not frames:
        raise ValueError("no frames to send")
    tick = on_frame or (lambda cls: None)
    classes = list(mix)
    alone = {c: _PassRunner(replace(config, sessions=mix[c]), frames, c, lambda c=c: tick(c)) for c in classes}
    mixed = {c: _PassRunner(replace(config, sessions=mix[c]), frames, c, lambda c=c: tick(c)) for c in classes}
    pools: dict[tuple[str, str], list] = {}
    try:
        for c in classes:
            for phase in ("alone", "mixed"):
                pools[phase, c] = [await open_client(config) for _ in range(mix[c])]
            await alone[c].warm_up(pools["alone", c][0])
        for r in range(config.rounds):
            for c in classes:
                await alone[c].run_round(pools["alone", c], r)
            await asyncio.gather(*(mixed[c].run_round(pools["mixed", c], r) for c in classes))
    finally:
        for pool in pools.values():
            for client in pool:
                await client.close()
    report: dict = {"config": {**asdict(config), "modes": classes}, "mix": mix,
                    "server": pools["alone", classes[0]][0].metadata, "frames_source": None, "classes": {}}
    for c in classes:
        a, m = alone[c].record.summary(), mixed[c].record.summary()
        report["classes"][c] = {"sessions": mix[c], "alone": a, "mixed": m, "ratios": _ratios(a, m)}
    return report


def _ratios(alone: dict, mixed: dict) -> dict[str, float | None]:
    """mixed ÷ alone: latency percentiles (1.0 = unaffected by the other classes) and throughput."""
    out: dict[str, float | None] = {}
    for key in ("p50", "p90", "p99"):
        a, m = alone["latency_ms"].get(key), mixed["latency_ms"].get(key)
        out[f"latency_{key}"] = m / a if a and m is not None else None
    ta, tm = alone["throughput"], mixed["throughput"]
    out["throughput"] = tm / ta if ta else None
    return out


def format_mix_table(report: dict) -> str:
    header = f"{'class':<10}{'sessions':>9}{'phase':>7}{'frames':>7}{'errors':>7}{'thru/s':>8}" \
             f"{'p50':>9}{'p90':>9}{'p99':>9}{'ovh p50':>9}"
    lines = [header, "-" * len(header)]
    for c, entry in report["classes"].items():
        for phase in ("alone", "mixed"):
            p = entry[phase]
            lat = p["latency_ms"]
            lines.append(f"{c:<10}{entry['sessions']:>9}{phase:>7}{p['frames']:>7}{p['errors']:>7}"
                         f"{p['throughput']:>8.2f}{_ms(lat.get('p50')):>9}{_ms(lat.get('p90')):>9}"
                         f"{_ms(lat.get('p99')):>9}{_ms(p['overhead_ms'].get('p50')):>9}")
        r = entry["ratios"]
        lines.append(f"{'':<10}{'':>9}{'ratio':>7}{'':>7}{'':>7}{_x(r['throughput']):>8}{_x(r['latency_p50']):>9}"
                     f"{_x(r['latency_p90']):>9}{_x(r['latency_p99']):>9}")
    lines.append("(client latency ms; ratio: mixed ÷ alone; alone: the class's sessions with nothing else running)")
    return "\n".join(lines)


def _ms(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def _x(v) -> str:
    return "-" if v is None else f"{v:.2f}x"
