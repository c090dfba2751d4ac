"""A deeper LLM for the `drive` preset, tried from the shipped weights: does depth teach the commentary's reason?

Usage (venv's python, repo root; ~19 min on 2 AVX2 cores):
    python reports/drive_deepen_trial.py OUT WORK/data,WORK/extra_racetrack,WORK/extra_merge WORK/val [STEPS] [LAYERS]
then `bluevla train-backbone eval-text --backbone OUT --data WORK/val --frames 200`.

The shipped weights' Qwen2 layers are each followed by a copy of themselves whose output projections (attention's
o_proj, the MLP's down_proj) are zero, so the deeper model computes exactly the shipped function at step 0; then
the shipped fine-tune's schedule (lr 3e-4, warm-up 50, batch 16, prompt-speed noise 4, path weight 3, seed 0) for
STEPS (default 600) steps. The summary goes to OUT.json, the loss log to OUT_log.jsonl.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import re
import sys
from pathlib import Path

from bluevla.models.backbone import WEIGHTS_ROOT, build_backbone, load_backbone_dir, save_backbone
from bluevla.models.toolkit.drive_ship import run_training
from bluevla.models.toolkit.drive_train import TrainConfig

LAYER_KEY = re.compile(r"(.*language_model\.layers\.)(\d+)(\..*)")


def deepened(src, layers: int):
    """`src` with `layers` LLM layers: each layer i of the deeper model is layer i // k of `src` (k = layers / the
    source's), the extra copies' output projections zeroed (they pass the residual stream on unchanged)."""
    k = layers // src.cfg.language.num_layers
    if k * src.cfg.language.num_layers != layers:
        raise SystemExit(f"LAYERS must be a multiple of the source's {src.cfg.language.num_layers}")
    cfg = dataclasses.replace(src.cfg, language=dataclasses.replace(src.cfg.language, num_layers=layers))
    model, old = build_backbone(cfg), src.state_dict()
    state = model.state_dict()
    for key in state:
        m = LAYER_KEY.match(key)
        if m is None:
            state[key] = old[key].clone()
            continue
        i = int(m.group(2))
        state[key] = old[f"{m.group(1)}{i // k}{m.group(3)}"].clone()
        if i % k and key.endswith(("o_proj.weight", "down_proj.weight")):
            state[key].zero_()
    model.load_state_dict(state)
    return model


def main() -> None:
    out, data, val = Path(sys.argv[1]), [Path(d) for d in sys.argv[2].split(",")], Path(sys.argv[3])
    steps = int(sys.argv[4]) if len(sys.argv) > 4 else 600
    layers = int(sys.argv[5]) if len(sys.argv) > 5 else 4
    model = deepened(load_backbone_dir(WEIGHTS_ROOT / "drive"), layers)
    init = out.parent / f"{out.name}_init"
    save_backbone(copy.deepcopy(model).half(), init)
    c = TrainConfig(steps=steps, batch_size=16, lr=3e-4, warmup_steps=50, seed=0, log_every=25,
                    prompt_speed_noise=4.0, path_weight=3.0)
    summary = run_training(model.cfg, data, val, out, c, log_path=out.parent / f"{out.name}_log.jsonl",
                           summary_path=out.parent / f"{out.name}.json", progress=False, init_dir=init)
    print(json.dumps({k: summary[k] for k in ("validation", "train_minutes", "weights_mb")}, indent=2))


if __name__ == "__main__":
    main()
