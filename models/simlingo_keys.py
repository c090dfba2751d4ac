"""SimLingo's state-dict names (remote-code InternVL2 + PEFT + driving adaptors) → bluevla's native module names.

Source layout (docs/simlingo.md says where each name was read): the vision tower and projector live under
`vision_model.image_encoder.model.` (InternVLChatModel with its language model removed), the Qwen2 LLM under
`language_model.model.base_model.model.` (PeftModel → LoraModel → Qwen2ForCausalLM), the target-point encoder
under `wp_encoder.mlp.`, the action queries and heads under `adaptors.driving.`. Every source key is consumed
exactly once or is a listed alias (checked equal to the tensor it aliases); anything else is an error.
"""

from __future__ import annotations

import torch

from bluevla.models.config import BackboneConfig

VIT = "vision_model.image_encoder.model.vision_model."
MLP1 = "vision_model.image_encoder.model.mlp1."
LLM = "language_model.model.base_model.model."
DRIVE = "adaptors.driving."

_T_VIT, _T_PROJ, _T_LM = "vlm.model.vision_tower.", "vlm.model.multi_modal_projector.", "vlm.model.language_model."
# PEFT's "all-linear" wraps every nn.Linear of the decoder layers (not the LM head): the Qwen2 projections.
LORA_LINEARS = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj",
                "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")
_BIASED = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj")  # Qwen2: q/k/v carry a bias, o does not
# The same tensors stored a second time by SimLingo's module aliases (LLM.embed_tokens, LanguageAdaptor).
ALIASES = {
    LLM + "embed_tokens.weight": LLM + "model.embed_tokens.weight",
    "adaptors.language.embed_tokens.weight": LLM + "model.embed_tokens.weight",
    "adaptors.language.lm_head.weight": LLM + "lm_head.weight",
}


class _Mapped(dict):
    """Target name → tensor; remembers which source key each target came from (`origin`), for error messages."""

    def __init__(self, src: _Source):
        super().__init__()
        self.src, self.origin = src, {}

    def __setitem__(self, key: str, value: torch.Tensor) -> None:
        self.origin[key] = self.src.last
        super().__setitem__(key, value)


class _Source:
    """The checkpoint's tensors with use tracking: `take` a key once; `left()` lists what nobody took."""

    def __init__(self, state: dict[str, torch.Tensor]):
        self.state, self.used, self.last = state, set(), ""

    def take(self, key: str) -> torch.Tensor:
        if key not in self.state:
            raise ValueError(f"SimLingo checkpoint: missing key {key!r}")
        self.used.add(key)
        self.last = key
        return self.state[key].float()

    def left(self) -> list[str]:
        return sorted(set(self.state) - self.used)


def _lora_merge(src: _Source, prefix: str, scaling: float, rank: int) -> torch.Tensor:
    """W + (α/r)·B·A for one PEFT-wrapped Linear; W (out, in), A (r, in), B (out, r)."""
    a, b = src.take(prefix + ".lora_A.default.weight"), src.take(prefix + ".lora_B.default.weight")
    w = src.take(prefix + ".base_layer.weight")  # taken last: error messages name the base weight
    if a.shape != (rank, w.shape[1]) or b.shape != (w.shape[0], rank):
        raise ValueError(f"SimLingo checkpoint: {prefix}: LoRA shapes A {tuple(a.shape)}, B {tuple(b.shape)} do not "
                         f"fit base {tuple(w.shape)} with r = {rank} (from the Hydra config)")
    return w + scaling * (b @ a)


def map_state_dict(state: dict[str, torch.Tensor], cfg: BackboneConfig, *, lora_r: int, lora_alpha: float,
                   vocab_rows: int) -> dict[str, torch.Tensor]:
    """bluevla's state dict (fp32) from SimLingo's. `vocab_rows`: embedding rows bluevla keeps (≥ checkpoint's)."""
    src = _Source(state)
    out = _Mapped(src)
    c = cfg.vision.hidden_size
    out[_T_VIT + "embeddings.cls_token"] = src.take(VIT + "embeddings.class_embedding")  # (1, 1, C)
    out[_T_VIT + "embeddings.position_embeddings"] = src.take(VIT + "embeddings.position_embedding")  # (1, 1+P, C)
    for p in ("weight", "bias"):  # Conv2d(3, C, 14, stride 14)
        out[_T_VIT + f"embeddings.patch_embeddings.projection.{p}"] = src.take(VIT + f"embeddings.patch_embedding.{p}")
    for i in range(cfg.vision.num_layers):
        s, t = VIT + f"encoder.layers.{i}.", _T_VIT + f"encoder.layer.{i}."
        qkv = src.take(s + "attn.qkv.weight")  # (3C, C): rows [q; k; v], heads contiguous inside each
        if qkv.shape != (3 * c, c):
            raise ValueError(f"SimLingo checkpoint: {s}attn.qkv.weight has shape {tuple(qkv.shape)}, "
                             f"expected {(3 * c, c)}")
        for name, part in zip(("q_proj", "k_proj", "v_proj"), qkv.chunk(3, dim=0)):
            out[t + f"attention.{name}.weight"] = part
        if cfg.vision.qkv_bias:
            for name, part in zip(("q_proj", "k_proj", "v_proj"), src.take(s + "attn.qkv.bias").chunk(3)):
                out[t + f"attention.{name}.bias"] = part
        for p in ("weight", "bias"):
            out[t + f"attention.projection_layer.{p}"] = src.take(s + f"attn.proj.{p}")
            out[t + f"layernorm_before.{p}"] = src.take(s + f"norm1.{p}")  # LayerNorm (norm_type layer_norm)
            out[t + f"layernorm_after.{p}"] = src.take(s + f"norm2.{p}")
            out[t + f"mlp.fc1.{p}"] = src.take(s + f"mlp.fc1.{p}")
            out[t + f"mlp.fc2.{p}"] = src.take(s + f"mlp.fc2.{p}")
        out[t + "lambda_1"] = src.take(s + "ls1")  # layer scales (C,)
        out[t + "lambda_2"] = src.take(s + "ls2")
    # mlp1 = Sequential(LayerNorm(4C), Linear(4C, d), GELU, Linear(d, d)): indices 0, 1, 3
    for idx, name in ((0, "layer_norm"), (1, "linear_1"), (3, "linear_2")):
        for p in ("weight", "bias"):
            out[_T_PROJ + f"{name}.{p}"] = src.take(MLP1 + f"{idx}.{p}")
    scaling = lora_alpha / lora_r
    for i in range(cfg.language.num_layers):
        s, t = LLM + f"model.layers.{i}.", _T_LM + f"layers.{i}."
        for lin in LORA_LINEARS:
            out[t + f"{lin}.weight"] = _lora_merge(src, s + lin, scaling, lora_r)
            if lin in _BIASED:
                out[t + f"{lin}.bias"] = src.take(s + f"{lin}.base_layer.bias")
        for norm in ("input_layernorm", "post_attention_layernorm"):
            out[t + f"{norm}.weight"] = src.take(s + f"{norm}.weight")
    out[_T_LM + "norm.weight"] = src.take(LLM + "model.norm.weight")
    embed, head = src.take(LLM + "model.embed_tokens.weight"), src.take(LLM + "lm_head.weight")
    for alias, target in ALIASES.items():
        if alias in src.state:
            if not torch.equal(src.take(alias), src.state[target].float()):
                raise ValueError(f"SimLingo checkpoint: {alias!r} should be the same tensor as {target!r} but differs")
    if cfg.language.tie_word_embeddings and not torch.equal(embed, head):
        raise ValueError(f"SimLingo checkpoint: {LLM}lm_head.weight differs from the token embedding, "
                         "but the base config ties them (tie_word_embeddings)")
    out[_T_LM + "embed_tokens.weight"] = _pad_rows(embed, vocab_rows)
    out["vlm.lm_head.weight"] = _pad_rows(head, vocab_rows)
    for idx in (0, 2, 4):  # Linear(2, 256), ReLU, Linear(256, 512), ReLU, Linear(512, d)
        for p in ("weight", "bias"):
            out[f"target_point_mlp.{idx}.{p}"] = src.take(f"wp_encoder.mlp.{idx}.{p}")
    wps, spd = src.take(DRIVE + "query_embeds_wps"), src.take(DRIVE + "query_embeds_speed")  # (1, 20, d), (1, 10, d)
    out["action_queries"] = torch.cat([wps.reshape(-1, wps.shape[-1]), spd.reshape(-1, spd.shape[-1])])
    for s_head, t_head, idxs in (("route_head", "path_head", (0, 2, 4)), ("speed_wps_head", "speed_head", (0, 2))):
        for idx in idxs:
            out[f"{t_head}.{idx}.weight"] = src.take(DRIVE + f"{s_head}.{idx}.weight")
            if idx != idxs[-1] or cfg.head_out_bias:  # SimLingo: last Linear has bias=False
                out[f"{t_head}.{idx}.bias"] = src.take(DRIVE + f"{s_head}.{idx}.bias")
    left = src.left()
    if left:
        shown = ", ".join(f"{k} {tuple(state[k].shape)}" for k in left[:8])
        raise ValueError(f"SimLingo checkpoint: {len(left)} keys not used by the conversion: {shown}"
                         + (" …" if len(left) > 8 else ""))
    return out


def _pad_rows(matrix: torch.Tensor, rows: int) -> torch.Tensor:
    """Rows added for tokens past the checkpoint's vocabulary copy its last row: SimLingo clamps such ids to the
    last row when embedding (LanguageAdaptor), and copies of it never win a greedy argmax over the original."""
    if rows <= matrix.shape[0]:
        return matrix
    return torch.cat([matrix, matrix[-1:].expand(rows - matrix.shape[0], -1)])


def check_against(model_state: dict[str, torch.Tensor], mapped: dict[str, torch.Tensor]) -> None:
    """Every target parameter filled with its exact shape; names both sides of any mismatch."""
    missing = sorted(set(model_state) - set(mapped))
    extra = sorted(set(mapped) - set(model_state))
    origin = getattr(mapped, "origin", {})
    wrong = [f"{origin.get(k, '?')} → {k}: checkpoint {tuple(mapped[k].shape)}, model {tuple(model_state[k].shape)}"
             for k in sorted(set(mapped) & set(model_state)) if mapped[k].shape != model_state[k].shape]
    if missing or extra or wrong:
        raise ValueError("SimLingo checkpoint does not fit the base config: "
                         + "; ".join(filter(None, [f"unfilled {missing[:5]}" if missing else "",
                                                   f"unexpected {extra[:5]}" if extra else "",
                                                   f"wrong shapes {wrong[:5]}" if wrong else ""])))
