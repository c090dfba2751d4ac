"""Training a backbone from scratch on expert data, as SimLingo trains: both modes' actions and the commentary.

Each step packs a batch (drive_batch.py): L1 on `route` and `speed_wps` of the direct action (right after the
prompt) and of the language action (after the teacher-forced commentary), plus cross-entropy on the commentary.
Everything random comes from `TrainConfig.seed` (weights, batch order), so one command reproduces the weights on
one machine. Frames go through the serving preprocessing (`models/preprocess.py`) and prompt builder unchanged.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bluevla.clients.sim.expert import TERMS
from bluevla.models.backbone import SimLingoBackbone, build_backbone, with_query_speed
from bluevla.models.config import BackboneConfig
from bluevla.models.preprocess import preprocess
from bluevla.models.prompt import PromptBuilder
from bluevla.models.tokenizer import EOS
from bluevla.models.toolkit.drive_batch import Losses, Sample, losses
from bluevla.models.toolkit.drive_data import token_kind

SPOKEN_SPEED = re.compile(r"at \d+ m/s\.")  # the ego's speed in the expert's commentary (clients/sim/expert.py)
SLOW_DROP_M_S, SLOW_CAR_GAP_M = 2.0, 20.0  # `slow_rows`: how much the expert slows, how close the car is
STUCK_SPEED_M_S = 1.0  # frames of an expert stopped for a "bend" (its rare blocked routes) teach nothing good


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch_size: int = 16
    lr: float = 5e-4  # AdamW peak, after `warmup_steps` of linear warm-up, cosine to `lr * final_lr_frac`
    warmup_steps: int = 100
    final_lr_frac: float = 0.05
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    text_weight: float = 1.0  # commentary cross-entropy weight (the L1 terms weigh 1 each)
    # the route's (path's) L1 weight in both modes; the speed waypoints' stays 1. Lane keeping in the racetrack's
    # S-bend follows the held-out path fit there (docs/drive_model.md), which the speed error outweighs otherwise.
    path_weight: float = 1.0
    val_seeds_from: int = 50  # shards with seed >= this are held out (validation, gate calibration, text eval)
    log_every: int = 25
    balance_scenarios: bool = True  # each scenario ~equally often in the batches (highway routes are 4x shorter)
    # Within a scenario, rows of a rare situation (`action_buckets`: the commentary's reason x braking / steady /
    # accelerating) are drawn more often, as SimLingo samples from buckets: a bucket of n rows gets a share of its
    # scenario's draws proportional to n ** (1 - bucket_power). 0: uniform within the scenario; 1: buckets equal.
    bucket_power: float = 0.0
    seed: int = 0
    # The weights returned are an exponential moving average of the trained ones with this decay (0: the last step's
    # weights). Warm-up: the decay at step t is min(ema_decay, (1 + t) / (10 + t)), so early steps do not linger.
    ema_decay: float = 0.0
    # Std (m/s) of Gaussian noise on the speed written in the training prompts (clipped at 0; validation prompts stay
    # exact). One frame cannot show motion, so the prompt is the only speed cue, and a model that leans on it keeps
    # whatever speed it has (behaviour cloning's inertia problem): blurring it pushes the speed targets onto the scene.
    prompt_speed_noise: float = 0.0
    # Plus this fraction of the speed itself (std = prompt_speed_noise + prompt_speed_noise_rel x speed): blurs the
    # fast scenarios' speeds (merge, highway: 20-30 m/s) more than the racetrack's (6-12 m/s). Measured on seed 0 at
    # 0.15: merge solved as with 4 m/s, the racetrack lost all the same (docs/drive_model.md).
    prompt_speed_noise_rel: float = 0.0
    # The commentary states the ego's speed ("Keeping the lane at 14 m/s."). With noise on the prompt's speed the
    # true speed in the text cannot be read from the prompt, and the model learns to guess it from the picture
    # (15.9 % of the shipped weights' speed numbers right teacher-forced, reports/drive_eval_text.json; and the flag
    # did not teach the copy in 600 or 1000 steps: docs/drive_model.md). True: the training text states the speed
    # the prompt states, rounded as the expert rounds (the expert's own text where the prompt is exact).
    text_speed_from_prompt: bool = False
    # Cross-entropy weight of the commentary tokens that say what the ego does and why: the first word (Keeping /
    # Slowing / Waiting) and the reason after "for the" (car / bend / gap). Unweighted, the numbers (speeds,
    # distances) hold 77 % of the commentary's cross-entropy and the reason 22 %, while a wrong reason costs the
    # free-running text most of its token accuracy (reports/drive_eval_text.json: 92 % vs 31 %). Others weigh 1.
    reason_weight: float = 1.0
    # Weight of an auxiliary loss that makes the last prompt position (where the commentary's first token is read
    # from) state what the expert's reason rests on (`aux_targets`: the nearest car's presence, gap and speed
    # against the ego's, how much a bend cuts the free speed, the IDM's interaction against its free-road term),
    # from a small head used in training only (the shipped weights do not change shape). Probes of the shipped
    # weights found none of it in their states (docs/drive_model.md). 0: off; rows of shards collected before the
    # terms were recorded have none and are skipped.
    aux_weight: float = 0.0
    # Which of `aux_targets` the head is asked for (`AUX_OUTPUT_SETS`): "all" five, "car+bend" (not the IDM's
    # rule, a function of the ego's speed) or "car" (the nearest car's presence, gap and speed). Faded by step 2000,
    # "all" made the model follow the prompt's speed again (slope 0.84 on highway, the inertia the prompt noise is
    # there against), "car+bend" less (0.14-0.18 on highway and merge, where it then lost merge routes), "car" not
    # at all (docs/drive_model.md, "The head faded out of the first training").
    aux_outputs: str = "all"
    # The head's weight falls linearly from `aux_weight` to 0 at this step and stays 0 after it (0: constant), so
    # the image features are formed with the cars in them and the last steps belong to the action and text alone.
    aux_until: int = 0
    # Weight of the speed waypoints' L1 on the rows where the expert brakes with a car close (`slow_rows`: it ends its
    # speed waypoints more than 2 m/s under its speed, the nearest car within 20 m, alongside included). The exit's
    # failures are collisions at its lane changes, where the model drives 1-2 m/s faster than the expert beside the
    # car it should let by (docs/drive_model.md); those rows are 5.8 % of the exit's. 1: every row weighs the same.
    slow_weight: float = 1.0
    # Std (m/s) of Gaussian noise on the speed a backbone with `query_speed` reads as a number (clipped at 0; its
    # own seeded stream; validation reads the exact speed). The prompt's text keeps `prompt_speed_noise`.
    speed_input_noise: float = 0.0
    # Weight of a speed waypoint's L1 where it lies ahead of the expert's (the plan faster than the expert's), 1
    # elsewhere: the L1's median becomes a lower quantile, the cautious side of what the frame leaves uncertain (at
    # 3, the 25th percentile). The exit's crashes are plans 1.5-2.5 m/s faster than the expert's beside the car to
    # let by (reports/exit_crashes.json). 1: symmetric. Every row at 3 crawled the racetrack's bends (33 %).
    overspeed_weight: float = 1.0
    # > 0: `overspeed_weight` only on the rows whose nearest car (the expert's terms) is within this many metres
    # (alongside or behind included), the bends keeping the symmetric L1; 0: on every row.
    overspeed_car_m: float = 0.0
    # CPU bf16 autocast (weights stay fp32): None = only where the CPU has native bf16 matmuls (AMX or AVX512-BF16).
    # Without them PyTorch emulates bf16 and a step is ~15x slower (AMD EPYC, AVX2: 11.2 s vs 0.65 s at batch 8).
    bf16_autocast: bool | None = None


@dataclass
class Dataset:
    """Frames in memory: uint8 images and float targets, plus commentary strings."""

    images: np.ndarray  # (n, H, W, 3) uint8
    speed: np.ndarray  # (n,)
    target_points: np.ndarray  # (n, 2, 2)
    route: np.ndarray  # (n, 20, 2)
    speed_wps: np.ndarray  # (n, 10, 2)
    text: np.ndarray  # (n,) str
    scenario: np.ndarray  # (n,) str
    seed: np.ndarray  # (n,)
    terms: np.ndarray | None = None  # (n, len(TERMS)) the expert's decision terms (NaN: not recorded)

    def __len__(self) -> int:
        return len(self.speed)

    def subset(self, keep: np.ndarray) -> Dataset:
        return Dataset(**{k: (v[keep] if v is not None else None) for k, v in self.__dict__.items()})


def make_dataset(arrays: dict[str, np.ndarray]) -> Dataset:
    """`load_shards`' arrays without the frames stopped for a bend (STUCK_SPEED_M_S). Consumes `arrays`: the
    images are compacted in place (a copy of them would double the memory a large training set needs)."""
    data = Dataset(**{k: arrays.get(k) for k in Dataset.__dataclass_fields__})
    keep = ~((data.speed < STUCK_SPEED_M_S) & (np.char.find(data.text.astype(str), "bend") >= 0))
    images = _compact_rows(data.images, keep)
    data.images = None
    out = data.subset(keep)
    out.images = images
    return out


def _compact_rows(a: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The rows of `a` where `keep`, moved to its front in place (in order); returns that prefix (a view)."""
    if keep.all():
        return a
    kept = np.flatnonzero(keep)
    for dst in range(0, len(kept), 1024):  # chunks: the temporary is at most 1024 rows
        src = kept[dst:dst + 1024]
        a[dst:dst + len(src)] = a[src]
    return a[:len(kept)]


def split(data: Dataset, val_seeds_from: int) -> tuple[Dataset, Dataset]:
    val = data.seed >= val_seeds_from
    return data.subset(~val), data.subset(val)


class SampleMaker:
    """Dataset rows → tokenised `Sample`s, exactly as the policy would build the prompt for that frame."""

    def __init__(self, model: SimLingoBackbone, *, speed_noise: float = 0.0, speed_noise_rel: float = 0.0,
                 seed: int = 0, text_speed_from_prompt: bool = False, reason_weight: float = 1.0,
                 aux_outputs: str = "all", slow_weight: float = 1.0, speed_input_noise: float = 0.0,
                 overspeed_weight: float = 1.0, overspeed_car_m: float = 0.0):
        if aux_outputs not in AUX_OUTPUT_SETS:
            raise ValueError(f"aux_outputs: {aux_outputs!r} is not one of {', '.join(AUX_OUTPUT_SETS)}")
        self.model, self.cfg = model, model.cfg
        self.aux_outputs = aux_outputs  # `TrainConfig.aux_outputs`
        self.prompts = PromptBuilder(model.tokenizer)
        self._text_cache: dict[str, tuple[torch.Tensor, torch.Tensor | None]] = {}
        self.reason_weight = reason_weight  # `TrainConfig.reason_weight`
        self.slow_weight = slow_weight  # `TrainConfig.slow_weight`
        # `TrainConfig.prompt_speed_noise` and `_rel`; both 0 build the policy's exact prompts
        self.speed_noise, self.speed_noise_rel = speed_noise, speed_noise_rel
        self.text_speed_from_prompt = text_speed_from_prompt  # `TrainConfig.text_speed_from_prompt`
        self._rng = np.random.default_rng([seed, 1])  # its own stream: the batch order's stays unchanged
        self.speed_input_noise = speed_input_noise  # `TrainConfig.speed_input_noise`
        self.overspeed_weight, self.overspeed_car_m = overspeed_weight, overspeed_car_m  # `TrainConfig.overspeed_*`
        self._input_rng = np.random.default_rng([seed, 2])

    @property
    def noisy(self) -> bool:
        """Whether the prompts' speeds are blurred (False: the policy's exact prompts)."""
        return bool(self.speed_noise or self.speed_noise_rel)

    def prompt_speed(self, speed: float) -> float:
        if not self.noisy:
            return speed
        std = self.speed_noise + self.speed_noise_rel * speed
        return max(0.0, speed + float(self._rng.normal(0.0, std)))

    def input_speed(self, speed: float) -> float:
        """The number a `query_speed` backbone reads: the true speed, blurred by `speed_input_noise`."""
        if not self.speed_input_noise:
            return speed
        return max(0.0, speed + float(self._input_rng.normal(0.0, self.speed_input_noise)))

    def text_ids(self, text: str) -> torch.Tensor:
        return self._text(text)[0]

    def text_weights(self, text: str) -> torch.Tensor | None:
        """(L,) cross-entropy weights of `text`'s tokens (`reason_weight` on the first word and the reason), or
        None when every token weighs 1."""
        return self._text(text)[1]

    def _text(self, text: str) -> tuple[torch.Tensor, torch.Tensor | None]:
        cached = self._text_cache.get(text)
        if cached is None:
            tok = self.model.tokenizer
            ids = tok.encode(text + EOS, add_special_tokens=False).ids
            weights = None
            if self.reason_weight != 1.0:
                pieces = [tok.decode([i]) for i in ids]
                weights = torch.tensor([self.reason_weight if token_kind(pieces, j) in ("first", "reason") else 1.0
                                        for j in range(len(ids))])
            cached = self._text_cache[text] = (torch.tensor(ids, dtype=torch.long), weights)
        return cached

    def spoken(self, text: str, prompt_speed: float) -> str:
        """The commentary to train on: the expert's, with its speed ("at N m/s") restated as the prompt's speed
        when `text_speed_from_prompt` (the same text where the prompt is exact)."""
        if not (self.text_speed_from_prompt and self.noisy):
            return text
        return SPOKEN_SPEED.sub(f"at {prompt_speed:.0f} m/s.", text)

    def __call__(self, data: Dataset, i: int) -> Sample:
        cfg = self.cfg
        tiles = preprocess(data.images[i], tile=cfg.vision.image_size, max_tiles=cfg.tile_grid[0] * cfg.tile_grid[1],
                           crop_bottom_fraction=cfg.crop_bottom_fraction, jpeg_quality=cfg.jpeg_quality)
        speed = self.prompt_speed(float(data.speed[i]))
        text = self.spoken(str(data.text[i]), speed)
        return Sample(
            pixels=torch.from_numpy(tiles.pixels),
            prompt_ids=self.prompts.ids(speed, len(tiles.pixels) * cfg.tokens_per_tile),
            target_points=torch.from_numpy(np.asarray(data.target_points[i], np.float32)),
            text_ids=self.text_ids(text),
            route=torch.from_numpy(np.asarray(data.route[i], np.float32)),
            speed_wps=torch.from_numpy(np.asarray(data.speed_wps[i], np.float32)),
            text_weights=self.text_weights(text),
            aux=self.aux(data, i),
            speed_weight=self.speed_weight(data, i),
            speed=self.input_speed(float(data.speed[i])),
            overspeed_weight=self.row_overspeed_weight(data, i),
        )

    def speed_weight(self, data: Dataset, i: int) -> float:
        """`slow_weight` on the `slow_rows` of `data`, else 1."""
        if self.slow_weight == 1.0 or data.terms is None:
            return 1.0
        slow = slow_rows(data.speed[i:i + 1], data.speed_wps[i:i + 1], data.terms[i:i + 1])[0]
        return self.slow_weight if slow else 1.0

    def row_overspeed_weight(self, data: Dataset, i: int) -> float:
        """`overspeed_weight`, or with `overspeed_car_m` only on rows with a car that close (else 1)."""
        if self.overspeed_weight == 1.0 or not self.overspeed_car_m:
            return self.overspeed_weight
        if data.terms is None:
            return 1.0
        gap = float(data.terms[i, TERMS.index("gap_m")])
        return self.overspeed_weight if np.isfinite(gap) and abs(gap) < self.overspeed_car_m else 1.0

    def aux(self, data: Dataset, i: int) -> torch.Tensor | None:
        """Row `i`'s `aux_targets`, those outside `aux_outputs` set to NaN (not applicable, so not trained)."""
        targets = aux_targets(data.terms[i], float(data.speed[i])) if data.terms is not None else None
        if targets is not None:
            targets[AUX_OUTPUT_SETS[self.aux_outputs]:] = float("nan")
        return targets


AUX_PRESENT_M = 60.0  # a car this close along the route (the expert's look-ahead) counts as present
AUX_OUTPUTS = 5  # present (logit), gap, speed difference, bend cut, interaction - free
# `TrainConfig.aux_outputs` → how many of the leading outputs the head is trained on: "car" the nearest car's
# presence, gap and speed difference; "car+bend" also the bend's cut; "all" also the IDM's rule, whose free-road
# term 1 - (v / v0)^4 is a function of the ego's own speed (and so of the prompt's)
AUX_OUTPUT_SETS = {"all": AUX_OUTPUTS, "car+bend": 4, "car": 3}


def aux_weight_at(step: int, c: TrainConfig) -> float:
    """The head's weight at `step`: `aux_weight`, falling linearly to 0 at `aux_until` when that is set."""
    if c.aux_until <= 0:
        return c.aux_weight
    return c.aux_weight * max(0.0, 1.0 - step / c.aux_until)


def aux_targets(terms: np.ndarray, speed: float) -> torch.Tensor | None:
    """(AUX_OUTPUTS,) targets from one row's `decision_terms` (clients/sim/expert.TERMS order) and the ego's true
    speed, NaN where a target does not apply (gap and speed difference without a car): whether a car is within
    AUX_PRESENT_M, its gap / 20 m, its speed minus the ego's / 5 m/s, (cruise - v0) / 5 m/s (how much a bend cuts
    the free speed), and interaction - free clipped to ±2. None for a row whose terms were not recorded."""
    t = dict(zip(TERMS, np.asarray(terms, np.float64)))
    if not np.isfinite(t["v0"]):
        return None
    present = bool(np.isfinite(t["gap_m"]) and t["gap_m"] < AUX_PRESENT_M)
    gap = t["gap_m"] / 20.0 if present else np.nan
    dv = (t["obstacle_speed"] - speed) / 5.0 if present else np.nan
    bend = float(np.clip(t["cruise"] - t["v0"], 0.0, 20.0)) / 5.0
    rule = float(np.clip(t["interaction"] - t["free"], -2.0, 2.0))
    return torch.tensor([float(present), gap, dv, bend, rule], dtype=torch.float32)


def aux_head(hidden_size: int, seed: int) -> torch.nn.Module:
    """The training-only head that reads `aux_targets` from the last prompt position's hidden state."""
    with torch.random.fork_rng():  # its own draws: the global stream (and so the rest of training) stays as it was
        torch.manual_seed(seed + 17)
        return torch.nn.Sequential(torch.nn.Linear(hidden_size, 128), torch.nn.GELU(),
                                   torch.nn.Linear(128, AUX_OUTPUTS))


def cpu_has_native_bf16(cpuinfo: str | None = None) -> bool:
    """True when /proc/cpuinfo lists AMX-BF16 or AVX512-BF16 (elsewhere: False, including non-Linux hosts)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    flags = set(cpuinfo.split())
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def lr_at(step: int, c: TrainConfig) -> float:
    if step < c.warmup_steps:
        return c.lr * (step + 1) / c.warmup_steps
    t = (step - c.warmup_steps) / max(c.steps - c.warmup_steps, 1)
    return c.lr * (c.final_lr_frac + (1 - c.final_lr_frac) * 0.5 * (1 + math.cos(math.pi * t)))


def _row(step: int, loss: Losses, lr: float, started: float) -> dict[str, Any]:
    return {"step": step, "loss": float(loss.total.detach()), "direct_l1": loss.direct_l1,
            "language_l1": loss.language_l1, "text_ce": loss.text_ce, "text_accuracy": loss.text_accuracy,
            **({"aux": loss.aux} if loss.aux is not None else {}), "lr": lr,
            "elapsed_s": round(time.perf_counter() - started, 1)}


@torch.no_grad()
def evaluate(model: SimLingoBackbone, make: SampleMaker, data: Dataset, n: int, batch_size: int) -> dict[str, float]:
    """Teacher-forced losses on up to `n` evenly spaced frames of `data` (mean over batches)."""
    model.eval()
    idx = np.linspace(0, len(data) - 1, min(n, len(data))).astype(int)
    rows = []
    for k in range(0, len(idx), batch_size):
        loss = losses(model, [make(data, int(i)) for i in idx[k:k + batch_size]])
        rows.append([float(loss.total), loss.direct_l1, loss.language_l1, loss.text_ce, loss.text_accuracy])
    model.train()
    mean = np.mean(rows, axis=0)
    return dict(zip(("loss", "direct_l1", "language_l1", "text_ce", "text_accuracy"), map(float, mean)))


SPEED_WPS_DT_S = 0.25  # SimLingo's speed waypoints: positions at 0.25 s steps (models/types.py)
ACCEL_BUCKET_M_S2 = 1.0  # mean acceleration over the speed waypoints' 2.5 s beyond which a row brakes / accelerates
HARD_BRAKE_M_S2 = 3.0  # ... and beyond which it brakes hard (the expert's last-moment stops: a merging car)
MAX_BUCKET_BOOST = 5.0  # no row is drawn more than this many times as often as under uniform sampling in its scenario


def end_speed(speed_wps: np.ndarray) -> np.ndarray:
    """Speed (m/s) over the last step of speed waypoints (..., n, 2): the speed the action ends at."""
    speed_wps = np.asarray(speed_wps)
    return np.linalg.norm(speed_wps[..., -1, :] - speed_wps[..., -2, :], axis=-1) / SPEED_WPS_DT_S


def slow_rows(speed: np.ndarray, speed_wps: np.ndarray, terms: np.ndarray) -> np.ndarray:
    """(n,) bool: the rows where the expert brakes with a car close (`TrainConfig.slow_weight`): its speed waypoints
    (n, 10, 2) end more than SLOW_DROP_M_S under its speed (n,), and the nearest car's gap (`terms` (n, len(TERMS));
    negative alongside or behind, NaN: no car) is under SLOW_CAR_GAP_M."""
    gap = np.asarray(terms)[:, TERMS.index("gap_m")]
    with np.errstate(invalid="ignore"):
        close = gap < SLOW_CAR_GAP_M
    return close & (np.asarray(speed) - end_speed(speed_wps) > SLOW_DROP_M_S)


def action_buckets(data: Dataset) -> np.ndarray:
    """(n,) str: each row's situation, `reason|hard_brake`, `|brake`, `|steady` or `|accel`: the commentary with its
    numbers masked, and the mean acceleration from the current speed to the speed waypoints' last step."""
    from bluevla.models.toolkit.drive_data import template

    accel = (end_speed(data.speed_wps) - data.speed) / (SPEED_WPS_DT_S * data.speed_wps.shape[1])
    kind = np.select([accel < -HARD_BRAKE_M_S2, accel < -ACCEL_BUCKET_M_S2, accel > ACCEL_BUCKET_M_S2],
                     ["hard_brake", "brake", "accel"], "steady")
    return np.array([f"{template(str(t))}|{k}" for t, k in zip(data.text, kind)])


def sampling_weights(data: Dataset, c: TrainConfig) -> np.ndarray:
    """(n,) probabilities of drawing each row: scenarios equal, then buckets within a scenario by `bucket_power`."""
    groups = data.scenario if c.balance_scenarios else np.zeros(len(data), dtype=str)
    weights = np.zeros(len(data))
    for g in np.unique(groups):
        rows = np.flatnonzero(groups == g)
        if c.bucket_power:
            _, inverse, counts = np.unique(action_buckets(data.subset(rows)), return_inverse=True,
                                           return_counts=True)
        else:
            inverse, counts = np.zeros(len(rows), dtype=int), np.array([len(rows)])
        share = counts ** (1.0 - c.bucket_power)
        per_row = (share / share.sum())[inverse] / counts[inverse]  # sums to 1 over the scenario's rows
        per_row = np.minimum(per_row, MAX_BUCKET_BOOST / len(rows))
        weights[rows] = per_row / per_row.sum()
    return weights / weights.sum()


def batch_order(data: Dataset, c: TrainConfig) -> np.ndarray:
    """Row indices for all steps: epochs of permutations, or with `balance_scenarios` (or `bucket_power`) drawn with
    replacement by `sampling_weights`."""
    rng = np.random.default_rng(c.seed)
    n = c.steps * c.batch_size
    if not c.balance_scenarios and not c.bucket_power:
        return np.concatenate([rng.permutation(len(data)) for _ in range(n // len(data) + 1)])[:n]
    return rng.choice(len(data), size=n, p=sampling_weights(data, c))


def train(cfg: BackboneConfig, data: Dataset, c: TrainConfig, *, log_path: Path | None = None,
          val: Dataset | None = None, progress: bool = True,
          init: SimLingoBackbone | None = None) -> tuple[SimLingoBackbone, dict[str, Any]]:
    """Train a fresh backbone of `cfg` (weights seeded by `c.seed`) for `c.steps` steps, or go on from `init`'s
    weights (a DAgger round: the same architecture, a new schedule); returns it and a summary."""
    from tqdm import tqdm

    torch.manual_seed(c.seed)
    if init is not None and cfg.query_speed and not init.cfg.query_speed:
        init = with_query_speed(init)  # the same function until the speed's MLP is trained
    if init is not None and init.cfg.to_json() != dataclasses.replace(cfg, seed=init.cfg.seed).to_json():
        raise ValueError(f"init: its config ({init.cfg.name}) differs from the preset being trained ({cfg.name})")
    model = init if init is not None else build_backbone(dataclasses.replace(cfg, seed=c.seed))
    model.train().requires_grad_(True)
    make = SampleMaker(model, speed_noise=c.prompt_speed_noise, speed_noise_rel=c.prompt_speed_noise_rel, seed=c.seed,
                       text_speed_from_prompt=c.text_speed_from_prompt, reason_weight=c.reason_weight,
                       aux_outputs=c.aux_outputs, slow_weight=c.slow_weight,
                       speed_input_noise=c.speed_input_noise, overspeed_weight=c.overspeed_weight,
                       overspeed_car_m=c.overspeed_car_m)
    # validation sees the prompts (and the speed) the policy builds
    exact = SampleMaker(model) if make.noisy or make.speed_input_noise else make
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "embed" not in n]
    no_decay = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "embed" not in n)]
    head = aux_head(model.cfg.language.hidden_size, c.seed) if c.aux_weight > 0 else None
    groups = [{"params": decay, "weight_decay": c.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if head is not None:
        groups.append({"params": list(head.parameters()), "weight_decay": c.weight_decay})
    opt = torch.optim.AdamW(groups, lr=c.lr, betas=(0.9, 0.95))
    clipped = [p for g in groups for p in g["params"]]
    order = batch_order(data, c)
    params = [p.detach() for p in model.parameters()]  # views of the trained weights, for the average
    ema = [p.clone() for p in params] if c.ema_decay > 0 else None
    log = log_path.open("w") if log_path is not None else None
    started = time.perf_counter()
    first = last = None
    bf16 = cpu_has_native_bf16() if c.bf16_autocast is None else c.bf16_autocast
    bar = tqdm(range(c.steps), unit="step", desc="train-backbone", disable=not progress)
    try:
        for step in bar:
            lr = lr_at(step, c)
            for group in opt.param_groups:
                group["lr"] = lr
            batch = order[step * c.batch_size:(step + 1) * c.batch_size]
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                loss = losses(model, [make(data, int(i)) for i in batch], text_weight=c.text_weight,
                              path_weight=c.path_weight, aux_head=head, aux_weight=aux_weight_at(step, c))
            opt.zero_grad(set_to_none=True)
            loss.total.backward()
            torch.nn.utils.clip_grad_norm_(clipped, c.grad_clip)
            opt.step()
            if ema is not None:
                decay = min(c.ema_decay, (1 + step) / (10 + step))
                torch._foreach_lerp_(ema, params, 1 - decay)
            row = _row(step, loss, lr, started)
            first = first or row
            last = row
            bar.set_postfix(loss=f"{row['loss']:.2f}", direct=f"{loss.direct_l1:.2f}", lang=f"{loss.language_l1:.2f}",
                            ce=f"{loss.text_ce:.2f}", refresh=False)
            if log is not None and (step % c.log_every == 0 or step == c.steps - 1):
                log.write(json.dumps(row) + "\n")
                log.flush()
    finally:
        bar.close()
        if log is not None:
            log.close()
    model.eval().requires_grad_(False)
    summary = {"config": {**asdict(c), "bf16_autocast": bf16}, "train_frames": len(data), "first": first,
               "last": last, "train_minutes": round((time.perf_counter() - started) / 60, 2)}
    if ema is not None:
        if val is not None and len(val):
            summary["validation_last_step"] = evaluate(model, exact, val, 256, c.batch_size)
        torch._foreach_copy_(params, ema)
    if val is not None and len(val):
        summary["validation"] = evaluate(model, exact, val, 256, c.batch_size)
    model.eval().requires_grad_(False)
    return model, summary
