"""SimLingo's release layout → bluevla: a synthetic checkpoint written from SimLingo's / InternVL's public key names
(stated below, not derived from the converter), checked layer by layer against a direct computation."""

from __future__ import annotations

import datetime
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tokenizers import Tokenizer, models, pre_tokenizers

from bluevla.models.backbone import load_backbone, load_simlingo
from bluevla.service.cli import main

C, V_HEADS, V_FFN, IMG, PATCH = 8, 2, 16, 28, 14  # InternViT: width, heads, MLP, tile side, patch → 2×2 patches
D, HEADS, KV, FFN = 16, 2, 1, 24  # Qwen2: hidden, heads, KV heads, FFN
R, ALPHA = 4, 12.0  # LoRA: scaling α/r = 3 (SimLingo's real 64/32 = 2)
BASE_SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<img>", "</img>", "<IMG_CONTEXT>"]
VOCAB = 256 + len(BASE_SPECIALS)


def simlingo_key_spec(D=D, HEADS=HEADS, KV=KV, IMG=IMG) -> dict[str, tuple[int, ...]]:  # noqa: N803
    """SimLingo's state-dict names and shapes at small size: DrivingModel.{vision_model.image_encoder.model
    (InternVLChatModel: vision_model, mlp1), language_model.model (PeftModel over Qwen2ForCausalLM), wp_encoder,
    adaptors.{driving, language}}, one layer each."""
    vit, lm = "vision_model.image_encoder.model.vision_model.", "language_model.model.base_model.model."
    spec = {vit + "embeddings.class_embedding": (1, 1, C), vit + "embeddings.patch_embedding.weight": (C, 3, PATCH,
            PATCH), vit + "embeddings.patch_embedding.bias": (C,),
            vit + "embeddings.position_embedding": (1, 1 + (IMG // PATCH) ** 2, C)}  # CLS + patches
    layer = vit + "encoder.layers.0."
    spec |= {layer + "attn.qkv.weight": (3 * C, C), layer + "attn.qkv.bias": (3 * C,), layer + "attn.proj.weight":
             (C, C), layer + "attn.proj.bias": (C,), layer + "ls1": (C,), layer + "ls2": (C,),
             layer + "mlp.fc1.weight": (V_FFN, C), layer + "mlp.fc1.bias": (V_FFN,), layer + "mlp.fc2.weight":
             (C, V_FFN), layer + "mlp.fc2.bias": (C,)}
    spec |= {layer + f"norm{i}.{p}": (C,) for i in (1, 2) for p in ("weight", "bias")}
    mlp1 = "vision_model.image_encoder.model.mlp1."
    spec |= {mlp1 + "0.weight": (4 * C,), mlp1 + "0.bias": (4 * C,), mlp1 + "1.weight": (D, 4 * C),
             mlp1 + "1.bias": (D,), mlp1 + "3.weight": (D, D), mlp1 + "3.bias": (D,)}
    kv = KV * D // HEADS
    linears = {"self_attn.q_proj": (D, D), "self_attn.k_proj": (kv, D), "self_attn.v_proj": (kv, D),
               "self_attn.o_proj": (D, D), "mlp.gate_proj": (FFN, D), "mlp.up_proj": (FFN, D),
               "mlp.down_proj": (D, FFN)}
    for name, (out, inp) in linears.items():
        p = lm + "model.layers.0." + name
        spec |= {p + ".base_layer.weight": (out, inp), p + ".lora_A.default.weight": (R, inp),
                 p + ".lora_B.default.weight": (out, R)}
        if name in ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj"):
            spec[p + ".base_layer.bias"] = (out,)
    spec |= {lm + "model.layers.0.input_layernorm.weight": (D,), lm + "model.layers.0.post_attention_layernorm."
             "weight": (D,), lm + "model.norm.weight": (D,), lm + "model.embed_tokens.weight": (VOCAB, D),
             lm + "embed_tokens.weight": (VOCAB, D), lm + "lm_head.weight": (VOCAB, D),
             "adaptors.language.embed_tokens.weight": (VOCAB, D), "adaptors.language.lm_head.weight": (VOCAB, D)}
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


def write_release(root, state=None, D=D, HEADS=HEADS, KV=KV, IMG=IMG):  # noqa: N803
    """<root>/run/{.hydra/config.yaml, checkpoints/epoch=013.ckpt/pytorch_model.pt} and <root>/base."""
    g = torch.Generator().manual_seed(0)
    if state is None:
        state = {k: torch.randn(shape, generator=g) * 0.5 for k, shape in simlingo_key_spec(D, HEADS, KV, IMG).items()}
        lm = "language_model.model.base_model.model."
        for alias in (lm + "embed_tokens.weight", lm + "lm_head.weight", "adaptors.language.embed_tokens.weight",
                      "adaptors.language.lm_head.weight"):  # tied: one tensor stored under every name
            state[alias] = state[lm + "model.embed_tokens.weight"].clone()
    ckpt = root / "run" / "checkpoints" / "epoch=013.ckpt"
    ckpt.mkdir(parents=True)
    torch.save(state, ckpt / "pytorch_model.pt")
    (root / "run" / ".hydra").mkdir()
    (root / "run" / ".hydra" / "config.yaml").write_text(
        "model:\n  speed_wps_mode: 2d\n  predict_route_as_wps: true\n  language_model:\n"
        f"    variant: OpenGVLab/InternVL2-1B\n    lora: true\n    lora_alpha: {ALPHA}\n    lora_r: {R}\n"
        "    lora_dropout: 0.1\n")
    base = root / "base"
    base.mkdir()
    cfg = {"downsample_ratio": 0.5, "force_image_size": IMG, "ps_version": "v2", "select_layer": -1,
           "vision_config": {"hidden_size": C, "num_hidden_layers": 1, "num_attention_heads": V_HEADS,
                             "intermediate_size": V_FFN, "image_size": IMG, "patch_size": PATCH,
                             "layer_norm_eps": 1e-6, "qkv_bias": True, "norm_type": "layer_norm",
                             "qk_normalization": False},
           "llm_config": {"architectures": ["Qwen2ForCausalLM"], "hidden_size": D, "num_hidden_layers": 1,
                          "num_attention_heads": HEADS, "num_key_value_heads": KV, "intermediate_size": FFN,
                          "vocab_size": VOCAB, "rms_norm_eps": 1e-6, "rope_theta": 1e6,
                          "max_position_embeddings": 2048, "tie_word_embeddings": True}}
    (base / "config.json").write_text(json.dumps(cfg))
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    tok = Tokenizer(models.BPE(vocab={ch: i for i, ch in enumerate(alphabet)}, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.add_special_tokens(BASE_SPECIALS)
    tok.save(str(base / "tokenizer.json"))
    return root / "run", base, state


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    run, base, state = write_release(tmp_path_factory.mktemp("simlingo"))
    return run, base, state, load_simlingo(run, base=base)


def _ln(x, w, b):
    return F.layer_norm(x, (x.shape[-1],), w, b, eps=1e-6)


def test_vision_layer_with_fused_qkv_and_layer_scale_matches_remote_code(release):
    _, _, s, model = release
    p = "vision_model.image_encoder.model.vision_model.encoder.layers.0."
    x = torch.randn(1, 5, C)
    # InternVisionEncoderLayer: x + ls1·proj(attn(norm1 x)), qkv reshaped (B, N, 3, heads, head_dim)
    h = _ln(x, s[p + "norm1.weight"], s[p + "norm1.bias"])
    q, k, v = F.linear(h, s[p + "attn.qkv.weight"], s[p + "attn.qkv.bias"]).reshape(1, 5, 3, V_HEADS, -1) \
        .permute(2, 0, 3, 1, 4)
    att = ((q * (C // V_HEADS) ** -0.5) @ k.transpose(-2, -1)).softmax(-1) @ v
    x1 = x + s[p + "ls1"] * F.linear(att.transpose(1, 2).reshape(1, 5, C), s[p + "attn.proj.weight"],
                                      s[p + "attn.proj.bias"])
    h2 = _ln(x1, s[p + "norm2.weight"], s[p + "norm2.bias"])
    mlp = F.linear(F.gelu(F.linear(h2, s[p + "mlp.fc1.weight"], s[p + "mlp.fc1.bias"])), s[p + "mlp.fc2.weight"],
                   s[p + "mlp.fc2.bias"])
    want = x1 + s[p + "ls2"] * mlp
    got = model.vlm.model.vision_tower.encoder.layer[0](x)
    got = got[0] if isinstance(got, tuple) else got
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_image_tokens_match_extract_feature_with_pixel_shuffle_and_mlp1(release):
    _, _, s, model = release
    vit, mlp1 = "vision_model.image_encoder.model.vision_model.", "vision_model.image_encoder.model.mlp1."
    pixels = torch.randn(2, 3, IMG, IMG)
    layer = model.vlm.model.vision_tower.encoder.layer[0]  # checked against raw tensors in the test above
    patches = F.conv2d(pixels, s[vit + "embeddings.patch_embedding.weight"], s[vit + "embeddings.patch_embedding.bias"],
                       stride=PATCH).flatten(2).transpose(1, 2)
    emb = torch.cat([s[vit + "embeddings.class_embedding"].expand(2, 1, C), patches], 1) + s[vit + "embeddings."
                                                                                             "position_embedding"]
    out = layer(emb)
    out = (out[0] if isinstance(out, tuple) else out)[:, 1:]  # no final norm in InternViT; CLS dropped
    x = out.reshape(2, 2, 2, C)  # pixel_shuffle(0.5), ps_version v2, as in modeling_internvl_chat.py
    n, w, hh, c = x.shape
    x = x.view(n, w, hh // 2, c * 2).permute(0, 2, 1, 3).contiguous().view(n, hh // 2, w // 2, c * 4)
    x = x.permute(0, 2, 1, 3).reshape(2, -1, 4 * C)
    x = F.layer_norm(x, (4 * C,), s[mlp1 + "0.weight"], s[mlp1 + "0.bias"])  # nn.LayerNorm default eps 1e-5
    want = F.linear(F.gelu(F.linear(x, s[mlp1 + "1.weight"], s[mlp1 + "1.bias"])), s[mlp1 + "3.weight"],
                    s[mlp1 + "3.bias"]).reshape(-1, D)
    torch.testing.assert_close(model.image_features(pixels), want, atol=1e-5, rtol=1e-5)


def test_lora_linear_is_merged_with_alpha_over_r_from_the_hydra_config(release):
    _, _, s, model = release
    p = "language_model.model.base_model.model.model.layers.0.self_attn.q_proj."
    x = torch.randn(3, D)
    want = F.linear(x, s[p + "base_layer.weight"], s[p + "base_layer.bias"]) \
        + (ALPHA / R) * F.linear(F.linear(x, s[p + "lora_A.default.weight"]), s[p + "lora_B.default.weight"])
    got = model.language_model.layers[0].self_attn.q_proj(x)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    plain = F.linear(x, s[p + "base_layer.weight"], s[p + "base_layer.bias"])
    assert (got - plain).abs().max() > 1e-2  # the LoRA delta is really there


def test_heads_queries_and_target_point_encoder_follow_the_checkpoint(release):
    _, _, s, model = release
    d = "adaptors.driving."
    torch.testing.assert_close(model.action_queries[:20], s[d + "query_embeds_wps"][0])
    torch.testing.assert_close(model.action_queries[20:], s[d + "query_embeds_speed"][0])
    assert model.path_head[4].bias is None and model.speed_head[2].bias is None  # bias=False in SimLingo
    h = torch.randn(30, D)
    r = F.silu(F.linear(h[:20], s[d + "route_head.0.weight"], s[d + "route_head.0.bias"]))
    r = F.linear(F.silu(F.linear(r, s[d + "route_head.2.weight"], s[d + "route_head.2.bias"])),
                 s[d + "route_head.4.weight"]).cumsum(0)
    v = F.linear(F.silu(F.linear(h[20:], s[d + "speed_wps_head.0.weight"], s[d + "speed_wps_head.0.bias"])),
                 s[d + "speed_wps_head.2.weight"]).cumsum(0)
    route, speed = model.action_from_queries(h)
    torch.testing.assert_close(route, r, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(speed, v, atol=1e-5, rtol=1e-5)
    tp = torch.tensor([[5.0, 0.5], [12.0, -1.0]])
    want = F.linear(F.relu(F.linear(F.relu(F.linear(tp, s["wp_encoder.mlp.0.weight"], s["wp_encoder.mlp.0.bias"])),
                                    s["wp_encoder.mlp.2.weight"], s["wp_encoder.mlp.2.bias"])),
                    s["wp_encoder.mlp.4.weight"], s["wp_encoder.mlp.4.bias"])
    torch.testing.assert_close(model.target_point_mlp(tp), want, atol=1e-5, rtol=1e-5)


def test_tokenizer_gets_simlingos_tokens_after_the_base_vocabulary(release):
    _, _, s, model = release
    tok = model.tokenizer
    assert tok.token_to_id("<WAYPOINTS>") == VOCAB and tok.token_to_id("<TARGET_POINT>") == VOCAB + 7
    assert model.eos_token_id == tok.token_to_id("<|im_end|>") == 258
    # rows past the checkpoint's vocabulary repeat its last row (SimLingo clamps such ids to it)
    emb = model.embed_tokens(torch.tensor([VOCAB - 1, VOCAB + 7]))
    torch.testing.assert_close(emb[1], emb[0])
    torch.testing.assert_close(model.embed_tokens(torch.tensor([3]))[0],
                               s["language_model.model.base_model.model.model.embed_tokens.weight"][3])


def test_cli_writes_a_backbone_folder_and_the_release_folder_loads_directly(release, tmp_path, monkeypatch):
    run, base, _, model = release
    assert main(["convert", "simlingo", str(run), "--base", str(base), "--out", str(tmp_path / "bb")]) == 0
    monkeypatch.setenv("BLUEVLA_SIMLINGO_BASE", str(base))
    for loaded in (load_backbone(tmp_path / "bb"), load_backbone(run)):
        assert loaded.cfg == model.cfg
        a, b = loaded.state_dict(), model.state_dict()
        assert all(torch.equal(a[k], b[k]) for k in b)
    assert main(["convert", "simlingo", str(run), "--base", str(base), "--out", str(tmp_path / "bb")]) == 2


@pytest.mark.parametrize("edit, named", [
    ("extra", "adaptors.driving.extra.weight"),
    ("missing", "vision_model.image_encoder.model.vision_model.encoder.layers.0.ls2"),
    ("shape", "wp_encoder.mlp.2.weight"),
    ("untied", "adaptors.language.lm_head.weight"),
])
def test_a_wrong_missing_or_misshapen_key_fails_naming_it(tmp_path, edit, named):
    _, _, state = write_release(tmp_path / "ok")
    if edit == "extra":
        state[named] = torch.zeros(2, 2)
    elif edit == "missing":
        del state[named]
    elif edit == "shape":
        state[named] = torch.zeros(512, 255)
    else:
        state[named] = state[named] + 1.0
    run, base, _ = write_release(tmp_path / "bad", state)
    with pytest.raises(ValueError, match=named.replace(".", r"\.")):
        load_simlingo(run, base=base)


def test_pickled_objects_are_refused_not_executed(tmp_path):
    run, base, _ = write_release(tmp_path, {"x": torch.zeros(1), "when": datetime.date(2025, 1, 1)})
    with pytest.raises(ValueError, match="weights_only"):
        load_simlingo(run, base=base)


def test_converted_896_wide_checkpoint_serves_a_frame_behind_the_released_gate(shared_data, tmp_path):
    """448² tiles and d = 896 as SimLingo: a frame goes through the app, and BLUE's gate takes its hidden state."""
    from fastapi.testclient import TestClient

    from bluevla.models.gate import load_onnx_gate
    from bluevla.models.policy import Policy
    from bluevla.models.toolkit.gate_import import build_gate_module, import_blue, load_blue_checkpoint
    from bluevla.models.types import Frame
    from bluevla.service.app import create_app
    from bluevla.service.settings import Settings

    from serve_support import JSON, json_body, wait_ready

    run, base, _ = write_release(tmp_path, D=896, HEADS=14, KV=2, IMG=448)
    model = load_simlingo(run, base=base)
    assert model.hidden_size == 896 and model.cfg.tokens_per_tile == 256
    import_blue(shared_data / "blue_release" / "blue_simlingo_gate.pt", tmp_path / "blue.onnx")
    policy = Policy(model, load_onnx_gate(tmp_path / "blue.onnx"))
    image = torch.randint(0, 256, (512, 1024, 3), generator=torch.Generator().manual_seed(1), dtype=torch.uint8)
    with TestClient(create_app(Settings(max_body_bytes=4 * 1024 * 1024), policy)) as client:
        wait_ready(client)
        reply = client.post("/v1/act", content=json_body(image.numpy(), "gate"), headers=JSON)
    assert reply.status_code == 200, reply.text
    body = reply.json()
    assert len(body["route"]) == 20 and len(body["speed_wps"]) == 10
    # the served probability is BLUE's MLP on this model's prefill hidden state (d = 896)
    d = policy.infer(Frame(image.numpy(), 4.0, np.array([[6.0, 0.0], [14.0, 1.0]], np.float32), mode="direct"))
    module = build_gate_module(load_blue_checkpoint(shared_data / "blue_release" / "blue_simlingo_gate.pt")).eval()
    with torch.no_grad():
        want = float(module(torch.from_numpy(d.hidden[None]))[0])
    assert d.hidden.shape == (896,) and abs(body["gate_prob"] - want) < 1e-4
