"""How much a backbone's direct action follows the speed written in its prompt (usage: python
measure_speed_reliance.py VAL_DIR JSON BACKBONE...; run with the venv's python).

Every 4th held-out frame of merge, highway and exit is decoded twice in direct mode, with the prompt's "Current speed"
shifted by -3 and +3 m/s and the image unchanged; the slope is the change of the predicted end speed (the last
speed-waypoint step) per m/s of prompt speed. Near 0: the action comes from the image; near 1: the model carries
the ego's speed on whatever it sees, the behaviour-cloning inertia that drives into slower cars in closed loop.
"""

import json
import sys
from pathlib import Path

import numpy as np

from bluevla.models import load_policy
from bluevla.models.toolkit.drive_data import load_shards
from bluevla.models.toolkit.drive_train import end_speed, make_dataset
from bluevla.models.types import Frame

SHIFT_M_S = 3.0


def slopes(policy, data, rows) -> list[float]:
    out = []
    for i in rows:
        v, tp = float(data.speed[i]), data.target_points[i].astype(np.float32)
        wps = [policy.infer(Frame(data.images[i], max(v + d, 0.0), tp, mode="direct")).speed_wps
               for d in (-SHIFT_M_S, SHIFT_M_S)]
        low, high = end_speed(np.reshape(wps, (2, -1, 2)))
        out.append(float(high - low) / (2 * SHIFT_M_S))
    return out


def main(val_dir: str, json_path: str, backbones: list[str]) -> None:
    report = {"command": "python reports/measure_speed_reliance.py VAL JSON " + " ".join(backbones),
              "shift_m_s": SHIFT_M_S, "backbones": {}}
    for name in backbones:
        policy = load_policy(name, gate_kind="never")
        data = make_dataset(load_shards(val_dir, policy.model.cfg.camera_view))
        report["backbones"][name] = row = {}
        for scenario in ("merge", "highway", "exit"):
            s = slopes(policy, data, np.flatnonzero(data.scenario == scenario)[::4])
            row[scenario] = {"frames": len(s), "slope_mean": round(float(np.mean(s)), 3),
                             "slope_median": round(float(np.median(s)), 3)}
            print(name, scenario, row[scenario], flush=True)
    Path(json_path).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
