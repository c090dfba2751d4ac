"""One packed training pass that supervises both decoding modes of a backbone, as SimLingo trains.

Per sample the decoder sees ONE sequence, with an attention mask and position ids that make every part see exactly
what it sees at inference (policy.py, decoders.py):

    [prompt (T) ; direct queries (30) ; commentary (L, EOS last) ; language queries (30)]
    positions   0..T-1 ;   T..T+29    ;      T..T+L-1           ;      T+L..T+L+29

- direct queries: the prompt and the earlier direct queries (the fused prefill's [prompt ; queries]);
- commentary: the prompt and the earlier commentary, never the direct queries (the KV cache is cropped to the
  prompt before generating); teacher-forced: the last prompt position and each token predict the next token;
- language queries: the prompt, the whole commentary and the earlier language queries.

So one pass gives the direct action, the language action and the commentary logits; the prompt is computed once.
Rows of a batch are right-padded; a pad position attends only to itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from bluevla.models.prompt import prompt_embeddings


@dataclass(frozen=True)
class Sample:
    """One training frame, tokenised."""

    pixels: torch.Tensor  # (n_tiles, 3, S, S) normalised
    prompt_ids: torch.Tensor  # (T,) int64, image tokens expanded
    target_points: torch.Tensor  # (2, 2) ego frame metres
    text_ids: torch.Tensor  # (L,) int64 commentary ids, EOS last
    route: torch.Tensor  # (20, 2) ego frame metres
    speed_wps: torch.Tensor  # (10, 2) ego frame metres
    text_weights: torch.Tensor | None = None  # (L,) cross-entropy weight per commentary token (None: all 1)
    aux: torch.Tensor | None = None  # (5,) drive_train.aux_targets, NaN where one does not apply (None: no terms)
    speed_weight: float = 1.0  # weight of this row's speed-waypoint L1 in the total (drive_train.slow_rows)
    speed: float = 0.0  # m/s, the number a backbone with `query_speed` reads (TrainConfig.speed_input_noise)
    overspeed_weight: float = 1.0  # weight of its speed waypoints planned ahead of the expert's (overspeed_l1)


@dataclass(frozen=True)
class Losses:
    total: torch.Tensor
    direct_l1: float  # mean |route| + |speed_wps| error of the direct action, metres
    language_l1: float  # the same after the teacher-forced commentary
    text_ce: float  # commentary cross-entropy, nats per token
    text_accuracy: float  # teacher-forced next-token accuracy on the commentary
    aux: float | None = None  # the auxiliary loss (unweighted), when an aux head was given


def layout(t: int, n_q: int, n_text: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions (n,) and the allowed-attention matrix (n, n) bool of one packed row (module docstring)."""
    n = t + 2 * n_q + n_text
    part = torch.cat([torch.zeros(t), torch.ones(n_q), torch.full((n_text,), 2), torch.full((n_q,), 3)]).long()
    positions = torch.cat([torch.arange(t), t + torch.arange(n_q), t + torch.arange(n_text),
                           t + n_text + torch.arange(n_q)])
    idx = torch.arange(n)
    causal = idx[:, None] >= idx[None, :]
    same = part[:, None] == part[None, :]
    sees_prompt = part[None, :] == 0
    lang_sees_text = (part[:, None] == 3) & (part[None, :] == 2)
    allowed = (causal & same) | sees_prompt | lang_sees_text
    allowed &= causal | ~same  # within a part: causal (prompt columns are earlier than every later part)
    return positions, allowed


def _row_embeddings(model, s: Sample, image_tokens: torch.Tensor) -> torch.Tensor:
    prompt = prompt_embeddings(model, s.prompt_ids, image_tokens, s.target_points)  # (T, d)
    queries = model.query_embeddings(torch.tensor(s.speed)).to(prompt.dtype)
    return torch.cat([prompt, queries, model.embed_tokens(s.text_ids), queries])


def packed_forward(model, samples: list[Sample]) -> tuple[list[torch.Tensor], torch.Tensor, list[tuple[int, int]]]:
    """Decoder outputs (B, N, d) of the packed rows, plus each row's (T, L)."""
    n_q = model.cfg.num_queries
    pixels = torch.cat([s.pixels for s in samples])  # (B · n_tiles, 3, S, S)
    image = model.image_features(pixels)  # (B · n_img, d)
    per_row = image.shape[0] // len(samples)
    rows, sizes = [], []
    for i, s in enumerate(samples):
        rows.append(_row_embeddings(model, s, image[i * per_row:(i + 1) * per_row]))
        sizes.append((len(s.prompt_ids), len(s.text_ids)))
    n_max = max(r.shape[0] for r in rows)
    d = rows[0].shape[1]
    embeds = rows[0].new_zeros(len(rows), n_max, d)
    positions = torch.zeros(len(rows), n_max, dtype=torch.long)
    mask = torch.eye(n_max, dtype=torch.bool).repeat(len(rows), 1, 1)  # pads attend to themselves
    for i, (row, (t, n_text)) in enumerate(zip(rows, sizes)):
        n = row.shape[0]
        embeds[i, :n] = row
        pos, allowed = layout(t, n_q, n_text)
        positions[i, :n], mask[i, :n, :n] = pos, allowed
    additive = torch.zeros(mask.shape, dtype=embeds.dtype).masked_fill(~mask, torch.finfo(embeds.dtype).min)
    out = model.language_model(inputs_embeds=embeds, attention_mask=additive[:, None],
                               position_ids=positions.to(embeds.device), use_cache=False)
    return rows, out.last_hidden_state, sizes


def commentary_logits(model, hidden: torch.Tensor, t: int, n_text: int) -> torch.Tensor:
    """(L, vocab) logits predicting a packed row's L commentary tokens from its decoder outputs `hidden` (N, d):
    at the last prompt position (T = `t`), then at each commentary token but the last (after the direct queries)."""
    n_q = model.cfg.num_queries
    return model.logits(torch.cat([hidden[t - 1:t], hidden[t + n_q:t + n_q + n_text - 1]]))


def aux_loss(head: torch.nn.Module, last: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """The auxiliary loss of `head` on the last prompt positions' hidden states `last` (B, d) against `targets`
    (B, 5; drive_train.aux_targets, NaN: not applicable): binary cross-entropy on the first output (a car
    present), L1 on the others where they apply."""
    out = head(last.float())
    present = F.binary_cross_entropy_with_logits(out[:, 0], targets[:, 0])
    known = torch.isfinite(targets[:, 1:])
    l1 = (out[:, 1:] - torch.nan_to_num(targets[:, 1:])).abs()[known]
    return present + (l1.mean() if l1.numel() else out.sum() * 0.0)


def overspeed_l1(speed_wps: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The speed waypoints' L1 (n, 2) counted only where a predicted waypoint lies farther from the ego than the
    expert's (the plan faster than the expert's there), over all n waypoints as `F.l1_loss` averages."""
    ahead = speed_wps.norm(dim=-1) > target.norm(dim=-1)  # (n,)
    return ((speed_wps - target).abs().mean(-1) * ahead).mean()


def losses(model, samples: list[Sample], text_weight: float = 1.0, path_weight: float = 1.0,
           aux_head: torch.nn.Module | None = None, aux_weight: float = 0.0) -> Losses:
    """L1 on route and speed waypoints for both modes, plus cross-entropy on the commentary tokens. `path_weight`
    scales the route's L1 in the total only (the reported L1s stay unweighted, comparable between runs), as each
    sample's `speed_weight` scales its speed waypoints' L1. `aux_head`: plus `aux_weight` x `aux_loss` on the
    rows that have auxiliary targets. A sample's `overspeed_weight`: its speed waypoints ahead of the expert's weigh
    this much in the total instead of 1 (TrainConfig.overspeed_weight)."""
    _, hidden, sizes = packed_forward(model, samples)
    n_q = model.cfg.num_queries
    l1_direct, l1_lang, l1_routes, extra_speed, logits_all, targets_all = [], [], [], [], [], []
    for i, (s, (t, n_text)) in enumerate(zip(samples, sizes)):
        h = hidden[i]
        for queries, bucket in ((h[t:t + n_q], l1_direct), (h[t + n_q + n_text:t + 2 * n_q + n_text], l1_lang)):
            route, speed_wps = model.action_from_queries(queries)
            l1_route, l1_speed = F.l1_loss(route, s.route), F.l1_loss(speed_wps, s.speed_wps)
            bucket.append(l1_route + l1_speed)
            l1_routes.append(l1_route)
            if s.speed_weight != 1.0:
                extra_speed.append((s.speed_weight - 1.0) * l1_speed)
            if s.overspeed_weight != 1.0:
                extra_speed.append((s.overspeed_weight - 1.0) * overspeed_l1(speed_wps, s.speed_wps))
        logits_all.append(commentary_logits(model, h, t, n_text))
        targets_all.append(s.text_ids)
    logits, targets = torch.cat(logits_all), torch.cat(targets_all)
    ce = F.cross_entropy(logits.float(), targets)
    direct, language = torch.stack(l1_direct).mean(), torch.stack(l1_lang).mean()
    accuracy = float((logits.argmax(-1) == targets).float().mean())
    text_term = ce
    if any(s.text_weights is not None for s in samples):  # weighted per token; the reported ce stays unweighted
        weights = torch.cat([s.text_weights if s.text_weights is not None else torch.ones(len(s.text_ids))
                             for s in samples])
        text_term = (weights * F.cross_entropy(logits.float(), targets, reduction="none")).mean()
    total = direct + language + text_weight * text_term
    if path_weight != 1.0:  # kept out otherwise, so the default total is the same floats as before the option
        total = total + (path_weight - 1.0) * 2 * torch.stack(l1_routes).mean()  # both modes' route L1s
    if extra_speed:  # the weighted rows' speed L1s, over the batch as the mode's mean is
        total = total + torch.stack(extra_speed).sum() / len(samples)
    aux = None
    rows = [i for i, s in enumerate(samples) if s.aux is not None]
    if aux_head is not None and rows:
        last = torch.stack([hidden[i, sizes[i][0] - 1] for i in rows])
        aux_term = aux_loss(aux_head, last, torch.stack([samples[i].aux for i in rows]))
        total, aux = total + aux_weight * aux_term, aux_term.item()
    return Losses(total, direct.item(), language.item(), ce.item(), accuracy, aux)
