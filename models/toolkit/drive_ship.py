"""From expert shards to a shippable backbone directory: train, save in fp16, calibrate its default gate; and the
recipe of the shipped `drive` weights, which `reproduce` runs from collection to the shipped directory.

The directory (e.g. models/weights/drive/) holds what `load_backbone` reads — bluevla_backbone.json,
model.safetensors (fp16 on disk, fp32 in memory), tokenizer.json — and default_gate.onnx/.json: BLUE's gate shape,
untrained, its threshold set so that 20 % of this backbone's own held-out simulator frames take language.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bluevla.clients.sim.expert import ExpertConfig
from bluevla.models.backbone import load_backbone_dir, save_backbone
from bluevla.models.config import BackboneConfig
from bluevla.models.toolkit.drive_data import NoiseConfig, collect, load_shards, shard_name, weights_sha256
from bluevla.models.toolkit.drive_train import Dataset, TrainConfig, make_dataset, train

GATE_CALIBRATION_FRAMES = 96


# Training seeds (100-999, racetrack) whose route starts close behind a slow car: drive_data.close_starts over
# range(100, 1000), 45 of the 900 (seeds 0-59 have one such start, the 30 evaluation routes five)
RACETRACK_CLOSE_STARTS: tuple[int, ...] = (
    103, 117, 168, 174, 186, 226, 271, 298, 342, 380, 382, 443, 445, 462, 485, 495, 500, 512, 518, 535, 541, 546,
    580, 614, 623, 665, 697, 708, 772, 797, 832, 843, 847, 863, 877, 880, 897, 907, 922, 946, 957, 962, 964, 970, 995)

# Training seeds (100-299, merge) whose route has the clean expert stuck behind a slower car past the ramp:
# drive_data.slow_merges over range(100, 300), 51 of the 200 (seeds 0-59 have 7; the 30 evaluation routes of run
# seed 1000 have 5, of run seed 2000 7, and these 12 are where the model's 8 merge collisions of both runs were)
MERGE_SLOW_LEADERS: tuple[int, ...] = (
    101, 102, 103, 114, 116, 118, 123, 127, 131, 138, 141, 143, 149, 158, 162, 163, 169, 171, 173, 176, 178, 179,
    180, 181, 187, 189, 192, 197, 199, 202, 216, 223, 228, 235, 237, 243, 245, 248, 252, 255, 258, 259, 263, 266,
    272, 279, 284, 291, 293, 296, 299)


@dataclass(frozen=True)
class Finetune:
    """A second training that goes on from the first one's weights, on its data plus the expert's `routes`:
    (scenario, seeds) pairs, each collected into its own folder (docs/drive_model.md: the racetrack's close starts,
    the merges behind a slower car)."""

    routes: tuple[tuple[str, tuple[int, ...]], ...] = (("racetrack", RACETRACK_CLOSE_STARTS),
                                                      ("merge", MERGE_SLOW_LEADERS))
    train: TrainConfig = field(default_factory=lambda: TrainConfig(
        steps=1000, batch_size=16, lr=3e-4, warmup_steps=50, seed=0, log_every=25, prompt_speed_noise=4.0,
        path_weight=3.0))


@dataclass(frozen=True)
class DaggerRound:
    """A DAgger round after the fine-tune: the weights so far drive `routes` in direct mode, exactly as behind the
    service, while the expert labels every state they reach (`collect --driver`); a training then goes on from those
    weights on everything collected before plus these shards (docs/drive_model.md: the exit's lane changes, which
    the model started beside the car it had to let by)."""

    routes: tuple[tuple[str, tuple[int, ...]], ...] = (("exit", tuple(range(100, 160))),)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(
        steps=600, batch_size=16, lr=3e-4, warmup_steps=30, seed=0, log_every=25, prompt_speed_noise=4.0,
        path_weight=3.0))


# The last training of the shipped weights (docs/drive_model.md, "The cautious speed near a car: shipped"): 600 steps
# from the last DAgger round's weights on every shard so far, its settings, plus a speed waypoint planned ahead of
# the expert's weighing 3x on rows whose nearest car is within 20 m, so that near a car the model learns a cautious
# quantile of the expert's speed (the racetrack's close starts, rear-ends before) and elsewhere its median
CAUTIOUS_NEAR_CARS = dataclasses.replace(DaggerRound().train, overspeed_weight=3.0, overspeed_car_m=20.0)


# The two rounds that made the shipped weights (docs/drive_model.md, "DAgger on the exit";
# reports/drive_dagger_exit.json): the fine-tuned weights drive exit seeds 100-159, then round 1's drive 160-219
DAGGER_EXIT_ROUNDS: tuple[DaggerRound, ...] = (DaggerRound(), DaggerRound(routes=(("exit", tuple(range(160, 220))),)))


@dataclass(frozen=True)
class Recipe:
    """How the shipped `drive` weights are made (docs/drive_model.md): expert routes `episode = seed` of each
    scenario for the training and held-out seeds, one training from `train.seed`, then `finetune` from its
    weights, then the `dagger` rounds from the fine-tune's, then the `cautious` training from the last round's."""

    scenarios: tuple[str, ...] = ("highway", "merge", "racetrack", "exit")
    train_seeds: tuple[int, ...] = tuple(range(60))
    val_seeds: tuple[int, ...] = (90, 91, 92, 93)
    # noise on the prompt's speed (merge) and the path's L1 weighted 3x (the racetrack's lanes), 3000 steps
    train: TrainConfig = field(default_factory=lambda: TrainConfig(
        steps=3000, batch_size=16, lr=1e-3, warmup_steps=100, seed=0, log_every=25, prompt_speed_noise=4.0,
        path_weight=3.0))
    # the labelling expert: the shipped weights' data were labelled before the merging-leader and "alongside"
    # rules (ExpertConfig); `reproduce --expert latest` collects with them (measured: docs/drive_model.md)
    expert: ExpertConfig = field(default_factory=lambda: SHIPPED_LABELS)
    # then a fine-tune with more routes of two situations the first training rarely saw (None: the first training
    # only): racetrack starts close behind a slow car, merges stuck behind a slower car past the ramp
    finetune: Finetune | None = field(default_factory=Finetune)
    # then DAgger rounds, each driven by the weights before it (none: the fine-tune is what ships, as it did
    # until 2026-12-24): two on the exit, whose lane changes the model started beside the car it had to let by
    dagger: tuple[DaggerRound, ...] = DAGGER_EXIT_ROUNDS
    # then one more training on everything collected, from the weights so far (None: the last round is what ships,
    # as it did until 2026-12-25): the cautious speed near a car
    cautious: TrainConfig | None = CAUTIOUS_NEAR_CARS


SHIPPED_LABELS = ExpertConfig(merging_leaders=False, name_alongside=False)


SHIPPED_RECIPE = Recipe()


def calibrate_shipped_gate(out_dir: Path, val: Dataset, n_frames: int = GATE_CALIBRATION_FRAMES) -> dict[str, Any]:
    """Hidden states of the saved backbone on `n_frames` evenly spaced held-out frames → default_gate.onnx there."""
    from bluevla.models.default_gate import _NoGate, build_default_gate
    from bluevla.models.policy import Policy
    from bluevla.models.types import Frame

    policy = Policy(load_backbone_dir(out_dir), _NoGate())
    idx = np.linspace(0, len(val) - 1, min(n_frames, len(val))).astype(int)
    hidden = np.stack([policy.infer(Frame(val.images[i], float(val.speed[i]), val.target_points[i].astype(np.float32),
                                          mode="direct")).hidden for i in idx])
    source = {"frames_from": "bluevla sim frames of the expert's held-out routes (train-backbone collect)",
              "scenarios": sorted(set(map(str, val.scenario[idx]))),
              "seeds": sorted({int(s) for s in val.seed[idx]})}
    gate = build_default_gate(hidden, cache_dir=out_dir, frames_source=source)
    return {"threshold": gate.threshold, "frames": len(idx), "sha256": gate.sha256}


def run_training(cfg: BackboneConfig, data_dir: Path | list[Path], val_dir: Path | None, out_dir: Path,
                 c: TrainConfig, *, log_path: Path | None = None, summary_path: Path | None = None,
                 progress: bool = True, init_dir: Path | None = None) -> dict[str, Any]:
    """Train on `data_dir`'s shards (one folder or several; held out: `val_dir`'s, or seeds >= c.val_seeds_from),
    ship into `out_dir`. `init_dir`: a backbone directory to go on from (a DAgger round) instead of fresh weights."""
    init = load_backbone_dir(init_dir) if init_dir is not None else None  # fp16 on disk, fp32 in memory
    data = make_dataset(load_shards(data_dir, cfg.camera_view))
    if val_dir is not None:
        train_set, val = data, make_dataset(load_shards(val_dir, cfg.camera_view))
    else:
        from bluevla.models.toolkit.drive_train import split

        train_set, val = split(data, c.val_seeds_from)
    model, summary = train(cfg, train_set, c, log_path=log_path, val=val, progress=progress, init=init)
    summary["init"] = str(init_dir) if init_dir is not None else None
    summary["data"] = [str(d) for d in (data_dir if isinstance(data_dir, list) else [data_dir])]
    out_dir = Path(out_dir)
    half = copy.deepcopy(model).half()
    save_backbone(half, out_dir)
    summary["weights_mb"] = round((out_dir / "model.safetensors").stat().st_size / 2**20, 2)
    summary["gate"] = calibrate_shipped_gate(out_dir, val) if len(val) else None
    summary["val_frames"] = len(val)
    summary["train_scenarios"] = {str(s): int((train_set.scenario == s).sum()) for s in np.unique(train_set.scenario)}
    if summary_path is not None:
        Path(summary_path).write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def reproduce(cfg: BackboneConfig, work_dir: Path, out_dir: Path, recipe: Recipe = SHIPPED_RECIPE, *,
              workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Collect `recipe`'s training and held-out shards into work_dir/{data,val} (and the fine-tune's routes into
    work_dir/extra_<scenario>; a finished collection of the same routes, camera size and noise is kept: a rerun
    after an interrupted training does not drive the routes again), then train (into work_dir/base when a fine-tune
    follows), fine-tune and ship into `out_dir`; the loss logs and summary go to work_dir."""
    work_dir = Path(work_dir)
    ft = recipe.finetune
    folders = [("val", recipe.scenarios, recipe.val_seeds), ("data", recipe.scenarios, recipe.train_seeds)]
    extra = [(f"extra_{scenario}", (scenario,), seeds) for scenario, seeds in (ft.routes if ft else ())]
    for name, scenarios, seeds in folders + extra:
        folder = work_dir / name
        if _collected(folder, scenarios, seeds, cfg.camera_size, cfg.camera_view, recipe.expert):
            continue
        collect(list(scenarios), list(seeds), folder, cfg.camera_size, workers=workers, progress=progress,
                camera_view=cfg.camera_view, expert=recipe.expert)
    n_dagger, cautious = len(recipe.dagger), recipe.cautious
    first_out = work_dir / "base" if ft or n_dagger or cautious else out_dir
    summary = run_training(cfg, work_dir / "data", work_dir / "val", first_out, recipe.train,
                           log_path=work_dir / "train_log.jsonl", summary_path=None, progress=progress)
    data, last_out = [work_dir / "data"], first_out
    if ft:
        base = summary
        data += [work_dir / name for name, _, _ in extra]
        last_out = work_dir / "finetune" if n_dagger or cautious else out_dir
        summary = run_training(cfg, data, work_dir / "val", last_out, ft.train,
                               log_path=work_dir / "finetune_log.jsonl", progress=progress, init_dir=first_out)
        summary["base"] = {k: base[k] for k in ("first", "last", "train_minutes", "validation") if k in base}
    for i, rnd in enumerate(recipe.dagger, 1):
        before = summary
        for scenario, seeds in rnd.routes:
            folder = work_dir / f"dagger{i}_{scenario}"
            if not _collected(folder, (scenario,), seeds, cfg.camera_size, cfg.camera_view, recipe.expert,
                              driver=last_out):
                collect([scenario], list(seeds), folder, cfg.camera_size, workers=workers, driver=str(last_out),
                        progress=progress, camera_view=cfg.camera_view, expert=recipe.expert)
            data.append(folder)
        out = out_dir if i == n_dagger and not cautious else work_dir / f"dagger{i}"
        summary = _went_on(run_training(cfg, data, work_dir / "val", out, rnd.train, progress=progress,
                                        log_path=work_dir / f"dagger{i}_log.jsonl", init_dir=last_out), before)
        last_out = out
    if cautious:
        summary = _went_on(run_training(cfg, data, work_dir / "val", out_dir, cautious, progress=progress,
                                        log_path=work_dir / "cautious_log.jsonl", init_dir=last_out), summary)
    summary["recipe"] = {**dataclasses.asdict(recipe), "train": dataclasses.asdict(recipe.train),
                         "finetune": dataclasses.asdict(ft) if ft else None,
                         "cautious": dataclasses.asdict(cautious) if cautious else None}
    (work_dir / "train.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _went_on(summary: dict[str, Any], before: dict[str, Any]) -> dict[str, Any]:
    """A training's summary that went on from `before`'s weights: what it went on from, the first training's, and
    `inits`: the weights each training after the first went on from, in order."""
    summary["before"] = {k: before[k] for k in ("init", "last", "train_minutes", "validation") if k in before}
    summary["inits"] = before.get("inits", [before["init"]]) + [summary["init"]]
    if "base" in before:
        summary["base"] = before["base"]
    return summary


def _collected(folder: Path, scenarios: tuple[str, ...], seeds: tuple[int, ...], camera_hw: tuple[int, int],
               camera_view: str, expert: ExpertConfig = SHIPPED_LABELS, driver: Path | None = None) -> bool:
    """Whether `folder` holds a finished collection (collect.json is written last) of exactly these routes, at this
    camera size and view, labelled by this expert: driven by the expert with the default perturbation noise, or by
    the backbone directory `driver` with the very weights it holds now (DAgger)."""
    path = folder / "collect.json"
    if not path.is_file():
        return False
    done = json.loads(path.read_text())
    if driver is None:
        drove = done.get("driver") == "expert" and done.get("noise") == dataclasses.asdict(NoiseConfig())
    else:
        drove = (done.get("driver") == str(driver)
                 and done.get("driver_sha256") == weights_sha256(driver))
    same = (drove
            and done.get("camera_hw") == list(camera_hw) and done.get("camera_view", "world") == camera_view
            and done.get("expert") == dataclasses.asdict(expert))
    return same and all((folder / shard_name(s, seed)).is_file() for s in scenarios for seed in seeds)
