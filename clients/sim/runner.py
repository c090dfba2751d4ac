"""`bluevla sim`: closed-loop driving on highway-env through the service, in one mode, for N routes of a scenario.

Writes into `--out DIR`:
- `results.json`: the CARLA/Bench2Drive leaderboard merged result file (one record per route; clients/sim/results.py)
- `manifest.json`: the gate toolkit's manifest with this run (`features` = the folder `--features DIR` names, with
  `--record`); `--manifest PATH` also adds the run to a shared manifest, so runs of several modes and seeds can be
  analysed together (`bluevla analyze impact PATH`)
- `steps.jsonl`: one line per agent step (ego state, control, target points, gate decision, latencies)
- `summary.json`: frames, language-activation ratio, client and server latency, driving score, success rate
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from bluevla.clients.latency import latency_summary
from bluevla.clients.protocol import MODES, Mode
from bluevla.clients.sim.results import manifest_entry, results_document, update_manifest, write_json

PROTOCOLS = ("http", "ws")
POLICIES = ("service", "expert", "lane-keeper")  # who decides: the service, or a local privileged driver (expert.py)
CAMERA_HW = (512, 1024)  # SimLingo's front camera (H, W), for runs without a service to ask


@dataclass(frozen=True)
class SimSettings:
    url: str  # service base URL, e.g. http://127.0.0.1:8000
    scenario: str  # a name from bluevla.clients.sim.scenarios.SCENARIOS
    out: Path  # output folder
    episodes: int = 1  # routes to drive: episode indices first_episode … first_episode + episodes − 1
    seed: int = 0  # run seed: traffic of every route
    mode: Mode = "gate"  # gate | language | direct
    max_steps: int | None = None  # per route; reaching it ends the route as a timeout
    record: bool = False  # ask the service to record gate features of every frame
    # where the service writes them (its --record DIR), for the manifest; the service does not say (no local
    # paths in /v1/info), so the one who started both names it
    features: Path | None = None
    video: Path | None = None  # .gif / .mp4 of the first route
    protocol: str = "http"  # http | ws
    first_episode: int = 0
    manifest: Path | None = None  # a shared manifest to add this run to
    timeout_s: float = 120.0  # per reply
    ready_timeout_s: float = 300.0  # waiting for /readyz
    policy: str = "service"  # service | expert | lane-keeper (local: no server, no frames unless --video)
    lane_keeper_speed: float | None = None  # m/s; None: each scenario's reference speed


def check_settings(s: SimSettings) -> None:
    from bluevla.clients.sim.scenarios import get_scenario
    from bluevla.clients.sim.video import check_video_path

    get_scenario(s.scenario)
    if s.mode not in MODES:
        raise ValueError(f"--mode: expected one of {'|'.join(MODES)}, got {s.mode!r}")
    if s.policy not in POLICIES:
        raise ValueError(f"--policy: expected one of {'|'.join(POLICIES)}, got {s.policy!r}")
    if s.policy != "service" and s.record:
        raise ValueError("--record: records the service's gate features; there is no service with --policy "
                         f"{s.policy}")
    if s.features is not None and not s.record:
        raise ValueError("--features: names the folder the service records to; it needs --record")
    if s.protocol not in PROTOCOLS:
        raise ValueError(f"--protocol: expected http or ws, got {s.protocol!r}")
    if s.episodes < 1:
        raise ValueError(f"--episodes: must be >= 1, got {s.episodes}")
    if s.first_episode < 0:
        raise ValueError(f"--first-episode: must be >= 0, got {s.first_episode}")
    if s.max_steps is not None and s.max_steps < 1:
        raise ValueError(f"--max-steps: must be >= 1, got {s.max_steps}")
    if s.video is not None:
        check_video_path(s.video)


def service_info(url: str, timeout_s: float) -> dict[str, Any]:
    """GET /v1/info once the service is ready (also on WebSocket runs: it names the record folder)."""
    import httpx

    from bluevla.clients.policy_client import API_KEY_ENV, INFO_PATH, auth_headers, http_base, wait_for_ready

    wait_for_ready(url, timeout_s)
    with httpx.Client(base_url=http_base(url), timeout=30.0, trust_env=False, headers=auth_headers()) as client:
        response = client.get(INFO_PATH)
        if response.status_code in (401, 403):
            raise ValueError(f"--url: {url} refused {INFO_PATH} ({response.status_code}): set {API_KEY_ENV} to the "
                             "server's API key")
        return response.json()


class LocalPolicy:
    """A privileged driver (expert.py) behind the policy clients' infer/reset/close, plus its `begin` hook."""

    def __init__(self, s: SimSettings) -> None:
        from bluevla.clients.sim.expert import Expert, LaneKeeper

        self.driver = Expert() if s.policy == "expert" else LaneKeeper(s.lane_keeper_speed)
        self.infer, self.begin = self.driver.infer, self.driver.begin

    def reset(self) -> None:
        pass

    def close(self) -> None:
        pass


def open_policy(s: SimSettings) -> Any:
    if s.policy != "service":
        return LocalPolicy(s)
    if s.protocol == "ws":
        from bluevla.clients.ws_client import WebsocketPolicy

        return WebsocketPolicy(s.url, timeout_s=s.timeout_s, ready_timeout_s=s.ready_timeout_s)
    from bluevla.clients.http_client import HttpPolicy

    return HttpPolicy(s.url, timeout_s=s.timeout_s, ready_timeout_s=s.ready_timeout_s)


def run(s: SimSettings, *, progress: bool = True) -> dict[str, Any]:
    """Drive the routes, write the files, return the summary."""
    from tqdm import tqdm

    from bluevla.clients.sim.episode import run_episode
    from bluevla.clients.sim.scenarios import env_config, get_scenario, make_env, route_id
    from bluevla.clients.sim.video import write_video

    check_settings(s)
    scenario = get_scenario(s.scenario)
    local = s.policy != "service"
    info = {"backbone": s.policy} if local else service_info(s.url, s.ready_timeout_s)
    image_size = info.get("image_size") or list(CAMERA_HW)
    camera_hw = (int(image_size[0]), int(image_size[1]))
    camera_view = info.get("camera_view") or "world"  # the view the backbone was trained on
    if s.record and not (info.get("service") or {}).get("recording"):
        raise ValueError(f"--record: the service at {s.url} was started without --record DIR; "
                         "nothing would be recorded")

    out = Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    records, steps_all, summaries = [], [], []
    policy = open_policy(s)
    label = s.mode if not local else s.policy
    bar = tqdm(total=s.episodes, unit="route", desc=f"sim {s.scenario} {label}", disable=not progress)
    try:
        with (out / "steps.jsonl").open("w") as steps_file:
            for k in range(s.episodes):
                episode = s.first_episode + k
                rid = route_id(s.scenario, episode)
                env = make_env(scenario, env_config(scenario, episode, camera_hw, duration_s=1e6,
                                                           camera_view=camera_view))
                try:
                    def on_step(log: Any, episode: int = episode) -> None:
                        bar.set_postfix(route=episode, frame=log.frame, v=f"{log.speed:.1f}",
                                        done=f"{log.completion:.0f}%", lang=int(log.language), refresh=False)
                        bar.refresh()

                    result = run_episode(env, scenario, episode, seed=s.seed, mode=s.mode, route_id=rid,
                                         infer=policy.infer, camera_hw=camera_hw, max_steps=s.max_steps,
                                         record=s.record, video=s.video is not None and k == 0,
                                         on_step=on_step if progress else None,
                                         on_start=policy.begin if local else None, render=not local,
                                         camera_view=camera_view)
                finally:
                    env.close()
                policy.reset()
                records.append(result.result.record())
                for step in result.steps:
                    row = {"route_id": rid, "seed": s.seed, "mode": s.mode, **asdict(step)}
                    steps_file.write(json.dumps(row) + "\n")
                steps_all.extend(result.steps)
                summaries.append({"route_id": rid, "status": result.result.status,
                                  "score_composed": records[-1]["scores"]["score_composed"],
                                  "score_route": records[-1]["scores"]["score_route"],
                                  "frames": len(result.steps), "error": result.error})
                if result.frames:
                    from bluevla.clients.sim.scenarios import POLICY_HZ

                    write_video(s.video, result.frames, fps=POLICY_HZ)
                bar.update(1)
    finally:
        bar.close()
        policy.close()

    document = results_document(records)
    write_json(out / "results.json", document)
    features = Path(s.features) if s.record and s.features is not None else None
    write_json(out / "manifest.json", {"runs": [manifest_entry(s.mode, s.seed, out / "results.json", features, out)]})
    if s.manifest is not None:
        update_manifest(Path(s.manifest), manifest_entry(s.mode, s.seed, out / "results.json", features,
                                                         Path(s.manifest).parent))
    language = sum(st.language for st in steps_all)
    summary = {
        "scenario": s.scenario, "policy": s.policy, "mode": s.mode, "seed": s.seed, "episodes": s.episodes,
        "url": s.url, "camera_view": camera_view if not local else None,
        "protocol": s.protocol, "backbone": info.get("backbone"), "gate_kind": info.get("gate_kind"),
        "threshold": info.get("threshold"), "frames": len(steps_all), "language_frames": language,
        "activation_ratio": language / len(steps_all) if steps_all else 0.0,
        "client_latency_ms": latency_summary([st.client_ms for st in steps_all]),
        "server_latency_ms": latency_summary([st.server_ms for st in steps_all]),  # NaN (no server timing) skipped
        "server_request_ms": latency_summary([st.server_request_ms for st in steps_all]),
        "loop_ms": latency_summary([st.loop_ms for st in steps_all]),  # whole agent step, simulator included
        "driving_score": document["driving score"], "success_rate": document["success rate"],
        "routes": summaries,
    }
    write_json(out / "summary.json", summary)
    return summary


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"  # None: no frame got a reply


def format_summary(summary: dict[str, Any]) -> str:
    """The console table printed after a run."""
    lines = [f"{'route':<32} {'status':<40} {'RC %':>6} {'DS':>6} {'frames':>6}"]
    for r in summary["routes"]:
        lines.append(f"{r['route_id']:<32} {r['status']:<40} {r['score_route']:>6.1f} {r['score_composed']:>6.1f} "
                     f"{r['frames']:>6d}")
    lat = summary["client_latency_ms"]
    who = summary["mode"] if summary.get("policy", "service") == "service" else summary["policy"]
    lines.append(
        f"{who}: driving score {summary['driving_score']:.1f}, success rate "
        f"{100 * summary['success_rate']:.0f}%, {summary['frames']} frames, language on "
        f"{100 * summary['activation_ratio']:.0f}%, latency mean {_ms(lat['mean'])} ms (p50 {_ms(lat['p50'])}, "
        f"p90 {_ms(lat['p90'])})")
    errors = [r["error"] for r in summary["routes"] if r.get("error")]
    if errors:
        lines.append(f"service errors on {len(errors)} route(s); first: {errors[0]}")
    return "\n".join(lines)
