"""Whether a backbone brakes where the expert brakes, in the speed its controller tracks (usage: python
measure_braking_fit.py SHARDS JSON BACKBONE...; venv's python; ~2 min per backbone for 1,000 frames).

SHARDS: e.g. a DAgger collection of the exit (`bluevla train-backbone collect --scenarios exit --seeds 400-459
--driver drive --out SHARDS`: the states the shipped weights drive into, labelled by the expert). Every 4th frame
whose expert commentary names a car or waits for a gap is decoded in direct mode with its exact prompt. The speed
compared is `clients.controller.desired_speed`, what the controller tracks (speed waypoints 0 to 2, the next
0.75 s), not the speed the plan ends at. Out: its mean error against the expert's, its correlation with the
expert's and with the ego's current speed, and on the frames where the expert's is more than 1 m/s under the
current speed (it brakes), how often the model's is too and the mean change each plans.
"""

import json
import sys
from pathlib import Path

import numpy as np

from bluevla.clients.controller import desired_speed
from bluevla.models import load_policy
from bluevla.models.toolkit.drive_data import load_shards
from bluevla.models.toolkit.drive_train import make_dataset
from bluevla.models.types import Frame

BRAKE_M_S = 1.0


def fit(policy, data, rows) -> dict[str, float]:
    model, expert, now = (np.array(x) for x in zip(*[
        (desired_speed(policy.infer(Frame(data.images[i], float(data.speed[i]),
                                          data.target_points[i].astype(np.float32), mode="direct")).speed_wps),
         desired_speed(data.speed_wps[i]), float(data.speed[i])) for i in rows]))
    brakes = expert < now - BRAKE_M_S
    return {"frames": len(rows), "abs_error_m_s": round(float(np.abs(model - expert).mean()), 3),
            "corr_with_expert": round(float(np.corrcoef(model, expert)[0, 1]), 3),
            "corr_with_current_speed": round(float(np.corrcoef(model, now)[0, 1]), 3),
            "expert_brakes_frames": int(brakes.sum()),
            "model_brakes_there_share": round(float((model[brakes] < now[brakes] - BRAKE_M_S).mean()), 3),
            "model_change_there_m_s": round(float((model - now)[brakes].mean()), 3),
            "expert_change_there_m_s": round(float((expert - now)[brakes].mean()), 3)}


def main(shards: str, json_path: str, backbones: list[str]) -> None:
    data = make_dataset(load_shards(shards, "world"))
    rows = [i for i, t in enumerate(data.text) if "car" in t or t.startswith("Waiting")][::4]
    report = {"command": f"python reports/measure_braking_fit.py {shards} {json_path} " + " ".join(backbones),
              "brake_m_s": BRAKE_M_S, "backbones": {}}
    for name in backbones:
        report["backbones"][name] = row = fit(load_policy(name, gate_kind="never"), data, rows)
        print(name, row, flush=True)
    Path(json_path).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
