"""The policy: preprocess → vision → ONE prefill → gate → (language | direct) decoding, timed per stage.

The branch on the gate's decision lives here and nowhere else (`Policy.decide`). This is the fused strategy:
one pass over [prompt ; queries] gives the gate's input and the direct action, and the text reuses the prompt's
KV cache. SimLingo/BLUE's own code path, for comparison, is `bluevla.models.reference.ReferencePolicy`, which
overrides the three steps that differ (`_prefill`, `_generate`, `_direct_queries`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from bluevla.models import __version__
from bluevla.models.backbone import SimLingoBackbone
from bluevla.models.decoders import Generation, generate_cached
from bluevla.models.gate import Gate, GateContext, check_gate_fits
from bluevla.models.prefill import Prefill, fused_prefill
from bluevla.models.preprocess import preprocess
from bluevla.models.prompt import PromptBuilder, prompt_embeddings
from bluevla.models.types import (
    STAGES,
    Decision,
    Frame,
    ModelInfo,
    OnGate,
    OnToken,
    StageTimings,
    branch_name,
    raise_if_cancelled,
)


class _Stopwatch:
    def __init__(self) -> None:
        self.start = self.last = time.perf_counter()
        self.ms: dict[str, float] = dict.fromkeys(STAGES, 0.0)

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.ms[stage] += (now - self.last) * 1e3
        self.last = now

    def timings(self) -> StageTimings:
        return StageTimings(**self.ms, total=(time.perf_counter() - self.start) * 1e3)


@dataclass(frozen=True)
class PromptInputs:
    """One frame, tokenised and on the model's device."""

    pixels: torch.Tensor  # (n_tiles, 3, tile, tile) normalised
    ids: torch.Tensor  # (t,) prompt token ids with the image tokens expanded
    target_points: torch.Tensor  # (2, 2) ego frame metres


class Policy:
    """A frozen backbone + a gate. `infer` is synchronous and not thread-safe: one worker owns a policy."""

    strategy = "fused"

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
        frame: Frame,
        *,
        on_gate: OnGate | None = None,
        on_token: OnToken | None = None,
        cancelled: Callable[[], bool] | None = None,
    ) -> Decision:
        clock = _Stopwatch()
        inputs = self._inputs(frame)
        clock.lap("preprocess")
        raise_if_cancelled(cancelled)

        embeds = self._embed(inputs)  # (t, d)
        clock.lap("vision")
        raise_if_cancelled(cancelled)

        prefill = self._prefill(embeds)
        hidden = prefill.hidden.float().cpu().numpy().copy()  # (d,)
        clock.lap("prefill")

        prob = float(self.gate.probability(hidden, GateContext(speed=frame.speed, ego=frame.ego)))
        language = self.decide(frame.mode, prob)
        clock.lap("gate")
        if on_gate is not None:
            on_gate(prob, language)
        raise_if_cancelled(cancelled)

        gen: Generation | None = None
        if language:
            gen = self._generate(prefill, on_token=on_token, cancelled=cancelled)
            query_hidden = gen.query_hidden
            clock.lap("decode_language")
        else:
            query_hidden = self._direct_queries(prefill, inputs)
        route, speed_wps = self.model.action_from_queries(query_hidden)
        clock.lap("decode_action")

        timings = clock.timings()
        token_times = gen.token_times if gen is not None else []
        return Decision(
            route=route.float().cpu().numpy(),
            speed_wps=speed_wps.float().cpu().numpy(),
            text=gen.text if gen is not None else None,
            gate_prob=prob,
            branch=branch_name(language),
            mode=frame.mode,
            hidden=hidden,
            timings=timings,
            generated_tokens=len(gen.token_ids) if gen is not None else 0,
            ttft_ms=(token_times[0] - clock.start) * 1e3 if token_times else None,
            inter_token_ms=tuple(float(b - a) * 1e3 for a, b in zip(token_times, token_times[1:])),
        )

    # ---- the steps; the reference strategy overrides the last three

    def _inputs(self, frame: Frame) -> PromptInputs:
        cfg = self.cfg
        tiles = preprocess(frame.image, tile=cfg.vision.image_size, max_tiles=cfg.tile_grid[0] * cfg.tile_grid[1],
                           crop_bottom_fraction=cfg.crop_bottom_fraction)
        device = self.model.device
        return PromptInputs(
            pixels=torch.from_numpy(tiles.pixels).to(device),
            ids=self.prompts.ids(frame.speed, len(tiles.pixels) * cfg.tokens_per_tile).to(device),
            target_points=torch.from_numpy(frame.target_points).to(device),
        )

    def _embed(self, inputs: PromptInputs) -> torch.Tensor:
        image_tokens = self.model.image_features(inputs.pixels)  # (n_tiles · 256, d)
        return prompt_embeddings(self.model, inputs.ids, image_tokens, inputs.target_points)

    def _prefill(self, embeds: torch.Tensor) -> Prefill:
        return fused_prefill(self.model, embeds)

    def _generate(self, prefill: Prefill, *, on_token: OnToken | None,
                  cancelled: Callable[[], bool] | None) -> Generation:
        return generate_cached(self.model, prefill, max_new_tokens=self.max_new_tokens, on_token=on_token,
                               cancelled=cancelled)

    def _direct_queries(self, prefill: Prefill, inputs: PromptInputs) -> torch.Tensor:
        return prefill.query_hidden  # (30, d): the direct action came with the prefill

    # ----

    def warmup(self) -> None:
        """One frame through each branch, so the first real request does not pay for lazy initialisation."""
        image = np.zeros((*self.cfg.camera_size, 3), dtype=np.uint8)
        tp = np.array([[5.0, 0.0], [10.0, 0.0]], dtype=np.float32)
        self.infer(Frame(image, 0.0, tp, mode="direct"))
        self.infer(Frame(image, 0.0, tp, mode="language"))

    def info(self) -> ModelInfo:
        cfg = self.cfg
        return ModelInfo(
            backbone=cfg.name,
            seed=cfg.seed,
            device=str(self.model.device),
            strategy=self.strategy,
            hidden_size=self.hidden_size,
            parameters=sum(p.numel() for p in self.model.parameters()),
            vision={"hidden_size": cfg.vision.hidden_size, "num_layers": cfg.vision.num_layers,
                    "tile": cfg.vision.image_size, "patch": cfg.vision.patch_size},
            language={"num_layers": cfg.language.num_layers, "vocab_size": cfg.language.vocab_size,
                      "intermediate_size": cfg.language.intermediate_size},
            num_image_tokens=self.num_image_tokens,  # for a frame of cfg.camera_size
            image_size=tuple(cfg.camera_size),
            max_new_tokens=self.max_new_tokens,
            gate=self.gate.info(),
            version=__version__,
        )
