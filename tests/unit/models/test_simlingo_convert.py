"""SimLingo's release layout → bluevla: a synthetic checkpoint written from SimLingo's / InternVL's public key names
(stated below, not derived from the converter), checked layer by layer against a direct computation."""

from __future__ import annotations

import datetime

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from simlingo_release import ALPHA, IMG, PATCH, V_HEADS, VOCAB, C, D, R, write_release

from bluevla.models.backbone import load_backbone, load_simlingo
from bluevla.service.cli import main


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


def _byte_chars() -> dict[int, str]:
    """GPT-2's byte → character table of byte-level BPE, written out: printable Latin-1 bytes stand for
    themselves, the other 68 take the code points from 256 up, in byte order."""
    keep = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    table, extra = {b: chr(b) for b in keep}, 0
    for b in range(256):
        if b not in table:
            table[b] = chr(256 + extra)
            extra += 1
    return table


def test_prompt_ids_follow_simlingos_template_token_by_token(release):
    """The converted tokenizer's prompt, against a list built by hand: each special token by its id, each byte of
    the text by its byte-level symbol (the synthetic base vocabulary has no merges), in SimLingo's template order."""
    from bluevla.models.prompt import PromptBuilder

    tok = release[3].tokenizer
    chars = _byte_chars()

    def text(s: str) -> list[int]:
        return [tok.token_to_id(chars[b]) for b in s.encode()]

    def sp(name: str) -> list[int]:
        return [tok.token_to_id(name)]

    want = (sp("<|im_start|>") + text("user\n") + sp("<img>") + sp("<IMG_CONTEXT>") * 4 + sp("</img>")
            + text("\nCurrent speed: 7.3 m/s. Target waypoint: ") + sp("<TARGET_POINT>") * 2
            + text(". What should the ego do next?") + sp("<|im_end|>") + sp("<|im_start|>") + text("assistant\n"))
    assert None not in want
    assert PromptBuilder(tok).ids(7.26, 4).tolist() == want
    assert release[3].eos_token_id == sp("<|im_end|>")[0]


def test_simlingo_frames_go_through_jpeg_as_its_agent_sends_them(release):
    """SimLingo's agent JPEG-encodes every camera frame (quality 95) before preprocessing; a converted backbone
    does the same for arrays and PNGs, and leaves frames that arrive as JPEG alone."""
    import io

    from PIL import Image

    from bluevla.models.preprocess import jpeg_round_trip, preprocess

    cfg = release[3].cfg
    assert cfg.jpeg_quality == 95
    rgb = np.random.default_rng(0).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    plain = preprocess(rgb, tile=IMG, max_tiles=2).pixels
    converted = preprocess(rgb, tile=IMG, max_tiles=2, jpeg_quality=cfg.jpeg_quality).pixels
    np.testing.assert_array_equal(converted, preprocess(jpeg_round_trip(rgb, 95), tile=IMG, max_tiles=2).pixels)
    assert np.abs(converted - plain).max() > 0.1  # the artifacts are really there
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", quality=80)
    jpeg = buffer.getvalue()  # already a JPEG: decoded once, not compressed again
    np.testing.assert_array_equal(preprocess(jpeg, tile=IMG, max_tiles=2, jpeg_quality=95).pixels,
                                  preprocess(jpeg, tile=IMG, max_tiles=2).pixels)
