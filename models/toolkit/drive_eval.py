"""Commentary quality on held-out simulator frames: the policy's greedy language-mode text vs the expert's.

Token accuracy: position by position over the expert's tokens (EOS included), a missing token counts as wrong;
exact match: the decoded text equals the expert's; plus how many answers end with EOS and their length in tokens.
Where the errors come from: the template (the text with its numbers masked, "Slowing down for the car ahead, #
m away.") says which reason the model gave; `template_match` is the share of frames that give the expert's
reason, with the token accuracy of those frames and of the others, the commonest confusions, and both measures per
scenario. `teacher_forced` splits the commentary's next-token accuracy and cross-entropy (expert's text fed in,
exact prompts) by the kind of token: the first word (keep / slow / wait), the reason after "for the", the ego's
speed ("at N m/s"), a distance ("N m away"), and the rest, with each kind's share of the cross-entropy.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bluevla.models.toolkit.drive_data import template, token_kind


def token_accuracy(predicted: list[int], expected: list[int]) -> float:
    """Fraction of `expected` positions where `predicted` has the same token."""
    hits = sum(p == e for p, e in zip(predicted, expected))
    return hits / max(len(expected), 1)


def commentary_accuracy(backbone: str | Path, data_dir: str | Path, n_frames: int = 200) -> dict[str, Any]:
    from bluevla.models import load_policy
    from bluevla.models.tokenizer import EOS
    from bluevla.models.toolkit.drive_data import load_shards
    from bluevla.models.toolkit.drive_train import make_dataset
    from bluevla.models.types import Frame

    policy = load_policy(str(backbone), gate_kind="never")
    tok, eos = policy.model.tokenizer, policy.model.eos_token_id
    data = make_dataset(load_shards(data_dir, policy.model.cfg.camera_view))
    idx = np.linspace(0, len(data) - 1, min(n_frames, len(data))).astype(int)
    acc, exact, ends, lengths, examples, same = [], [], [], [], [], []
    confusions: Counter[tuple[str, str]] = Counter()
    for i in idx:
        frame = Frame(data.images[i], float(data.speed[i]), data.target_points[i].astype(np.float32), mode="language")
        out = policy.infer(frame)
        expected_text = str(data.text[i])
        expected = tok.encode(expected_text + EOS, add_special_tokens=False).ids
        predicted = tok.encode((out.text or "") + (EOS if out.generated_tokens and out.text is not None else ""),
                               add_special_tokens=False).ids
        ended = out.generated_tokens < policy.max_new_tokens or predicted[-1:] == [eos]
        acc.append(token_accuracy(predicted if ended else predicted[:-1], expected))
        exact.append((out.text or "").strip() == expected_text)
        same.append(template(out.text or "") == template(expected_text))
        if not same[-1]:
            confusions[(template(expected_text), template(out.text or ""))] += 1
        ends.append(ended)
        lengths.append(out.generated_tokens)
        if len(examples) < 12:
            examples.append({"scenario": str(data.scenario[i]), "expert": expected_text, "model": out.text})
    return {"backbone": str(backbone), "data": str(data_dir), "frames": len(idx),
            "token_accuracy": float(np.mean(acc)), "exact_match": float(np.mean(exact)),
            "ends_with_eos": float(np.mean(ends)), "tokens_mean": float(np.mean(lengths)),
            "tokens_max": int(np.max(lengths)), "template_match": float(np.mean(same)),
            "token_accuracy_template_match": _mean_where(acc, same, True),
            "token_accuracy_template_mismatch": _mean_where(acc, same, False),
            "confusions": [{"expert": e, "model": m, "frames": n} for (e, m), n in confusions.most_common(6)],
            "by_scenario": _by_scenario(data.scenario[idx], acc, same),
            "teacher_forced": teacher_forced_by_kind(policy.model, data, idx), "examples": examples}


@torch.no_grad()
def teacher_forced_by_kind(model, data, idx: np.ndarray, batch_size: int = 16) -> dict[str, dict[str, float]]:
    """Next-token accuracy and cross-entropy on the expert's commentary (teacher-forced, exact prompts) per
    `token_kind`, each kind's share of the total cross-entropy, over rows `idx` of `data`."""
    from bluevla.models.toolkit.drive_batch import commentary_logits, packed_forward
    from bluevla.models.toolkit.drive_train import SampleMaker

    make, tok = SampleMaker(model), model.tokenizer
    count: dict[str, int] = defaultdict(int)
    nats: dict[str, float] = defaultdict(float)
    hits: dict[str, int] = defaultdict(int)
    for start in range(0, len(idx), batch_size):
        samples = [make(data, int(i)) for i in idx[start:start + batch_size]]
        _, hidden, sizes = packed_forward(model, samples)
        for h, s, (t, n_text) in zip(hidden, samples, sizes):
            logits = commentary_logits(model, h, t, n_text).float()
            ce = torch.nn.functional.cross_entropy(logits, s.text_ids, reduction="none").tolist()
            right = (logits.argmax(-1) == s.text_ids).tolist()
            pieces = [tok.decode([i]) for i in s.text_ids.tolist()]
            for j in range(len(pieces)):
                kind = token_kind(pieces, j)
                count[kind] += 1
                nats[kind] += ce[j]
                hits[kind] += right[j]
    total = max(sum(nats.values()), 1e-12)
    return {k: {"tokens": count[k], "accuracy": hits[k] / count[k], "ce": nats[k] / count[k],
                "share_of_ce": nats[k] / total} for k in sorted(count)}


def _by_scenario(scenarios: np.ndarray, acc: list[float], same: list[bool]) -> dict[str, dict[str, float]]:
    """Token accuracy and the share of frames with the expert's reason, per scenario of the evaluated frames."""
    out = {}
    for name in sorted(set(map(str, scenarios))):
        mask = [str(s) == name for s in scenarios]
        out[name] = {"frames": int(sum(mask)), "token_accuracy": _mean_where(acc, mask, True),
                     "template_match": _mean_where([float(x) for x in same], mask, True)}
    return out


def _mean_where(values: list[float], mask: list[bool], want: bool) -> float | None:
    chosen = [v for v, m in zip(values, mask) if m == want]
    return float(np.mean(chosen)) if chosen else None
