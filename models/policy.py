"""The policy: preprocess → vision → ONE prefill → gate → (language | direct) decoding, timed per stage.

The branch on the gate's decision lives here and nowhere else. Two strategies compute the same decisions:
`fused` (one pass over [prompt ; queries], KV-cached text) and `reference` (SimLingo/BLUE's code path: no KV
cache, the vision tower and the decoder re-run for the action); `reference` exists for benchmarks.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from bluevla.models import __version__
from bluevla.models.backbone import SimLingoBackbone
from bluevla.models.decoders import generate_cached, generate_reference
from bluevla.models.gate import Gate, GateContext, check_gate_fits
from bluevla.models.preprocess import preprocess
from bluevla.models.prefill import fused_prefill, queries_after, reference_prefill
from bluevla.models.prompt import PromptBuilder, prompt_embeddings
from bluevla.models.types import MODES, STAGES, Decision, EgoState, raise_if_cancelled

STRATEGIES = ("fused", "reference")
CAMERA_SIZE = (512, 1024)  # (H, W) of SimLingo's front camera


class _Stopwatch:
    def __init__(self) -> None:
        self.start = self.last = time.perf_counter()
        self.ms: dict[str, float] = dict.fromkeys(STAGES, 0.0)

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.ms[stage] += (now - self.last) * 1e3
        self.last = now



def validate_inputs(speed: Any, target_points: Any, mode: str) -> tuple[float, np.ndarray]:
    try:
        speed = float(speed)
    except (TypeError, ValueError):
        raise ValueError(f"speed: expected a number, got {type(speed).__name__}") from None
    if not math.isfinite(speed):
        raise ValueError(f"speed: must be finite, got {speed}")
    try:
        tp = np.asarray(target_points, dtype=np.float32)
    except (TypeError, ValueError):
        raise ValueError("target_points: expected a float array of shape (2, 2)") from None
    if tp.shape != (2, 2):
        raise ValueError(f"target_points: shape must be (2, 2), got {tuple(tp.shape)}")
    if not np.all(np.isfinite(tp)):
        raise ValueError("target_points: must be finite")
    if mode not in MODES:
        raise ValueError(f"mode: must be one of {list(MODES)}, got {mode!r}")
    return speed, tp


class Policy:
    """A frozen backbone + a gate. `infer` is synchronous and not thread-safe: one worker owns a policy."""

    def __init__(self, model: SimLingoBackbone, gate: Gate, *, max_new_tokens: int | None = None):
        check_gate_fits(gate, model.hidden_size)
        self.model, self.gate = model, gate
        self.cfg = model.cfg
        self.max_new_tokens = max_new_tokens or model.cfg.max_new_tokens
        self.num_image_tokens = model.cfg.tokens_per_tile * model.cfg.tile_grid[0] * model.cfg.tile_grid[1]
        self.prompts = PromptBuilder(model.tokenizer)

    @property
    def hidden_size(self) -> int:
        return self.model.hidden_size

    @property
    def threshold(self) -> float:
        return self.gate.threshold

    def decide(self, mode: str, prob: float) -> bool:
        """THE branch: does this frame get language?"""
        return mode == "language" or (mode == "gate" and prob >= self.gate.threshold)

    @torch.inference_mode()
    def infer(
        self,
        image: np.ndarray | bytes,
        speed: float,
        target_points: np.ndarray,
        mode: str = "gate",
        *,
        ego: EgoState | None = None,
        on_gate: Callable[[float, bool], None] | None = None,
        on_token: Callable[[str], None] | None = None,
        cancelled: Callable[[], bool] | None = None,
        strategy: str = "fused",
    ) -> Decision:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy: must be one of {list(STRATEGIES)}, got {strategy!r}")
        speed, tp = validate_inputs(speed, target_points, mode)
        clock = _Stopwatch()
        cfg = self.cfg
        tiles = preprocess(image, tile=cfg.vision.image_size, max_tiles=cfg.tile_grid[0] * cfg.tile_grid[1],
                           crop_bottom_fraction=cfg.crop_bottom_fraction)
        device = self.model.device
        pixels = torch.from_numpy(tiles.pixels).to(device)
        ids = self.prompts.ids(speed, len(tiles.pixels) * cfg.tokens_per_tile).to(device)  # 512 image tokens here
        tp_t = torch.from_numpy(tp).to(device)
        clock.lap("preprocess")
        raise_if_cancelled(cancelled)

        model = self.model
        image_tokens = model.image_features(pixels)  # (n_tiles · 256, d)
        embeds = prompt_embeddings(model, ids, image_tokens, tp_t)
        clock.lap("vision")
        raise_if_cancelled(cancelled)

        prefill = fused_prefill(model, embeds) if strategy == "fused" else reference_prefill(model, embeds)
        hidden = prefill.hidden.float().cpu().numpy().copy()  # (d,)
        clock.lap("prefill")

        prob = float(self.gate.probability(hidden, GateContext(speed=speed, ego=ego)))
        language = self.decide(mode, prob)
        clock.lap("gate")
        if on_gate is not None:
            on_gate(prob, language)
        raise_if_cancelled(cancelled)

        text, token_ids, token_times = None, [], []
        if language:
            generate = generate_cached if strategy == "fused" else generate_reference
            gen = generate(model, prefill, max_new_tokens=self.max_new_tokens, on_token=on_token, cancelled=cancelled)
            text, token_ids, token_times, query_hidden = gen.text, gen.token_ids, gen.token_times, gen.query_hidden
            clock.lap("decode_language")
        elif strategy == "fused":
            query_hidden = prefill.query_hidden  # the direct action came with the prefill
        else:  # the reference re-encodes the image and runs [prompt ; queries] again
            again = prompt_embeddings(model, ids, model.image_features(pixels), tp_t)
            query_hidden = queries_after(model, again, None)
        route, speed_wps = model.action_from_queries(query_hidden)
        clock.lap("decode_action")

        total = (time.perf_counter() - clock.start) * 1e3
        ttft = (token_times[0] - clock.start) * 1e3 if token_times else None
        gaps = tuple(float(b - a) * 1e3 for a, b in zip(token_times, token_times[1:]))
        return Decision(
            route=route.float().cpu().numpy(),
            speed_wps=speed_wps.float().cpu().numpy(),
            text=text,
            gate_prob=prob,
            language=language,
            mode=mode,
            hidden=hidden,
            timings={**clock.ms, "total": total},
            generated_tokens=len(token_ids),
            ttft_ms=ttft,
            inter_token_ms=gaps,
            strategy=strategy,
        )

    def warmup(self) -> None:
        """One frame through each branch, so the first real request does not pay for lazy initialisation."""
        frame = np.zeros((*CAMERA_SIZE, 3), dtype=np.uint8)
        tp = np.array([[5.0, 0.0], [10.0, 0.0]], dtype=np.float32)
        self.infer(frame, 0.0, tp, mode="direct")
        self.infer(frame, 0.0, tp, mode="language")

    def info(self) -> dict[str, Any]:
        cfg = self.cfg
        n_params = sum(p.numel() for p in self.model.parameters())
        return {
            "backbone": cfg.name,
            "seed": cfg.seed,
            "device": str(self.model.device),
            "hidden_size": self.hidden_size,
            "vision": {"hidden_size": cfg.vision.hidden_size, "num_layers": cfg.vision.num_layers,
                       "tile": cfg.vision.image_size, "patch": cfg.vision.patch_size},
            "language": {"num_layers": cfg.language.num_layers, "vocab_size": cfg.language.vocab_size,
                         "intermediate_size": cfg.language.intermediate_size},
            "parameters": n_params,
            "num_image_tokens": self.num_image_tokens,  # for the 1024×512 camera
            "image_size": list(CAMERA_SIZE),
            "max_new_tokens": self.max_new_tokens,
            "gate": self.gate.info(),
            "threshold": self.threshold,
            "version": __version__,
        }
