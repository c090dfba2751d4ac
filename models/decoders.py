"""Decoders: the action from query outputs, and greedy language generation (KV-cached or full recompute).

Both language strategies produce the same tokens (a test proves it); they differ only in cost:
the cached one feeds one token per step, the reference re-runs the whole sequence for every token.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from bluevla.models.prefill import Prefill, forward, prompt_cache, queries_after
from bluevla.models.types import raise_if_cancelled


@dataclass
class Generation:
    token_ids: list[int]  # generated ids, EOS included when it was produced
    text: str
    query_hidden: torch.Tensor  # (30, d) action query outputs after the text
    token_times: list[float] = field(default_factory=list)  # perf_counter() when each token was chosen


class TextStream:
    """Turns token ids into text pieces as they come; holds back incomplete UTF-8 sequences."""

    def __init__(self, tokenizer, eos_id: int, on_piece: Callable[[str], None] | None):
        self.tokenizer, self.eos_id, self.on_piece = tokenizer, eos_id, on_piece
        self.ids: list[int] = []
        self.text = ""

    def push(self, token_id: int) -> None:
        self.ids.append(token_id)
        if token_id == self.eos_id:
            return
        text = self.tokenizer.decode([i for i in self.ids if i != self.eos_id], skip_special_tokens=True)
        if text.endswith("\ufffd"):  # a multi-byte character is still incomplete
            return
        piece, self.text = text[len(self.text) :], text
        if piece and self.on_piece is not None:
            self.on_piece(piece)



def _greedy(model, hidden: torch.Tensor) -> int:
    return int(torch.argmax(model.logits(hidden)))


def generate_cached(
    model,
    prefill: Prefill,
    *,
    max_new_tokens: int,
    on_token: Callable[[str], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
) -> Generation:
    """Greedy text reusing the prefill's KV cache (cropped to the prompt), then the 30 queries after it."""
    cache = prompt_cache(model, prefill)
    stream = TextStream(model.tokenizer, model.eos_token_id, on_token)
    times: list[float] = []
    token = _greedy(model, prefill.hidden)  # the last prompt position predicts the first token
    while True:
        stream.push(token)
        times.append(time.perf_counter())
        if token == model.eos_token_id or len(stream.ids) >= max_new_tokens:
            break
        raise_if_cancelled(cancelled)
        h = forward(model, model.embed_token(token), cache)  # (1, d)
        token = _greedy(model, h[-1])
    raise_if_cancelled(cancelled)
    # The last chosen token is not in the cache yet: it goes in with the queries.
    query_hidden = queries_after(model, model.embed_token(token), cache, prefill.queries)
    return Generation(stream.ids, stream.text, query_hidden, times)


def generate_reference(
    model,
    prefill: Prefill,
    *,
    max_new_tokens: int,
    on_token: Callable[[str], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
) -> Generation:
    """SimLingo/BLUE's strategy: no KV cache, the whole [prompt ; text] sequence recomputed for every token."""
    stream = TextStream(model.tokenizer, model.eos_token_id, on_token)
    times: list[float] = []
    seq = prefill.prompt_embeds  # (T, d)
    while True:
        raise_if_cancelled(cancelled)
        token = _greedy(model, forward(model, seq)[-1])
        stream.push(token)
        times.append(time.perf_counter())
        seq = torch.cat([seq, model.embed_token(token)])
        if token == model.eos_token_id or len(stream.ids) >= max_new_tokens:
            break
    query_hidden = queries_after(model, seq, None, prefill.queries)  # (30, d) from one more full pass
    return Generation(stream.ids, stream.text, query_hidden, times)
