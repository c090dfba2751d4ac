"""The loop's moving parts: one closed-loop episode per folder, resumable (servers: clients/serve_process.py).

Each episode (phase, config, scenario, seed, route) is one `bluevla sim` run of one route (the runner API, in
process) in its own folder, `OUT/<phase>/<config>/<scenario>/s<seed>/r<route>/`. The runner writes results.json,
manifest.json, steps.jsonl, then summary.json last; an episode whose summary.json says it drove (no service
error) is complete and is skipped on resume, so a crash loses at most the episodes being driven (one, or
`--clients` of them). `started.json`
(wall-clock time of the attempt) is written before each attempt: feature rows recorded before it belong to an
earlier, interrupted attempt (`loop_labels`).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bluevla.clients.serve_process import ServeProcess, free_port

STARTED = "started.json"
SUMMARY = "summary.json"


@dataclass(frozen=True)
class Episode:
    phase: str  # collect | eval
    config: str  # folder-safe name of the configuration (mode or gate), e.g. "language", "speed_8.5"
    scenario: str
    seed: int
    route: int  # episode index: the same route in every mode and seed

    def folder(self, out: Path) -> Path:
        return Path(out) / self.phase / self.config / self.scenario / f"s{self.seed}" / f"r{self.route}"


@dataclass(frozen=True)
class EpisodeStats:
    """What the report needs of one driven episode."""

    route_id: str
    scenario: str
    seed: int
    success: bool
    driving_score: float  # the route's composed score, 0..100
    status: str
    frames: int
    language_frames: int
    model_ms: list[float]  # per frame: the policy's compute on the server (server_timing total_ms)
    loop_ms: list[float]  # per frame: the whole agent step, simulator included


def is_complete(folder: Path) -> bool:
    """summary.json present (the runner writes it last) and its one route drove without a service error."""
    path = Path(folder) / SUMMARY
    if not path.is_file():
        return False
    try:
        routes = json.loads(path.read_text()).get("routes") or []
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return False
    return len(routes) == 1 and not routes[0].get("error")


def started_at(folder: Path) -> float:
    """Unix time the episode's last attempt started (0 when never started)."""
    path = Path(folder) / STARTED
    return float(json.loads(path.read_text())["time"]) if path.is_file() else 0.0


def drive(episode: Episode, out: Path, url: str, *, mode: str, max_steps: int | None, record: bool = False,
          features: Path | None = None, timeout_s: float = 120.0, in_process: bool = True) -> Path:
    """Drive one episode through the service at `url`; returns its folder. A service failure (the route ends as
    'Agent crashed') leaves the episode incomplete and raises RuntimeError naming it. `in_process=False` runs it
    as a `bluevla sim` process of its own (several at once, each with its own simulator and interpreter)."""
    from bluevla.clients.sim.results import write_json
    from bluevla.clients.sim.runner import SimSettings, run

    folder = episode.folder(out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / SUMMARY).unlink(missing_ok=True)
    write_json(folder / STARTED, {"time": time.time()})
    settings = SimSettings(url=url, scenario=episode.scenario, out=folder, episodes=1, first_episode=episode.route,
                           seed=episode.seed, mode=mode, max_steps=max_steps, record=record,
                           features=features if record else None, timeout_s=timeout_s, ready_timeout_s=60.0)
    summary = run(settings, progress=False) if in_process else _run_sim_process(settings)
    error = summary["routes"][0].get("error")
    if error:
        (folder / SUMMARY).unlink(missing_ok=True)  # not complete: the next run drives it again
        raise RuntimeError(f"{folder}: the service failed during the episode ({error})")
    return folder


def _run_sim_process(settings: Any) -> dict:
    """`bluevla sim` for one route in a child process (stopped with the loop); its summary.json, or RuntimeError
    with the tail of its output when it wrote none."""
    s = settings
    argv = [sys.executable, "-m", "bluevla.service.cli", "sim", "--url", s.url, "--scenario", s.scenario,
            "--out", str(s.out), "--episodes", "1", "--first-episode", str(s.first_episode), "--seed", str(s.seed),
            "--mode", s.mode, "--timeout", repr(s.timeout_s), "--ready-timeout", repr(s.ready_timeout_s),
            "--no-progress"]
    if s.max_steps is not None:
        argv += ["--max-steps", str(s.max_steps)]
    if s.record:
        argv += ["--record", "--features", str(s.features)]
    done = subprocess.run(argv, capture_output=True, text=True, check=False)
    path = Path(s.out) / SUMMARY
    if not path.is_file():
        tail = (done.stdout + done.stderr)[-2000:]
        raise RuntimeError(f"{s.out}: bluevla sim exited {done.returncode} without a summary\n{tail}")
    return json.loads(path.read_text())


def read_stats(folder: Path) -> EpisodeStats:
    """The stats of a complete episode folder."""
    from bluevla.models.toolkit.outcomes import load_results

    folder = Path(folder)
    (record,) = load_results(folder / "results.json").records
    summary = json.loads((folder / SUMMARY).read_text())
    steps = [json.loads(line) for line in (folder / "steps.jsonl").read_text().splitlines() if line.strip()]
    return EpisodeStats(
        route_id=record.route_id, scenario=summary["scenario"], seed=int(summary["seed"]), success=record.success,
        driving_score=record.score_composed, status=record.status, frames=len(steps),
        language_frames=sum(bool(s["language"]) for s in steps),
        model_ms=[float(s["server_ms"]) for s in steps],
        loop_ms=[float(s.get("loop_ms", float("nan"))) for s in steps])


def serve_args(backbone: str, *, device: str | None = None, extra: list[str] | None = None) -> list[str]:
    """The flags every server of the loop gets, plus `extra` (gate, threshold, recording)."""
    args = ["--backbone", backbone, "--log-level", "warning"]
    if device is not None:
        args += ["--device", device]
    return args + list(extra or [])


def mean(values: list[float]) -> float | None:
    """Mean of the finite values, None when there are none."""
    finite = [v for v in values if v == v and abs(v) != float("inf")]
    return sum(finite) / len(finite) if finite else None


__all__ = ["Episode", "EpisodeStats", "ServeProcess", "drive", "free_port", "is_complete", "mean", "read_stats",
           "serve_args", "started_at"]

