"""The decoder passes over prompt embeddings: the fused one-pass prefill, and the reference's separate passes.

Fused: ONE forward over [prompt ; 30 action queries] with a KV cache. Attention is causal, so the output at
the last prompt position (the gate's input) does not see the queries, and the query outputs are exactly what a
cached prompt-then-queries pass would give: the direct action costs no extra pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from transformers import DynamicCache


@dataclass
class Prefill:
    """What one prefill leaves behind for the decoders."""

    hidden: torch.Tensor  # (d,) final (post-norm) hidden state at the last prompt token
    query_hidden: torch.Tensor | None  # (30, d) outputs at the action queries (fused, unless a text must come first)
    cache: DynamicCache | None  # KV cache over [prompt ; queries] (fused only; the prompt alone without queries)
    prompt_embeds: torch.Tensor  # (T, d)
    queries: torch.Tensor  # (30, d) the frame's action-query embeddings (backbone.query_embeddings)


def forward(model, embeds: torch.Tensor, cache: DynamicCache | None = None) -> torch.Tensor:
    """Run the Qwen2 decoder over embeds (n, d) → final hidden states (n, d); extends `cache` when given."""
    out = model.language_model(inputs_embeds=embeds[None], cache=cache, use_cache=cache is not None)
    return out.last_hidden_state[0]


def _queries(model, query_embeds: torch.Tensor | None, dtype: torch.dtype) -> torch.Tensor:
    """(30, d) a frame's action queries in `dtype`: `query_embeds`, or the learnt ones (a backbone without
    `query_speed`)."""
    return (model.action_queries if query_embeds is None else query_embeds).to(dtype)


def fused_prefill(model, prompt_embeds: torch.Tensor, *, queries: bool = True,
                  query_embeds: torch.Tensor | None = None) -> Prefill:
    """One pass over [prompt ; 30 action queries] that keeps the KV cache: the gate's hidden state and the direct
    action at once. `queries=False` (a frame that will take language whatever the gate says) leaves the queries
    out: they would be cropped from the cache unused, and the action comes after the text. `query_embeds`: the
    frame's action queries (`_queries`)."""
    n_prompt = prompt_embeds.shape[0]
    q = _queries(model, query_embeds, prompt_embeds.dtype)
    cache = DynamicCache(config=model.language_model.config)
    if not queries:
        h = forward(model, prompt_embeds, cache)  # (T, d)
        return Prefill(hidden=h[-1], query_hidden=None, cache=cache, prompt_embeds=prompt_embeds, queries=q)
    x = torch.cat([prompt_embeds, q])  # (T + 30, d)
    h = forward(model, x, cache)  # (T + 30, d)
    return Prefill(hidden=h[n_prompt - 1], query_hidden=h[n_prompt:], cache=cache, prompt_embeds=prompt_embeds,
                   queries=q)


def prompt_cache(model, prefill: Prefill) -> DynamicCache:
    """The prefill's KV cache cut back to the prompt (the queries' positions dropped, if it has them): where the
    text starts. In place: call it once per prefill."""
    if prefill.query_hidden is not None:
        prefill.cache.crop(-model.cfg.num_queries)  # negative: drop the last positions, keep the prompt's
    return prefill.cache


def reference_prefill(model, prompt_embeds: torch.Tensor, query_embeds: torch.Tensor | None = None) -> Prefill:
    """The reference: a prompt-only pass, no cache kept; the action needs a pass of its own."""
    h = forward(model, prompt_embeds)  # (T, d)
    q = _queries(model, query_embeds, prompt_embeds.dtype)
    return Prefill(hidden=h[-1], query_hidden=None, cache=None, prompt_embeds=prompt_embeds, queries=q)


def queries_after(model, embeds: torch.Tensor, cache: DynamicCache | None,
                  query_embeds: torch.Tensor | None = None) -> torch.Tensor:
    """Outputs (30, d) at the action queries (`query_embeds`, or the learnt ones) appended after `embeds` (the
    not-yet-cached tail, or all)."""
    x = torch.cat([embeds, _queries(model, query_embeds, embeds.dtype)])
    return forward(model, x, cache)[-model.cfg.num_queries :]
