"""A synthetic SimLingo release: SimLingo's / InternVL's public state-dict names and shapes (stated here from their
code, not derived from bluevla's converter), a Hydra config and an InternVL2 base folder with a byte-level
tokenizer. Small by default (one layer of each kind, the unit tests); `full_size()` gives InternVL2-1B's
dimensions (24 + 24 layers), written by `reports/measure_simlingo_fullsize.py`."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from tokenizers import Tokenizer, models, pre_tokenizers

C, V_HEADS, V_FFN, IMG, PATCH = 8, 2, 16, 28, 14  # InternViT: width, heads, MLP, tile side, patch → 2×2 patches
D, HEADS, KV, FFN = 16, 2, 1, 24  # Qwen2: hidden, heads, KV heads, FFN
R, ALPHA = 4, 12.0  # LoRA: scaling α/r = 3 (SimLingo's real 64/32 = 2)
BASE_SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<img>", "</img>", "<IMG_CONTEXT>"]
VOCAB = 256 + len(BASE_SPECIALS)
LM = "language_model.model.base_model.model."
TIED = (LM + "embed_tokens.weight", LM + "lm_head.weight", "adaptors.language.embed_tokens.weight",
        "adaptors.language.lm_head.weight")  # one tensor stored under every name


def full_size() -> dict:
    """InternVL2-1B (InternViT-300M + Qwen2-0.5B) as SimLingo fine-tunes it: LoRA r 32, α 64."""
    return {"D": 896, "HEADS": 14, "KV": 2, "IMG": 448, "C": 1024, "V_HEADS": 16, "V_FFN": 4096, "FFN": 4864,
            "VOCAB": 151_655, "vit_layers": 24, "lm_layers": 24, "R": 32, "ALPHA": 64.0}


def simlingo_key_spec(D=D, HEADS=HEADS, KV=KV, IMG=IMG, *, C=C, V_FFN=V_FFN, FFN=FFN, VOCAB=VOCAB,  # noqa: N803
                      vit_layers=1, lm_layers=1, R=R, **_) -> dict[str, tuple[int, ...]]:
    """SimLingo's state-dict names and shapes: DrivingModel.{vision_model.image_encoder.model (InternVLChatModel:
    vision_model, mlp1), language_model.model (PeftModel over Qwen2ForCausalLM), wp_encoder,
    adaptors.{driving, language}}."""
    vit = "vision_model.image_encoder.model.vision_model."
    spec = {vit + "embeddings.class_embedding": (1, 1, C), vit + "embeddings.patch_embedding.weight": (C, 3, PATCH,
            PATCH), vit + "embeddings.patch_embedding.bias": (C,),
            vit + "embeddings.position_embedding": (1, 1 + (IMG // PATCH) ** 2, C)}  # CLS + patches
    for i in range(vit_layers):
        layer = vit + f"encoder.layers.{i}."
        spec |= {layer + "attn.qkv.weight": (3 * C, C), layer + "attn.qkv.bias": (3 * C,),
                 layer + "attn.proj.weight": (C, C), layer + "attn.proj.bias": (C,), layer + "ls1": (C,),
                 layer + "ls2": (C,), layer + "mlp.fc1.weight": (V_FFN, C), layer + "mlp.fc1.bias": (V_FFN,),
                 layer + "mlp.fc2.weight": (C, V_FFN), layer + "mlp.fc2.bias": (C,)}
        spec |= {layer + f"norm{n}.{p}": (C,) for n in (1, 2) for p in ("weight", "bias")}
    mlp1 = "vision_model.image_encoder.model.mlp1."
    spec |= {mlp1 + "0.weight": (4 * C,), mlp1 + "0.bias": (4 * C,), mlp1 + "1.weight": (D, 4 * C),
             mlp1 + "1.bias": (D,), mlp1 + "3.weight": (D, D), mlp1 + "3.bias": (D,)}
    kv = KV * D // HEADS
    linears = {"self_attn.q_proj": (D, D), "self_attn.k_proj": (kv, D), "self_attn.v_proj": (kv, D),
               "self_attn.o_proj": (D, D), "mlp.gate_proj": (FFN, D), "mlp.up_proj": (FFN, D),
               "mlp.down_proj": (D, FFN)}
    for i in range(lm_layers):
        for name, (out, inp) in linears.items():
            p = LM + f"model.layers.{i}." + name
            spec |= {p + ".base_layer.weight": (out, inp), p + ".lora_A.default.weight": (R, inp),
                     p + ".lora_B.default.weight": (out, R)}
            if name in ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj"):
                spec[p + ".base_layer.bias"] = (out,)
        spec |= {LM + f"model.layers.{i}.input_layernorm.weight": (D,),
                 LM + f"model.layers.{i}.post_attention_layernorm.weight": (D,)}
    spec |= {LM + "model.norm.weight": (D,), LM + "model.embed_tokens.weight": (VOCAB, D)}
    spec |= dict.fromkeys(TIED, (VOCAB, D))
    spec |= {"wp_encoder.mlp.0.weight": (256, 2), "wp_encoder.mlp.0.bias": (256,), "wp_encoder.mlp.2.weight":
             (512, 256), "wp_encoder.mlp.2.bias": (512,), "wp_encoder.mlp.4.weight": (D, 512),
             "wp_encoder.mlp.4.bias": (D,)}
    drv = "adaptors.driving."
    spec |= {drv + "query_embeds_wps": (1, 20, D), drv + "query_embeds_speed": (1, 10, D),
             drv + "route_head.0.weight": (512, D), drv + "route_head.0.bias": (512,), drv + "route_head.2.weight":
             (256, 512), drv + "route_head.2.bias": (256,), drv + "route_head.4.weight": (2, 256),
             drv + "speed_wps_head.0.weight": (256, D), drv + "speed_wps_head.0.bias": (256,),
             drv + "speed_wps_head.2.weight": (2, 256)}
    return spec


def write_release(root: Path, state=None, D=D, HEADS=HEADS, KV=KV, IMG=IMG, *, scale: float = 0.5,  # noqa: N803
                  **size):
    """<root>/run/{.hydra/config.yaml, checkpoints/epoch=013.ckpt/pytorch_model.pt} and <root>/base; returns
    (run, base, state). `size`: C, V_HEADS, V_FFN, FFN, VOCAB, vit_layers, lm_layers, R, ALPHA (small defaults)."""
    c, v_heads, v_ffn = size.get("C", C), size.get("V_HEADS", V_HEADS), size.get("V_FFN", V_FFN)
    ffn, vocab, r, alpha = size.get("FFN", FFN), size.get("VOCAB", VOCAB), size.get("R", R), size.get("ALPHA", ALPHA)
    vit_layers, lm_layers = size.get("vit_layers", 1), size.get("lm_layers", 1)
    g = torch.Generator().manual_seed(0)
    if state is None:
        spec = simlingo_key_spec(D, HEADS, KV, IMG, C=c, V_FFN=v_ffn, FFN=ffn, VOCAB=vocab, vit_layers=vit_layers,
                                 lm_layers=lm_layers, R=r)
        state = {k: torch.randn(shape, generator=g) * scale for k, shape in spec.items() if k not in TIED}
        for alias in TIED:
            state[alias] = state[LM + "model.embed_tokens.weight"]  # the same tensor: saved once
    ckpt = root / "run" / "checkpoints" / "epoch=013.ckpt"
    ckpt.mkdir(parents=True)
    torch.save(state, ckpt / "pytorch_model.pt")
    (root / "run" / ".hydra").mkdir()
    (root / "run" / ".hydra" / "config.yaml").write_text(
        "model:\n  speed_wps_mode: 2d\n  predict_route_as_wps: true\n  language_model:\n"
        f"    variant: OpenGVLab/InternVL2-1B\n    lora: true\n    lora_alpha: {alpha}\n    lora_r: {r}\n"
        "    lora_dropout: 0.1\n")
    base = root / "base"
    base.mkdir()
    cfg = {"downsample_ratio": 0.5, "force_image_size": IMG, "ps_version": "v2", "select_layer": -1,
           "vision_config": {"hidden_size": c, "num_hidden_layers": vit_layers, "num_attention_heads": v_heads,
                             "intermediate_size": v_ffn, "image_size": IMG, "patch_size": PATCH,
                             "layer_norm_eps": 1e-6, "qkv_bias": True, "norm_type": "layer_norm",
                             "qk_normalization": False},
           "llm_config": {"architectures": ["Qwen2ForCausalLM"], "hidden_size": D, "num_hidden_layers": lm_layers,
                          "num_attention_heads": HEADS, "num_key_value_heads": KV, "intermediate_size": ffn,
                          "vocab_size": vocab, "rms_norm_eps": 1e-6, "rope_theta": 1e6,
                          "max_position_embeddings": 32768, "tie_word_embeddings": True}}
    (base / "config.json").write_text(json.dumps(cfg))
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    tok = Tokenizer(models.BPE(vocab={ch: i for i, ch in enumerate(alphabet)}, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.add_special_tokens(BASE_SPECIALS)
    tok.save(str(base / "tokenizer.json"))
    return root / "run", base, state
