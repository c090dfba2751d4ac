"""How far ahead bluevla sim's top-down frame shows, and how often the car the expert names lies beyond it.

Usage: python reports/measure_camera_view.py racetrack,exit > reports/camera_view.json (venv's python, repo root).
The shipped expert drives held-out routes 90 and 91 (traffic seed = route) at the drive preset's 384x192 camera;
per decision: the distance from the ego to the frame's edge along its heading (highway-env draws world-aligned
around the ego at `scaling` px/m, the ego at `centering_position`), and for "car ahead, N m" sentences whether N is
beyond it. docs/drive_model.md quotes the result.
"""
import json
import math
import re
import sys

import numpy as np

from bluevla.clients.sim.episode import run_episode
from bluevla.clients.sim.expert import Expert
from bluevla.clients.sim.scenarios import env_config, get_scenario, make_env, route_id
from bluevla.models.config import preset

HW = preset("drive").camera_size  # (height, width) of the frames bluevla sim sends the drive preset


def view_ahead(psi: float, width_m: float, height_m: float, cx: float, cy: float) -> float:
    """Metres from the ego to the frame's edge along heading `psi` (the view spans [-cx w, (1-cx) w] x
    [-cy h, (1-cy) h] around the ego, world-aligned)."""
    c, s = math.cos(psi), math.sin(psi)
    tx = (1 - cx) * width_m / c if c > 1e-9 else (-cx * width_m / c if c < -1e-9 else math.inf)
    ty = (1 - cy) * height_m / s if s > 1e-9 else (-cy * height_m / s if s < -1e-9 else math.inf)
    return min(tx, ty)


def measure(scenario: str, seeds: tuple[int, ...] = (90, 91)) -> dict:
    rows: list[dict] = []
    for seed in seeds:
        sc, expert = get_scenario(scenario), Expert()
        env = make_env(sc, env_config(sc, seed, HW, duration_s=1e6))
        cfg = env.unwrapped.config
        scale, (cx, cy) = cfg["scaling"], cfg["centering_position"]
        size = (HW[1] / scale, HW[0] / scale, cx, cy)

        def infer(obs: dict, expert: Expert = expert, size: tuple = size) -> dict:
            reply = expert.infer(obs)
            gap = re.search(r"car ahead, (\d+) m", reply["text"])
            rows.append({"ahead_m": view_ahead(float(expert.env.vehicle.heading), *size), "text": reply["text"],
                         "gap": int(gap.group(1)) if gap else None})
            return reply

        try:
            run_episode(env, sc, seed, seed=seed, mode="direct", route_id=route_id(scenario, seed), infer=infer,
                        camera_hw=HW, on_start=expert.begin, render=True)
        finally:
            env.close()
    ahead = np.array([r["ahead_m"] for r in rows])
    cars = [r for r in rows if r["gap"] is not None]
    return {"frames": len(rows), "seeds": list(seeds), "scaling": scale, "centering": [cx, cy],
            "view_ahead_m_percentiles_10_50_90": np.percentile(ahead, [10, 50, 90]).round(1).tolist(),
            "frames_under_30m_ahead": float((ahead < 30).mean()),
            "car_named_beyond_view": float(np.mean([r["gap"] > r["ahead_m"] for r in cars])) if cars else None,
            "car_frames": len(cars), "bend_frames": sum("bend" in r["text"] for r in rows)}


if __name__ == "__main__":
    print(json.dumps({name: measure(name) for name in sys.argv[1].split(",")}, indent=2))
