"""A byte-level BPE tokenizer built offline and deterministically, with the special tokens SimLingo's prompt uses.

No hub: the merges are learnt here from a fixed corpus of driving commentary with a total order on ties,
so every build gives the same `tokenizer.json`. A user's checkpoint directory may bring its own file.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from tokenizers import Tokenizer, decoders, models, pre_tokenizers

IM_START, IM_END = "<|im_start|>", "<|im_end|>"
IMG_START, IMG_END, IMG_CONTEXT = "<img>", "</img>", "<IMG_CONTEXT>"
TARGET_POINT = "<TARGET_POINT>"
PAD = "<|endoftext|>"
SPECIAL_TOKENS = (PAD, IM_START, IM_END, IMG_START, IMG_END, IMG_CONTEXT, TARGET_POINT)
EOS = IM_END  # internlm2-chat ends an assistant turn with <|im_end|>

_CORPUS = """
Current speed: 0.0 m/s. Target waypoint: What should the ego do next?
The road ahead is clear, so the ego accelerates to the speed limit and keeps its lane.
A pedestrian is crossing in front of the ego, so it brakes and waits until the crossing is clear.
The traffic light ahead is red; the ego slows down and stops before the stop line.
The traffic light turned green, so the ego starts driving and follows the route through the junction.
A vehicle is parked in the ego lane; the ego changes to the left lane to overtake it, then returns.
The lead vehicle is braking, so the ego keeps a safe distance and reduces its speed.
The ego turns right at the intersection after yielding to the oncoming traffic.
The ego turns left at the junction when there is a gap in the oncoming vehicles.
A cyclist is riding next to the ego, so it keeps distance and drives slowly.
Construction cones block the right lane; the ego merges into the left lane carefully.
An emergency vehicle is approaching from behind; the ego moves aside to let it pass.
The ego follows the lane on the highway and keeps a constant speed of twenty metres per second.
A car is cutting in from the adjacent lane; the ego brakes to avoid a collision.
The stop sign requires a full stop; the ego stops, checks the junction and continues.
The ego drives through the roundabout and takes the second exit.
Heavy traffic ahead: the ego slows down and follows the vehicle in front.
The ego accelerates to merge onto the highway between two vehicles.
There is an obstacle on the road, so the ego steers around it and continues on its route.
No hazards are visible; the ego continues straight at the current speed.
"""


# The `drive` preset's corpus: the privileged expert's commentary templates (clients/sim/expert.py) over the numbers
# they take, plus the prompt, so that a comment is a few whole-word tokens and numbers up to 99 are one token each.
DRIVE_CORPUS = "\n".join(
    [f"user\nCurrent speed: {v}.{v % 10} m/s. Target waypoint: What should the ego do next?\nassistant"
     for v in range(40)]
    + [f"Keeping the lane at {v} m/s." for v in range(100)]
    + [f"Slowing down for the bend at {v} m/s." for v in range(100)]
    + [f"Waiting for a gap to change lanes at {v} m/s." for v in range(100)]
    + [f"Slowing down for the car ahead, {d} m away." for d in range(100)]
    + [f"Yielding to the crossing car, {d} m ahead." for d in range(100)]
)


def _byte_words(text: str) -> Counter[tuple[str, ...]]:
    pre = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    words: Counter[tuple[str, ...]] = Counter()
    for line in text.strip().splitlines():
        for piece, _ in pre.pre_tokenize_str(line + "\n"):
            words[tuple(piece)] += 1
    return words


def _learn_merges(words: Counter[tuple[str, ...]], max_merges: int) -> list[tuple[str, str]]:
    """Greedy BPE: merge the most frequent adjacent pair; ties go to the lexicographically smallest pair."""
    merges: list[tuple[str, str]] = []
    words = Counter(words)
    while len(merges) < max_merges:
        pairs: Counter[tuple[str, str]] = Counter()
        for word, count in words.items():
            for a, b in zip(word, word[1:]):
                pairs[(a, b)] += count
        if not pairs:
            break
        best = min(pairs, key=lambda p: (-pairs[p], p))
        if pairs[best] < 2:
            break
        merges.append(best)
        merged: Counter[tuple[str, ...]] = Counter()
        for word, count in words.items():
            out, i = [], 0
            while i < len(word):
                if i + 1 < len(word) and (word[i], word[i + 1]) == best:
                    out.append(word[i] + word[i + 1])
                    i += 2
                else:
                    out.append(word[i])
                    i += 1
            merged[tuple(out)] += count
        words = merged
    return merges


def build_tokenizer(max_merges: int = 640, corpus: str | None = None) -> Tokenizer:
    """The project's tokenizer: 256 byte tokens, learnt merges, then the special tokens (ids are stable).
    `corpus`: the text the merges are learnt on (default: the general driving corpus above)."""
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    merges = _learn_merges(_byte_words(_CORPUS if corpus is None else corpus), max_merges)
    vocab = {ch: i for i, ch in enumerate(alphabet)}
    for a, b in merges:
        vocab.setdefault(a + b, len(vocab))
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges, fuse_unk=False))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens(list(SPECIAL_TOKENS))
    return tok


def load_tokenizer(path: str | Path) -> Tokenizer:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"tokenizer file not found: {path}")
    tok = Tokenizer.from_file(str(path))
    missing = [t for t in SPECIAL_TOKENS[1:] if tok.token_to_id(t) is None]
    if missing:
        raise ValueError(f"{path}: tokenizer lacks the special tokens {missing}")
    return tok
