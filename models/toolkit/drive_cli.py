"""`bluevla train-backbone collect | train | reproduce | eval-text`: expert data from the simulator, training, the
shipped weights from scratch in one command, commentary check.

Registration only; torch, highway-env and the toolkit modules are imported inside the handlers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _seeds(text: str) -> list[int]:
    """"0-17" or "90,91,92" → a list of ints."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def _dirs(text: str) -> list[Path]:
    """"runs/a,runs/b" → existing folders (argparse names the one missing)."""
    dirs = [Path(part) for part in text.split(",") if part]
    for d in dirs:
        if not d.is_dir():
            raise argparse.ArgumentTypeError(f"{d}: no such folder")
    return dirs


def _at_least_one(text: str) -> int:
    """A count of layers: an int >= 1 (argparse names the option when it is not)."""
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def _view_option(parser: argparse.ArgumentParser) -> None:
    from bluevla.clients.protocol import CAMERA_VIEWS

    parser.add_argument("--camera-view", dest="camera_view", choices=CAMERA_VIEWS,
                        help="render and train on this view instead of the preset's (clients/sim/camera.py; a "
                             "candidate to measure before shipping it) [the preset's]")


EXPERTS = ("shipped", "latest")


def _expert_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--expert", choices=EXPERTS, default="shipped",
                        help="the labelling expert: shipped = the rules the shipped weights' data were labelled by; "
                             "latest = with the merging-leader and 'alongside' rules (clients/sim/expert.py "
                             "ExpertConfig; docs/drive_model.md) [shipped]")


def _expert(name: str):
    """An --expert choice → the labelling expert's ExpertConfig."""
    from bluevla.clients.sim.expert import ExpertConfig
    from bluevla.models.toolkit.drive_ship import SHIPPED_LABELS

    return SHIPPED_LABELS if name == "shipped" else ExpertConfig()


def _config(name: str, camera_view: str | None, vision_layers: int | None = None,
            query_speed: bool = False):
    """The preset, in `camera_view`, with a vision tower `vision_layers` deep and the speed in the action queries
    when those are given."""
    import dataclasses

    from bluevla.models.config import preset

    cfg = preset(name)
    if query_speed:
        cfg = dataclasses.replace(cfg, query_speed=True)
    if vision_layers is not None:
        cfg = dataclasses.replace(cfg, vision=dataclasses.replace(cfg.vision, num_layers=vision_layers))
    return cfg if camera_view is None else dataclasses.replace(cfg, camera_view=camera_view)


EMA_HELP = ("return an exponential moving average of the weights with this decay, e.g. 0.995 (~200 steps); "
            "the summary gives the held-out losses of both the average and the last step's weights [0: off]")
NOISE_HELP = ("std (m/s) of Gaussian noise on the speed in the training prompts, so the speed targets lean on the "
              "scene rather than on the current speed (drive_train.TrainConfig.prompt_speed_noise)")
NOISE_REL_HELP = ("plus this fraction of the speed as further noise std, e.g. 0.15: blurs fast speeds more than slow "
                  "ones (drive_train.TrainConfig.prompt_speed_noise_rel)")
PATH_HELP = "weight of the path's L1 against the speed waypoints' (drive_train.TrainConfig.path_weight)"
BUCKET_HELP = ("draw rare situations more often (drive_train.TrainConfig.bucket_power: 0 uniform within a "
               "scenario, 1 every bucket equally often)")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train-backbone", help="collect expert data on highway-env and train a backbone preset")
    sub = p.add_subparsers(dest="action", metavar="ACTION")

    c = sub.add_parser("collect", help="drive the sim's routes with the privileged expert and record shards")
    c.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the .npz shards")
    c.add_argument("--scenarios", default="highway,merge,racetrack", help="comma-separated [highway,merge,racetrack]")
    c.add_argument("--seeds", type=_seeds, default=_seeds("0-17"),
                   help="traffic seeds, e.g. 0-17 or 90,91 (each drives route episode = seed); < 1000 [0-17]")
    c.add_argument("--backbone", default="drive", help="preset whose camera size and view are rendered [drive]")
    c.add_argument("--workers", type=int, default=1, help="processes [1]")
    c.add_argument("--driver", metavar="BACKBONE",
                   help="DAgger: this trained backbone (preset or directory) drives, the expert labels [the expert "
                        "drives, with perturbations]")
    _view_option(c)
    _expert_option(c)
    c.add_argument("--no-progress", dest="progress", action="store_false")
    c.set_defaults(func=_collect)

    t = sub.add_parser("train", help="train a preset from scratch on shards and write a shippable directory")
    t.add_argument("--data", type=_dirs, required=True, metavar="DIR[,DIR…]", help="training shards (folders)")
    t.add_argument("--val", type=Path, metavar="DIR", help="held-out shards (validation, gate calibration)")
    t.add_argument("--out", type=Path, required=True, metavar="DIR", help="backbone directory to write")
    t.add_argument("--backbone", default="drive", help="preset to train [drive]")
    t.add_argument("--init", type=Path, metavar="DIR",
                   help="go on from this backbone directory's weights (a DAgger round) [fresh weights from --seed]")
    t.add_argument("--vision-layers", dest="vision_layers", type=_at_least_one, metavar="N",
                   help="a vision tower N layers deep instead of the preset's (the written config says so; with "
                        "--init it must match that directory's)")
    t.add_argument("--query-speed", dest="query_speed", action="store_true",
                   help="the action queries carry the ego's speed as a number (BackboneConfig.query_speed); with "
                        "--init from weights without it, they are grown by its MLP, zero at first")
    t.add_argument("--speed-input-noise", dest="speed_input_noise", type=float, default=0.0, metavar="M_S",
                   help="std (m/s) of noise on that number in training (TrainConfig.speed_input_noise) [0]")
    t.add_argument("--steps", type=int, default=200)
    t.add_argument("--warmup", type=int, default=20, help="linear warm-up steps [20]")
    t.add_argument("--batch-size", dest="batch_size", type=int, default=8)
    t.add_argument("--lr", type=float, default=5e-4)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--ema", type=float, default=0.0, metavar="DECAY", help=EMA_HELP)
    t.add_argument("--prompt-speed-noise", dest="prompt_speed_noise", type=float, default=0.0, metavar="M_S",
                   help=NOISE_HELP + " [0]")
    t.add_argument("--prompt-speed-noise-rel", dest="prompt_speed_noise_rel", type=float, default=0.0,
                   metavar="FRAC", help=NOISE_REL_HELP + " [0]")
    t.add_argument("--path-weight", dest="path_weight", type=float, default=1.0, metavar="W", help=PATH_HELP + " [1]")
    t.add_argument("--text-weight", dest="text_weight", type=float, default=1.0, metavar="W",
                   help="weight of the commentary's cross-entropy against the L1 terms "
                        "(drive_train.TrainConfig.text_weight) [1]")
    t.add_argument("--text-speed-from-prompt", dest="text_speed_from_prompt", action="store_true",
                   help="with --prompt-speed-noise: the training commentary states the prompt's (noisy) speed, "
                        "not the true one (drive_train.TrainConfig.text_speed_from_prompt) [the true speed]")
    t.add_argument("--reason-weight", dest="reason_weight", type=float, default=1.0, metavar="W",
                   help="cross-entropy weight of the commentary's first word and reason (car / bend / gap) against "
                        "its other tokens (drive_train.TrainConfig.reason_weight) [1]")
    t.add_argument("--overspeed-weight", dest="overspeed_weight", type=float, default=1.0, metavar="W",
                   help="weight of a speed waypoint's L1 where it runs ahead of the expert's: a cautious lower "
                        "quantile instead of the median (drive_train.TrainConfig.overspeed_weight) [1]")
    t.add_argument("--overspeed-car-m", dest="overspeed_car_m", type=float, default=0.0, metavar="M",
                   help="only on rows whose nearest car is within M metres (TrainConfig.overspeed_car_m) [0: all]")
    t.add_argument("--slow-weight", dest="slow_weight", type=float, default=1.0, metavar="W",
                   help="weight of the speed waypoints' L1 on the rows where the expert brakes with a car within "
                        "20 m (drive_train.TrainConfig.slow_weight; shards with the expert's terms) [1]")
    t.add_argument("--aux-weight", dest="aux_weight", type=float, default=0.0, metavar="W",
                   help="weight of a training-only loss that makes the prompt's last position state what the "
                        "expert's reason rests on (drive_train.TrainConfig.aux_weight; shards with the expert's "
                        "terms) [0: off]")
    t.add_argument("--aux-outputs", dest="aux_outputs", default="all", choices=("all", "car+bend", "car"),
                   help="what the --aux-weight head states: all five terms, all but the IDM's rule, or the nearest "
                        "car's presence, gap and speed only (drive_train.TrainConfig.aux_outputs) [all]")
    t.add_argument("--aux-until", dest="aux_until", type=int, default=0, metavar="STEP",
                   help="the head's weight falls linearly to 0 at this step (drive_train.TrainConfig.aux_until) "
                        "[0: constant]")
    t.add_argument("--bucket-power", dest="bucket_power", type=float, default=0.0,
                   help=f"{BUCKET_HELP} [0]")
    t.add_argument("--log", type=Path, metavar="JSONL", help="loss log, one JSON line every --log-every steps")
    t.add_argument("--log-every", dest="log_every", type=int, default=10)
    t.add_argument("--json", type=Path, metavar="PATH", help="write the summary here")
    _view_option(t)
    t.add_argument("--no-progress", dest="progress", action="store_false")
    t.set_defaults(func=_train)

    r = sub.add_parser("reproduce", help="the shipped drive weights from scratch: collect the recipe's routes, train "
                                         "from its seed, fine-tune on the racetrack's close starts too, two DAgger "
                                         "rounds on the exit, a cautious speed near a car, ship (here: 20-28 min "
                                         "collection + 10 min the rounds' own, 33 + ~12 + 3 x 6 min training with "
                                         "native bf16, 61 + 20 + 3 x 12 min without)")
    r.add_argument("--work", type=Path, required=True, metavar="DIR",
                   help="shards (DIR/data, DIR/val; kept when already collected), loss log and summary")
    r.add_argument("--out", type=Path, required=True, metavar="DIR", help="backbone directory to write")
    r.add_argument("--workers", type=int, default=2, help="collection processes [2]")
    r.add_argument("--steps", type=int, help="override the recipe's training steps (a quick try)")
    r.add_argument("--scenarios", help="override the recipe's scenarios, comma-separated")
    r.add_argument("--seeds", type=_seeds, help="override the recipe's training seeds")
    r.add_argument("--train-seed", dest="train_seed", type=int,
                   help="override the recipe's training seed (weights and batch order; the data stay the same): "
                        "retrain on the kept shards to measure the spread between seeds")
    r.add_argument("--lr", type=float, help="override the recipe's peak learning rate")
    r.add_argument("--warmup", type=int, help="override the recipe's linear warm-up steps")
    r.add_argument("--ema", type=float, metavar="DECAY", help="override the recipe's weight average: " + EMA_HELP)
    r.add_argument("--prompt-speed-noise", dest="prompt_speed_noise", type=float, metavar="M_S",
                   help="override the recipe's " + NOISE_HELP)
    r.add_argument("--prompt-speed-noise-rel", dest="prompt_speed_noise_rel", type=float, metavar="FRAC",
                   help="override the recipe's " + NOISE_REL_HELP)
    r.add_argument("--path-weight", dest="path_weight", type=float, metavar="W",
                   help="override the recipe's " + PATH_HELP)
    r.add_argument("--bucket-power", dest="bucket_power", type=float,
                   help=BUCKET_HELP)
    r.add_argument("--finetune-steps", dest="finetune_steps", type=int,
                   help="override the fine-tune's steps (the second training, on the racetrack's close starts too)")
    r.add_argument("--no-finetune", dest="finetune", action="store_false",
                   help="the first training only (the recipe before the fine-tune, 2026-12-22)")
    r.add_argument("--no-dagger", dest="dagger", action="store_false",
                   help="without the recipe's two DAgger rounds on the exit (with --no-cautious: the weights "
                        "shipped 2026-12-23 to 12-24, docs/drive_model.md)")
    r.add_argument("--no-cautious", dest="cautious", action="store_false",
                   help="stop after the DAgger rounds, without the last training's cautious speed near a car (the "
                        "weights shipped 2026-12-24 to 12-25: docs/drive_model.md)")
    _view_option(r)
    _expert_option(r)
    r.add_argument("--no-progress", dest="progress", action="store_false")
    r.set_defaults(func=_reproduce)

    e = sub.add_parser("eval-text", help="greedy commentary vs the expert's on held-out frames")
    e.add_argument("--data", type=Path, required=True, metavar="DIR", help="held-out shards")
    e.add_argument("--backbone", default="drive", help="preset or directory [drive]")
    e.add_argument("--frames", type=int, default=200, help="evenly spaced frames [200]")
    e.add_argument("--json", type=Path, metavar="PATH")
    e.set_defaults(func=_eval_text)
    p.set_defaults(func=lambda args: p.print_help() or 2)


def _collect(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.drive_data import collect

    cfg = _config(args.backbone, args.camera_view)
    summary = collect(args.scenarios.split(","), args.seeds, args.out, cfg.camera_size, workers=args.workers,
                      driver=args.driver, progress=args.progress, camera_view=cfg.camera_view,
                      expert=_expert(args.expert))
    keys = ("camera_hw", "camera_view", "seeds", "driver", "expert", "frames", "scenarios")
    print(json.dumps({k: summary[k] for k in keys}, indent=2))
    return 0


def _train(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.drive_ship import run_training
    from bluevla.models.toolkit.drive_train import TrainConfig

    c = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed, log_every=args.log_every,
                    warmup_steps=args.warmup, bucket_power=args.bucket_power, ema_decay=args.ema,
                    prompt_speed_noise=args.prompt_speed_noise, prompt_speed_noise_rel=args.prompt_speed_noise_rel,
                    path_weight=args.path_weight, text_weight=args.text_weight,
                    text_speed_from_prompt=args.text_speed_from_prompt, reason_weight=args.reason_weight,
                    aux_weight=args.aux_weight, aux_outputs=args.aux_outputs, aux_until=args.aux_until,
                    slow_weight=args.slow_weight, speed_input_noise=args.speed_input_noise,
                    overspeed_weight=args.overspeed_weight, overspeed_car_m=args.overspeed_car_m)
    cfg = _config(args.backbone, args.camera_view, args.vision_layers, args.query_speed)
    summary = run_training(cfg, args.data, args.val, args.out, c, log_path=args.log, summary_path=args.json,
                           progress=args.progress, init_dir=args.init)
    return _print_summary(summary)


def _print_summary(summary: dict) -> int:
    keys = ("first", "last", "validation", "validation_last_step", "gate", "weights_mb", "train_minutes")
    print(json.dumps({k: summary[k] for k in keys if k in summary}, indent=2))
    return 0


def _recipe(args: argparse.Namespace):
    """The shipped recipe with reproduce's overrides (steps, scenarios, training seeds, training seed, buckets, EMA,
    learning rate, warm-up, prompt-speed noise, the labelling expert; the fine-tune's steps, or none; DAgger rounds;
    the cautious last training)."""
    import dataclasses

    from bluevla.models.toolkit.drive_ship import SHIPPED_RECIPE

    recipe, train = SHIPPED_RECIPE, SHIPPED_RECIPE.train
    overrides = {"steps": args.steps, "seed": args.train_seed, "bucket_power": args.bucket_power,
                 "ema_decay": args.ema, "lr": args.lr, "warmup_steps": args.warmup,
                 "prompt_speed_noise": args.prompt_speed_noise, "prompt_speed_noise_rel": args.prompt_speed_noise_rel,
                 "path_weight": args.path_weight}
    train = dataclasses.replace(train, **{k: v for k, v in overrides.items() if v is not None})
    if args.scenarios:
        recipe = dataclasses.replace(recipe, scenarios=tuple(args.scenarios.split(",")))
    if args.seeds:
        recipe = dataclasses.replace(recipe, train_seeds=tuple(args.seeds))
    finetune = recipe.finetune if args.finetune else None
    if finetune and args.finetune_steps is not None:
        finetune = dataclasses.replace(finetune, train=dataclasses.replace(finetune.train, steps=args.finetune_steps))
    dagger = recipe.dagger if args.dagger else ()
    cautious = recipe.cautious if args.cautious else None
    return dataclasses.replace(recipe, train=train, expert=_expert(args.expert), finetune=finetune, dagger=dagger,
                               cautious=cautious)


def _reproduce(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.drive_ship import reproduce

    summary = reproduce(_config("drive", args.camera_view), args.work, args.out, _recipe(args), workers=args.workers,
                        progress=args.progress)
    return _print_summary(summary)


def _eval_text(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.drive_eval import commentary_accuracy

    result = commentary_accuracy(args.backbone, args.data, args.frames)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "examples"}, indent=2))
    return 0
