"""The loop's report: one row per gate in the shape of BLUE's Table 5 (gate, language ratio, DS, SR, model latency
per frame) plus the loop time per agent step, as report.json, report.md and a plot (PNG with matplotlib, else a
hand-written SVG).

Per row, over its evaluation episodes: language ratio = language frames / frames; DS = mean driving score of the
routes (0..100); SR = percent of routes that succeed (Bench2Drive's rule); model ms/frame = mean over frames of the
server's compute for the frame (`server_timing.total_ms`); loop ms/tick = mean over frames of the whole agent step
(render, request, controller and simulator over the step's physics ticks; `bluevla sim`'s `loop_ms`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bluevla.models.toolkit.loop_runs import EpisodeStats, mean

COLUMNS = (("gate", "gate"), ("language_ratio", "language ratio"), ("driving_score", "DS"),
           ("success_rate", "SR %"), ("model_ms_per_frame", "model ms/frame"), ("loop_ms_per_tick", "loop ms/tick"),
           ("episodes", "routes"))


def row(gate: str, kind: str, episodes: list[EpisodeStats], *, threshold: float | None = None, note: str = "",
        composed: bool = False) -> dict[str, Any]:
    """One table row from its episodes (module docstring); an empty list is a row that did not run."""
    frames = sum(e.frames for e in episodes)
    values: dict[str, Any] = {
        "gate": gate, "kind": kind, "threshold": threshold, "episodes": len(episodes), "frames": frames,
        "composed": composed, "status": "ok" if episodes else "not run", "note": note,
        "language_ratio": sum(e.language_frames for e in episodes) / frames if frames else None,
        "driving_score": mean([e.driving_score for e in episodes]),
        "success_rate": 100.0 * mean([float(e.success) for e in episodes]) if episodes else None,
        "model_ms_per_frame": mean([v for e in episodes for v in e.model_ms]),
        "loop_ms_per_tick": mean([v for e in episodes for v in e.loop_ms]),
    }
    return values


def _cell(name: str, value: Any) -> str:
    if value is None:
        return "–"
    if name == "language_ratio":
        return f"{value:.3f}"
    if name in ("driving_score", "success_rate"):
        return f"{value:.1f}"
    if name in ("model_ms_per_frame", "loop_ms_per_tick"):
        return f"{value:.0f}"
    return str(value)


def markdown(report: dict[str, Any]) -> str:
    cfg, seeds = report["config"], report["seeds"]
    lines = [
        "# bluevla loop",
        "",
        f"Backbone `{cfg['backbone']}`; scenarios {', '.join(cfg['scenarios'])}; {cfg['routes']} route(s) each; "
        f"collection seeds {_seeds(seeds['collection'])} (language and direct), evaluation seeds "
        f"{_seeds(seeds['evaluation'])}; max steps per route {cfg['max_steps'] or 'the route time limit'}; "
        f"θ = {cfg['threshold']}; wall time {report['wall_s']:.0f} s"
        + (f" ({report['wall_s_total']:.0f} s over the folder's {report['runs_of_folder']} runs)"
           if report.get("runs_of_folder", 1) > 1 else "") + ".",
        "",
        "| " + " | ".join(title for _, title in COLUMNS) + " |",
        "| --- | " + " | ".join("---:" for _ in COLUMNS[1:]) + " |",
    ]
    for r in report["rows"]:
        lines.append("| " + " | ".join(_md(_cell(name, r[name])) for name, _ in COLUMNS) + " |")
    found = findings(report["rows"])
    if found:
        lines += ["", "Findings (driving score, learned gate against its baselines):"]
        lines += [f"- {_md(f)}" for f in found]
    lines += ["", "Notes:"]
    for r in report["rows"]:
        if r["note"] and r["kind"] != "mlp":  # the learned gate's line follows
            lines.append(f"- {r['gate']}: {r['note']}")
    training, labels = report["training"], report["labels"]
    lines.append(f"- labels: {labels['n_rows']} rows ({labels['positive_rows']} positive), route labels "
                 f"{_route_labels(labels)}; labels sha256 {labels['labels_sha256'][:16]}…")
    if training["status"] != "trained":
        lines.append(f"- learned gate: **not trained**: {training['reason']}")
    else:
        lines.append(f"- learned gate: {training['gate']} (sha256 {training['sha256'][:16]}…), θ = "
                     f"{training['threshold']}, trained on {training['frames']} rows")
    sens = report.get("sensitivity")
    trained = [r for r in (sens or {}).get("rows", [])[1:] if r.get("status") == "trained"]
    if trained:
        worst = min(trained, key=lambda r: r["agreement"])
        lines.append(f"- label sensitivity (labels/sensitivity.md): over {len(trained)} one-parameter variants of "
                     f"the frame labels, the retrained gate's decisions agree with the learned gate's on "
                     f"{100 * worst['agreement']:.1f}–{100 * max(r['agreement'] for r in trained):.1f} % of "
                     f"{sens['fixed_frames']} frames (least: {worst['parameter']} = {worst['value']}); language "
                     f"ratio {min(r['ratio'] for r in trained):.3f}–{max(r['ratio'] for r in trained):.3f}; rank "
                     f"correlation with the learned gate ≥ {min(r['rank_correlation'] or 0 for r in trained):.3f}")
    lines += ["- model ms/frame: the server's compute per frame; loop ms/tick: the whole agent step (render, "
              "request, control and physics), both means over frames.",
              "", f"![language ratio vs success rate]({report['plot']})", ""]
    return "\n".join(lines)


def findings(rows: list[dict[str, Any]]) -> list[str]:
    """The issue's question in words, per learned row that ran: does it beat random at its ratio and every
    kinematic gate in driving score? (A learned gate that never takes language is said to be one.)"""
    kinematic = [r for r in rows if r["kind"] in ("speed", "acceleration", "steering") and r["status"] == "ok"]
    out = []
    for learned in (r for r in rows if r["kind"] == "mlp" and r["status"] == "ok"):
        paired = next((r for r in rows if r.get("paired_with") == learned["gate"] and r["status"] == "ok"), None)
        rivals = ([paired] if paired else []) + kinematic
        beaten = [r for r in rivals if learned["driving_score"] > r["driving_score"]]
        text = (f"{learned['gate']}: DS {learned['driving_score']:.1f} at language ratio "
                f"{learned['language_ratio']:.3f}; random at that ratio "
                + (f"{paired['driving_score']:.1f}" if paired else "not run")
                + (f", kinematic gates {min(r['driving_score'] for r in kinematic):.1f}–"
                   f"{max(r['driving_score'] for r in kinematic):.1f}" if kinematic else ""))
        if not rivals:
            verdict = "nothing to compare with"
        elif len(beaten) == len(rivals):
            verdict = "it beats them all"
        else:
            verdict = f"it does **not** beat {len(rivals) - len(beaten)} of the {len(rivals)}"
        if learned["language_ratio"] == 0.0:
            verdict += " (it took language on no frame: its probability stayed below θ everywhere)"
        out.append(f"{text}: {verdict}.")
    return out


def _md(text: str) -> str:
    return text.replace("|", "\\|")  # a literal bar inside a markdown table cell


def _seeds(seeds: list[int]) -> str:
    return ", ".join(map(str, seeds)) if len(seeds) <= 4 else f"{seeds[0]}–{seeds[-1]} ({len(seeds)})"


def _route_labels(labels: dict[str, Any]) -> str:
    values = [v["label"] for v in labels["route_labels"].values()]
    return f"{sum(values)} of {len(values)} positive" if values else "none"


def write_plot(report: dict[str, Any], stem: Path) -> Path:
    """Success rate and model latency against the language ratio, one point per row that ran."""
    points = [r for r in report["rows"] if r["language_ratio"] is not None]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        path = stem.with_suffix(".svg")
        path.write_text(_svg(points))
        return path
    path = stem.with_suffix(".png")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, key, label in ((axes[0], "driving_score", "driving score"), (axes[1], "success_rate", "success rate %"),
                           (axes[2], "model_ms_per_frame", "model ms per frame")):
        for r in points:
            if r[key] is None:
                continue
            ax.scatter(r["language_ratio"], r[key], marker="*" if r["kind"] == "mlp" else "o",
                       s=120 if r["kind"] == "mlp" else 30)
            ax.annotate(r["gate"], (r["language_ratio"], r[key]), fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
        ax.set_xlabel("language ratio")
        ax.set_ylabel(label)
        ax.set_xlim(-0.05, 1.05)
        if key != "model_ms_per_frame":
            ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    fig.suptitle(f"bluevla loop: {report['config']['backbone']}, evaluation seeds "
                 f"{_seeds(report['seeds']['evaluation'])}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _svg(points: list[dict[str, Any]]) -> str:
    """Success rate against language ratio, drawn by hand (no matplotlib)."""
    w, h, pad = 520, 360, 50
    x = lambda v: pad + v * (w - 2 * pad)  # noqa: E731
    y = lambda v: h - pad - v / 100.0 * (h - 2 * pad)  # noqa: E731
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" '
             'font-size="10">', f'<rect width="{w}" height="{h}" fill="white"/>',
             f'<line x1="{pad}" y1="{h - pad}" x2="{w - pad}" y2="{h - pad}" stroke="black"/>',
             f'<line x1="{pad}" y1="{pad}" x2="{pad}" y2="{h - pad}" stroke="black"/>',
             f'<text x="{w / 2}" y="{h - 12}" text-anchor="middle">language ratio</text>',
             f'<text x="14" y="{h / 2}" transform="rotate(-90 14 {h / 2})" text-anchor="middle">success rate %</text>']
    for tick in (0.0, 0.5, 1.0):
        parts.append(f'<text x="{x(tick)}" y="{h - pad + 14}" text-anchor="middle">{tick:g}</text>')
    for tick in (0, 50, 100):
        parts.append(f'<text x="{pad - 6}" y="{y(tick) + 3}" text-anchor="end">{tick}</text>')
    for r in points:
        if r["success_rate"] is None:
            continue
        cx, cy = x(r["language_ratio"]), y(r["success_rate"])
        colour = "crimson" if r["kind"] == "mlp" else "steelblue"
        parts.append(f'<circle cx="{cx:.1f}" cy="{cy:.1f}" r="4" fill="{colour}"/>')
        parts.append(f'<text x="{cx + 5:.1f}" y="{cy - 5:.1f}">{_escape(r["gate"])}</text>')
    return "\n".join(parts + ["</svg>", ""])


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def write_report(report: dict[str, Any], out: Path) -> None:
    """report.json, report.md and the plot into `out`."""
    from bluevla.clients.sim.results import write_json

    plot = write_plot(report, Path(out) / "report")
    report["plot"] = plot.name
    write_json(Path(out) / "report.json", report)
    (Path(out) / "report.md").write_text(markdown(report))


def format_table(report: dict[str, Any]) -> str:
    """The console table."""
    widths = (34, 14, 7, 7, 15, 13, 7)
    lines = ["".join(f"{title:<{wd}}" if i == 0 else f"{title:>{wd}}" for i, ((_, title), wd)
                     in enumerate(zip(COLUMNS, widths)))]
    for r in report["rows"]:
        lines.append("".join(f"{_cell(name, r[name]):<{wd}}" if i == 0 else f"{_cell(name, r[name]):>{wd}}"
                             for i, ((name, _), wd) in enumerate(zip(COLUMNS, widths))))
    return "\n".join(lines)


__all__ = ["COLUMNS", "format_table", "markdown", "row", "write_plot", "write_report"]
