"""Batched greedy decoding: one forward per step for every language frame in flight (the worker's scheduler).

Each frame joins with its own prefill cache (the prompt's keys and values, the queries cropped off), and the
frames' caches become one batch cache, left-padded to the longest prompt. A step feeds every row's last chosen
token at its own position (`position_ids`), with an attention mask that hides the padding, and reads back only
the chosen tokens. The batch cache is rebuilt only when rows join (the padding grows) and rows are selected out
when they finish; a finished row's keys and values are cut from the batch (padding dropped) for its action pass,
which is then exactly the one-frame path's `queries_after`. The batch cache's layers keep room for the whole text
budget (`RoomyLayer`), so a step writes its one new position in place instead of copying the cache (HF's
DynamicLayer concatenates: at 8 rows that copy was ~15 % of a step on a CPU). A row's tokens, hidden states and
action equal the one-frame path's up to float rounding (a test checks tokens exactly and the rest within 1e-5).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import torch
from transformers import DynamicCache
from transformers.cache_utils import DynamicLayer

from bluevla.models.decoders import Generation, TextStream
from bluevla.models.prefill import prompt_cache, queries_after
from bluevla.models.types import OnToken


@dataclass
class Row:
    """One frame's text in progress."""

    run: Any  # the policy's FrameRun (models/policy.py imports this module): prefill, clock, generation
    stream: TextStream
    token: int  # the last chosen token: not in the cache yet
    length: int  # positions in the cache that are this row's own (padding not counted)
    max_new_tokens: int
    times: list[float] = field(default_factory=list)  # perf_counter() when each token was chosen
    tag: object = None  # the caller's handle (the worker's job)

    @property
    def done(self) -> bool:
        return self.token == self.stream.eos_id or len(self.stream.ids) >= self.max_new_tokens


def _greedy_rows(model, hidden: torch.Tensor) -> list[int]:
    """(B, d) → B greedy token ids: the one thing read back from the device per step."""
    return torch.argmax(model.logits(hidden), dim=-1).tolist()


class RoomyLayer(DynamicLayer):
    """A DynamicLayer whose keys and values sit at the front of a longer buffer: `update` writes the new positions
    into the free room (nothing cached is copied) and grows the buffer only when the room runs out. `keys` and
    `values` are views of the filled part, so whatever HF reads (lengths, masks, attention) sees a plain cache."""

    def __init__(self, keys: torch.Tensor, values: torch.Tensor, room: int):
        super().__init__()
        self.lazy_initialization(keys, values)
        self.room = room
        self._store(keys, values)

    def _store(self, keys: torch.Tensor, values: torch.Tensor) -> None:
        b, h, n, d = keys.shape
        self._k = keys.new_empty((b, h, n + self.room, d))
        self._v = values.new_empty((b, h, n + self.room, d))
        self._k[:, :, :n], self._v[:, :, :n] = keys, values
        self._filled(n)

    def _filled(self, n: int) -> None:
        self._n = n
        self.keys, self.values = self._k[:, :, :n], self._v[:, :, :n]

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, *args, **kwargs):
        n, new = self._n, key_states.shape[-2]
        if n + new > self._k.shape[2]:
            self._store(self.keys, self.values)  # out of room: a longer buffer (one copy)
        self._k[:, :, n : n + new] = key_states
        self._v[:, :, n : n + new] = value_states
        self._filled(n + new)
        return self.keys, self.values

    def crop(self, tokens_to_remove: int) -> None:
        if tokens_to_remove > 0:
            raise ValueError("RoomyLayer.crop: give the number of positions to remove as a negative count")
        self._filled(self._n + tokens_to_remove)

    def batch_select_indices(self, indices: torch.Tensor) -> None:
        raise NotImplementedError("RoomyLayer: select rows by building a new cache (DecodeBatch._leave does)")

    def batch_repeat_interleave(self, repeats: int) -> None:
        raise NotImplementedError("RoomyLayer: repeat rows by building a new cache")


def _cache_of(config, keys: list[torch.Tensor], values: list[torch.Tensor], room: int = 0) -> DynamicCache:
    """A DynamicCache holding these per-layer tensors: as they are (no copy) with `room=0`, else copied once into
    buffers with `room` free positions after them (`RoomyLayer`)."""
    cache = DynamicCache(config=config)
    if room:
        cache.layers = [RoomyLayer(k, v, room) for k, v in zip(keys, values)]
        return cache
    for layer, k, v in zip(cache.layers, keys, values):
        layer.lazy_initialization(k, v)
        layer.keys, layer.values = k, v
    return cache


class DecodeBatch:
    """The language frames being decoded together. Not thread-safe: the worker thread owns it."""

    def __init__(self, model, *, max_new_tokens: int):
        self.model, self.max_new_tokens = model, max_new_tokens
        self.config = model.language_model.config
        self.room = max_new_tokens + 1  # free positions a (re)built batch cache keeps: a step never copies it
        self.rows: list[Row] = []
        self._cache: DynamicCache | None = None  # per layer (B, kv_heads, L, head_dim), rows left-padded to L
        self._mask: torch.Tensor | None = None  # (B, L) long: 1 where a position is the row's own
        # on the device, so that a step copies nothing to it: each row's next input token and its position
        self._tokens: torch.Tensor | None = None  # (B,)
        self._positions: torch.Tensor | None = None  # (B, 1)

    def __len__(self) -> int:
        return len(self.rows)

    def _tensors(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        return [la.keys for la in self._cache.layers], [la.values for la in self._cache.layers]

    @torch.inference_mode()
    def add(self, run, *, on_token: OnToken | None = None, tag: object = None) -> Row:
        """A frame whose gate chose language joins; its first token (from the prefill's hidden state) is chosen
        here. A frame done at once (EOS first, or a budget of one token) gets its action now and never joins."""
        model = self.model
        cache = prompt_cache(model, run.prefill)  # the prompt's keys/values, the queries' dropped
        stream = TextStream(model.tokenizer, model.eos_token_id, on_token)
        row = Row(run, stream, -1, cache.get_seq_length(), self.max_new_tokens, tag=tag)
        self._push(row, _greedy_rows(model, run.prefill.hidden[None])[0])
        if row.done:
            self._finish(row, cache)
            return row
        keys = [la.keys for la in cache.layers]
        values = [la.values for la in cache.layers]
        device = keys[0].device
        own = torch.ones((1, row.length), dtype=torch.long, device=device)
        token = torch.tensor([row.token], device=device)
        position = torch.tensor([[row.length]], device=device)
        if not self.rows:
            self._cache, self._mask = _cache_of(self.config, keys, values, self.room), own
            self._tokens, self._positions = token, position
        else:
            width = max(self._mask.shape[1], row.length)
            old_k, old_v = self._tensors()
            self._cache = _cache_of(
                self.config,
                [torch.cat([_pad_left(a, width), _pad_left(b, width)]) for a, b in zip(old_k, keys)],
                [torch.cat([_pad_left(a, width), _pad_left(b, width)]) for a, b in zip(old_v, values)],
                self.room,
            )
            self._mask = torch.cat([_pad_left(self._mask, width), _pad_left(own, width)])
            self._tokens, self._positions = torch.cat([self._tokens, token]), torch.cat([self._positions, position])
        self.rows.append(row)
        return row

    def _push(self, row: Row, token: int) -> None:
        row.token = token
        row.stream.push(token)
        row.times.append(time.perf_counter())

    def _finish(self, row: Row, own: DynamicCache) -> None:
        """The action queries after the row's text, on its own unpadded cache: the one-frame path's last pass."""
        row.run.clock.lap("decode_language")
        query_hidden = queries_after(self.model, self.model.embed_token(row.token), own, row.run.prefill.queries)
        row.run.generation = Generation(row.stream.ids, row.stream.text, query_hidden, row.times)

    @torch.inference_mode()
    def step(self) -> list[Row]:
        """One token for every row, in one forward. Returns the rows that finished: they have left the batch,
        and each carries its Generation (text, token times, the action queries' outputs) on `row.run`."""
        if not self.rows:
            return []
        model = self.model
        self._mask = torch.cat([self._mask, self._mask.new_ones((len(self.rows), 1))], 1)
        if len(self.rows) == 1:  # no padding: the one-frame step exactly (HF then builds no mask)
            masking = {}
        else:
            masking = {"attention_mask": self._mask, "position_ids": self._positions}
        out = model.language_model(inputs_embeds=model.embed_tokens(self._tokens)[:, None], cache=self._cache,
                                   use_cache=True, **masking)
        self._tokens = torch.argmax(model.logits(out.last_hidden_state[:, -1]), dim=-1)
        self._positions = self._positions + 1
        for row, token in zip(self.rows, self._tokens.tolist()):  # the one read-back (host sync) of a step
            row.length += 1
            self._push(row, token)
        return self._leave([i for i, r in enumerate(self.rows) if r.done], finish=True)

    def remove(self, rows: list[Row]) -> None:
        """Rows that must stop (their client left, the server shuts down): out of the batch, no action pass."""
        self._leave([i for i, r in enumerate(self.rows) if any(r is x for x in rows)], finish=False)

    def _leave(self, indices: list[int], *, finish: bool) -> list[Row]:
        if not indices:
            return []
        width = self._mask.shape[1]
        keys, values = self._tensors()
        gone = [self.rows[i] for i in indices]
        if finish:
            for i, row in zip(indices, gone):
                pad = width - row.length
                self._finish(row, _cache_of(self.config, [k[i : i + 1, :, pad:] for k in keys],
                                            [v[i : i + 1, :, pad:] for v in values]))
        keep = [i for i in range(len(self.rows)) if i not in indices]
        self.rows = [self.rows[i] for i in keep]
        if not keep:
            self._cache = self._mask = self._tokens = self._positions = None
            return gone
        index = torch.tensor(keep, device=self._mask.device)
        trim = width - max(r.length for r in self.rows)  # padding that every remaining row has
        self._cache = _cache_of(self.config, [k.index_select(0, index)[:, :, trim:] for k in keys],
                                [v.index_select(0, index)[:, :, trim:] for v in values], self.room)
        self._mask = self._mask.index_select(0, index)[:, trim:]
        self._tokens, self._positions = self._tokens.index_select(0, index), self._positions.index_select(0, index)
        return gone


def _pad_left(x: torch.Tensor, width: int) -> torch.Tensor:
    """Zeros on the left of the sequence axis (dim 2 of a (B, H, L, D) cache, dim 1 of a (B, L) mask)."""
    dim = 2 if x.dim() == 4 else 1
    missing = width - x.shape[dim]
    if missing == 0:
        return x
    shape = list(x.shape)
    shape[dim] = missing
    return torch.cat([x.new_zeros(shape), x], dim=dim)

