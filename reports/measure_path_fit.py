"""How well a backbone's direct action fits the expert's on held-out frames, path and speed apart (usage: python
measure_path_fit.py VAL_DIR JSON BACKBONE...; run with the venv's python).

Every 4th held-out frame of racetrack, exit and merge is decoded in direct mode with its exact prompt; per scenario
the mean L1 (metres) of the path (20 points) and of the speed waypoints (10) against the expert's, and the largest
lateral gap along the path (mean and 90th percentile over the frames). The training loss sums both L1s, so a run's
held-out direct L1 hides which of them moved; the racetrack's lane excursions in closed loop follow the path's.
"""

import json
import sys
from pathlib import Path

import numpy as np

from bluevla.models import load_policy
from bluevla.models.toolkit.drive_data import load_shards
from bluevla.models.toolkit.drive_train import make_dataset
from bluevla.models.types import Frame

SCENARIOS = ("racetrack", "exit", "merge")


def fit(policy, data, rows) -> dict[str, float]:
    path, speed, lateral = [], [], []
    for i in rows:
        d = policy.infer(Frame(data.images[i], float(data.speed[i]), data.target_points[i].astype(np.float32),
                               mode="direct"))
        path.append(np.abs(d.route - data.route[i]).mean())
        speed.append(np.abs(d.speed_wps - data.speed_wps[i]).mean())
        lateral.append(np.abs(d.route[:, 1] - data.route[i][:, 1]).max())
    return {"frames": len(rows), "path_l1": round(float(np.mean(path)), 3), "speed_l1": round(float(np.mean(speed)), 3),
            "lateral_max_mean": round(float(np.mean(lateral)), 3),
            "lateral_max_p90": round(float(np.percentile(lateral, 90)), 3)}


def main(val_dir: str, json_path: str, backbones: list[str]) -> None:
    report = {"command": "python reports/measure_path_fit.py VAL JSON " + " ".join(backbones), "backbones": {}}
    for name in backbones:
        policy = load_policy(name, gate_kind="never")
        data = make_dataset(load_shards(val_dir, policy.model.cfg.camera_view))
        report["backbones"][name] = row = {}
        for scenario in SCENARIOS:
            row[scenario] = fit(policy, data, np.flatnonzero(data.scenario == scenario)[::4])
            print(name, scenario, row[scenario], flush=True)
    Path(json_path).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
