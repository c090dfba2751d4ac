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
from bluevla.models.batching import DecodeBatch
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
    speed: torch.Tensor  # () m/s, for a backbone with `query_speed`


@dataclass
class FrameRun:
    """One frame between its gate decision and its Decision: what `finish` (and a batched decode) needs."""

    frame: Frame
    clock: _Stopwatch
    inputs: PromptInputs
    prefill: Prefill
    hidden: np.ndarray  # (d,) the gate's input
    prob: float
    language: bool
    generation: Generation | None = None  # the text and the queries after it, once generated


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
        """One frame from start to finish: `begin`, the whole text when the gate picked language, `finish`."""
        run = self.begin([frame], on_gate=[on_gate], cancelled=[cancelled])[0]
        if isinstance(run, BaseException):
            raise run
        if run.language:
            run.generation = self._generate(run.prefill, on_token=on_token, cancelled=cancelled)
            run.clock.lap("decode_language")
        return self.finish(run)

    @torch.inference_mode()
    def begin(
        self,
        frames: list[Frame],
        *,
        on_gate: list[OnGate | None] | None = None,
        cancelled: list[Callable[[], bool] | None] | None = None,
    ) -> list[FrameRun | BaseException]:
        """Frames up to the gate's decision: preprocess, vision, the fused prefill, the gate. The vision tower
        runs once for all frames whose tiles have the same shape (every tile is its own image to the tower, so
        this changes no result); the prefill runs per frame (prompt lengths differ). A frame whose input is bad
        or whose client left comes back as its exception, and the others go on."""
        n = len(frames)
        on_gate = on_gate or [None] * n
        cancelled = cancelled or [None] * n
        out: list[FrameRun | BaseException | None] = [None] * n
        clocks = [_Stopwatch() for _ in frames]
        inputs: list[PromptInputs | None] = [None] * n
        for i, frame in enumerate(frames):
            try:
                inputs[i] = self._inputs(frame)
                clocks[i].lap("preprocess")
                raise_if_cancelled(cancelled[i])
            except Exception as exc:  # ValueError (bad input) or Cancelled: this frame only
                out[i] = exc
        live = [i for i in range(n) if out[i] is None]
        groups: dict[tuple[int, ...], list[int]] = {}
        for i in live:
            groups.setdefault(tuple(inputs[i].pixels.shape), []).append(i)
        image_tokens: dict[int, torch.Tensor] = {}
        for members in groups.values():
            start = time.perf_counter()
            pixels = torch.cat([inputs[i].pixels for i in members])
            feats = self.model.image_features(pixels)  # (frames · n_tiles · 256, d)
            share = (time.perf_counter() - start) * 1e3 / len(members)
            for i, part in zip(members, feats.chunk(len(members))):
                image_tokens[i] = part
                clocks[i].ms["vision"] += share
        for i in live:
            clock = clocks[i]
            clock.last = time.perf_counter()
            try:
                raise_if_cancelled(cancelled[i])
                embeds = prompt_embeddings(self.model, inputs[i].ids, image_tokens[i], inputs[i].target_points)
                prefill = self._prefill(embeds, queries=frames[i].mode != "language",
                                        query_embeds=self.model.query_embeddings(inputs[i].speed))
                hidden = prefill.hidden.float().cpu().numpy().copy()  # (d,)
                clock.lap("prefill")
                frame = frames[i]
                prob = float(self.gate.probability(hidden, GateContext(speed=frame.speed, ego=frame.ego)))
                language = self.decide(frame.mode, prob)
                clock.lap("gate")
                if on_gate[i] is not None:
                    on_gate[i](prob, language)
                raise_if_cancelled(cancelled[i])
                out[i] = FrameRun(frame, clock, inputs[i], prefill, hidden, prob, language)
            except Exception as exc:
                out[i] = exc
        return out  # type: ignore[return-value]

    @torch.inference_mode()
    def finish(self, run: FrameRun) -> Decision:
        """The action (after the text, or straight from the prefill) and the frame's Decision."""
        gen = run.generation
        query_hidden = gen.query_hidden if gen is not None else self._direct_queries(run.prefill, run.inputs)
        route, speed_wps = self.model.action_from_queries(query_hidden)
        clock = run.clock
        clock.lap("decode_action")
        timings = clock.timings()
        token_times = gen.token_times if gen is not None else []
        return Decision(
            route=route.float().cpu().numpy(),
            speed_wps=speed_wps.float().cpu().numpy(),
            text=gen.text if gen is not None else None,
            gate_prob=run.prob,
            branch=branch_name(run.language),
            mode=run.frame.mode,
            hidden=run.hidden,
            timings=timings,
            generated_tokens=len(gen.token_ids) if gen is not None else 0,
            ttft_ms=(token_times[0] - clock.start) * 1e3 if token_times else None,
            inter_token_ms=tuple(float(b - a) * 1e3 for a, b in zip(token_times, token_times[1:])),
        )

    def decode_batch(self) -> DecodeBatch:
        """An empty batch for the language frames this policy's `begin` hands over (the worker's scheduler)."""
        return DecodeBatch(self.model, max_new_tokens=self.max_new_tokens)

    @property
    def batches_decode(self) -> bool:
        """Whether the text of several frames can be generated together (`bluevla.models.batching`): the fused
        strategy's KV cache is what the batched decode extends; the reference has none."""
        return self.strategy == "fused"

    # ---- the steps; the reference strategy overrides the last three

    def _inputs(self, frame: Frame) -> PromptInputs:
        cfg = self.cfg
        tiles = preprocess(frame.image, tile=cfg.vision.image_size, max_tiles=cfg.tile_grid[0] * cfg.tile_grid[1],
                           crop_bottom_fraction=cfg.crop_bottom_fraction, jpeg_quality=cfg.jpeg_quality)
        device, dtype = self.model.device, self.model.dtype
        return PromptInputs(
            pixels=torch.from_numpy(tiles.pixels).to(device, dtype),
            ids=self.prompts.ids(frame.speed, len(tiles.pixels) * cfg.tokens_per_tile).to(device),
            target_points=torch.from_numpy(frame.target_points).to(device, dtype),
            speed=torch.tensor(float(frame.speed), device=device, dtype=dtype),
        )

    def _embed(self, inputs: PromptInputs) -> torch.Tensor:  # the reference's second vision pass
        image_tokens = self.model.image_features(inputs.pixels)  # (n_tiles · 256, d)
        return prompt_embeddings(self.model, inputs.ids, image_tokens, inputs.target_points)

    def _prefill(self, embeds: torch.Tensor, *, queries: bool, query_embeds: torch.Tensor | None = None) -> Prefill:
        """`queries=False`: the frame takes language whatever the gate says, so its direct action is never used.
        `query_embeds`: the frame's action queries (backbone.query_embeddings)."""
        return fused_prefill(self.model, embeds, queries=queries, query_embeds=query_embeds)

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
            dtype=str(self.model.dtype).removeprefix("torch."),
            strategy=self.strategy,
            hidden_size=self.hidden_size,
            parameters=sum(p.numel() for p in self.model.parameters()),
            vision={"hidden_size": cfg.vision.hidden_size, "num_layers": cfg.vision.num_layers,
                    "tile": cfg.vision.image_size, "patch": cfg.vision.patch_size},
            language={"num_layers": cfg.language.num_layers, "vocab_size": cfg.language.vocab_size,
                      "intermediate_size": cfg.language.intermediate_size},
            num_image_tokens=self.num_image_tokens,  # for a frame of cfg.camera_size
            image_size=tuple(cfg.camera_size),
            camera_view=cfg.camera_view,
            max_new_tokens=self.max_new_tokens,
            gate=self.gate.info(),
            version=__version__,
        )
