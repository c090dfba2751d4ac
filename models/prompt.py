"""SimLingo's prompt: token ids with image and target-point slots, and the embeddings that fill them.

`<|im_start|>user\\n<img>{512 × <IMG_CONTEXT>}</img>\\nCurrent speed: {v:.1f} m/s. Target waypoint:
<TARGET_POINT><TARGET_POINT>. What should the ego do next?<|im_end|><|im_start|>assistant\\n` (internlm2-chat,
no system prompt). Only the speed changes between frames, so the image part's ids are encoded once.
"""

from __future__ import annotations

import torch
from tokenizers import Tokenizer

from bluevla.models.tokenizer import IM_END, IM_START, IMG_CONTEXT, IMG_END, IMG_START, TARGET_POINT


def prompt_text(speed: float, num_image_tokens: int) -> str:
    return (
        f"{IM_START}user\n{IMG_START}{IMG_CONTEXT * num_image_tokens}{IMG_END}\n"
        f"Current speed: {speed:.1f} m/s. Target waypoint: {TARGET_POINT}{TARGET_POINT}. "
        f"What should the ego do next?{IM_END}{IM_START}assistant\n"
    )


class PromptBuilder:
    """Token ids of the prompt for a speed and an image-token count; the image prefix is tokenised once per count."""

    def __init__(self, tokenizer: Tokenizer):
        self.tokenizer = tokenizer
        self._heads: dict[int, list[int]] = {}

    def ids(self, speed: float, num_image_tokens: int) -> torch.Tensor:
        """(T,) int64 prompt ids; T = num_image_tokens + ~70 text tokens."""
        head = self._heads.get(num_image_tokens)
        if head is None:
            text = f"{IM_START}user\n{IMG_START}{IMG_CONTEXT * num_image_tokens}{IMG_END}\n"
            head = self._heads[num_image_tokens] = self.tokenizer.encode(text, add_special_tokens=False).ids
        tail = prompt_text(speed, 0).split(f"{IMG_END}\n", 1)[1]
        tail_ids = self.tokenizer.encode(tail, add_special_tokens=False).ids
        return torch.tensor(head + tail_ids, dtype=torch.long)


def prompt_embeddings(
    model, ids: torch.Tensor, image_tokens: torch.Tensor, target_points: torch.Tensor
) -> torch.Tensor:
    """Token embeddings (T, d) with the image tokens (N_img, d) and target-point embeddings in their slots."""
    emb = model.embed_tokens(ids)  # (T, d)
    image_slots = ids == model.image_token_id
    target_slots = ids == model.target_token_id
    if int(image_slots.sum()) != image_tokens.shape[0]:
        raise ValueError(f"prompt has {int(image_slots.sum())} image slots for {image_tokens.shape[0]} image tokens")
    emb[image_slots] = image_tokens.to(emb.dtype)
    emb[target_slots] = model.target_point_mlp(target_points.to(emb.dtype)).to(emb.dtype)  # (2, 2) → (2, d)
    return emb
