"""Where a backbone's direct mode crashes on the exit, and what the expert would have done in the seconds before.

Usage (venv's python, repo root; ~5 min for 30 routes on 2 cores):
    python reports/measure_exit_crashes.py BACKBONE ROUTES RUN_SEED JSON  (e.g. drive 30 1000 reports/exit_crashes.json)

The routes are driven exactly as `bluevla sim --scenario exit --mode direct --seed RUN_SEED` drives routes
0..ROUTES-1 (its episode loop, in process instead of through the service), while the privileged expert reads the
same state each decision and its clean plan is kept beside the model's. At a crash the vehicle the ego hit is put
in the ego's frame (x forward, y toward the higher lane index) and the crash is classed:
- `into_the_car_alongside`: the other car's centre within one car length ahead or behind and more than 1.5 m to the
  side: the ego moved across into a car beside it;
- `rear_end`: the other car ahead, within 1 m laterally;
- `other`: anything else.
Per crashed route: the ego's speed and lane offset at the crash, and over the last 2 s (10 decisions) the mean
end speed of the model's speed waypoints against the expert's, and how far apart sideways their paths' last
points are (the lane change's timing against the expert's).
"""

from __future__ import annotations

import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

CAR_LENGTH_M = 5.0
LAST_DECISIONS = 10


def crash_kind(fx: float, fy: float) -> str:
    if abs(fx) <= CAR_LENGTH_M and abs(fy) > 1.5:
        return "into_the_car_alongside"
    if fx > 0 and abs(fy) < 1.0:
        return "rear_end"
    return "other"


def drive(episode: int, backbone: str, run_seed: int) -> dict:
    import torch

    from bluevla.clients.sim.episode import collision_party, run_episode
    from bluevla.clients.sim.expert import Expert, ExpertConfig
    from bluevla.clients.sim.scenarios import env_config, get_scenario, make_env, route_id
    from bluevla.models import load_policy
    from bluevla.models.toolkit.drive_train import end_speed
    from bluevla.models.types import Frame

    torch.set_num_threads(1)  # one process per core
    policy = load_policy(backbone, device="cpu", gate_kind="never")
    hw = tuple(policy.info().image_size)
    scenario, expert, steps, state = get_scenario("exit"), Expert(ExpertConfig()), [], {}

    def begin(env, plan) -> None:
        expert.begin(env, plan)
        state["env"] = env

    def infer(obs: dict) -> dict:
        clean = expert.infer(obs)
        d = policy.infer(Frame(obs["image"], float(obs["speed"]), np.asarray(obs["target_points"], np.float32),
                               mode="direct"))
        steps.append({"speed": float(obs["speed"]), "model_end_speed": float(end_speed(d.speed_wps)),
                      "expert_end_speed": float(end_speed(np.asarray(clean["speed_wps"]))),
                      "path_end_apart_m": float(abs(d.route[-1, 1] - np.asarray(clean["route"])[-1, 1])),
                      "expert_text": clean.get("text", "")})
        return {"route": d.route, "speed_wps": d.speed_wps, "text": "", "gate_prob": d.gate_prob,
                "language": False, "mode": "direct"}

    env = make_env(scenario, env_config(scenario, episode, hw, duration_s=1e6))
    try:
        out = run_episode(env, scenario, episode, seed=run_seed, mode="direct", route_id=route_id("exit", episode),
                          infer=infer, camera_hw=hw, on_start=begin, render=True)
        u = env.unwrapped
        row = {"route": episode, "status": out.result.status, "completion": round(out.result.completion, 1)}
        ego = u.vehicle
        if ego.crashed:
            c, s = math.cos(ego.heading), math.sin(ego.heading)
            party = collision_party(u)  # what the episode loop records the ego hit
            hit = u.road.vehicles[party[2]] if party is not None and party[0] == "vehicle" else None
            last = steps[-LAST_DECISIONS:]
            row["crash"] = {
                "ego_speed": round(float(ego.speed), 2),
                "ego_lane_offset_m": round(float(ego.lane.local_coordinates(ego.position)[1]), 2),
                "model_end_speed_last_2s": round(float(np.mean([x["model_end_speed"] for x in last])), 2),
                "expert_end_speed_last_2s": round(float(np.mean([x["expert_end_speed"] for x in last])), 2),
                "path_ends_apart_sideways_m": round(float(np.mean([x["path_end_apart_m"] for x in last])), 2),
                "expert_text_last": last[-1]["expert_text"]}
            if hit is not None:
                dx, dy = hit.position - ego.position
                fx, fy = c * dx + s * dy, -s * dx + c * dy
                row["crash"].update({"other_ahead_m": round(float(fx), 2), "other_sideways_m": round(float(fy), 2),
                                     "other_speed": round(float(hit.speed), 2), "kind": crash_kind(fx, fy)})
    finally:
        env.close()
    return row


def summarise(rows: list[dict]) -> dict:
    crashes = [r["crash"] for r in rows if "crash" in r]
    kinds: dict[str, int] = {}
    for c in crashes:
        kinds[c.get("kind", "unknown")] = kinds.get(c.get("kind", "unknown"), 0) + 1

    def mean(key: str) -> float | None:
        return round(float(np.mean([c[key] for c in crashes])), 2) if crashes else None

    return {"routes": len(rows), "completed": sum(r["status"] == "Completed" for r in rows), "crashes": len(crashes),
            "kinds": kinds, "mean_ego_speed_at_crash": mean("ego_speed"),
            "mean_model_end_speed_last_2s": mean("model_end_speed_last_2s"),
            "mean_expert_end_speed_last_2s": mean("expert_end_speed_last_2s"),
            "mean_path_ends_apart_sideways_m": mean("path_ends_apart_sideways_m")}


def main(backbone: str, routes: int, run_seed: int, json_path: str) -> None:
    with ProcessPoolExecutor(2) as pool:
        rows = list(pool.map(drive, range(routes), [backbone] * routes, [run_seed] * routes))
    report = {"command": f"python reports/measure_exit_crashes.py {backbone} {routes} {run_seed} {json_path}",
              "summary": summarise(rows), "routes": rows}
    Path(json_path).write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report["summary"], indent=1))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
