"""Presets, determinism, save/load, the tokenizer, the gate's fit to the backbone, preprocessing."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from PIL import Image

from bluevla.clients.synthetic import synthetic_frames
from bluevla.models.backbone import build_backbone, load_backbone, load_backbone_dir, save_backbone
from bluevla.models.config import BackboneConfig, preset
from bluevla.models.gate import check_gate_fits, load_onnx_gate
from bluevla.models.policy import Policy
from bluevla.models.preprocess import choose_grid, preprocess
from bluevla.models.tokenizer import SPECIAL_TOKENS, build_tokenizer
from bluevla.models.toolkit.gate_export import GateMLP, export_gate
from bluevla.models.types import Frame


def test_tokenizer_is_deterministic_and_has_the_prompt_tokens():
    a, b = build_tokenizer(), build_tokenizer()
    assert a.to_str() == b.to_str()
    for token in SPECIAL_TOKENS:
        assert a.token_to_id(token) is not None
    text = "The ego brakes for the pedestrian."
    assert a.decode(a.encode(text).ids) == text
    assert len(a.encode(text).ids) < len(text)  # merges were learnt: fewer tokens than bytes


def test_tiny_shapes_follow_simlingo(tiny_policy):
    cfg = tiny_policy.cfg
    assert cfg.language.hidden_size == 896 and cfg.tokens_per_tile == 256
    assert tiny_policy.num_image_tokens == 512
    projector = tiny_policy.model.vlm.model.multi_modal_projector
    assert projector.linear_1.in_features == 4 * cfg.vision.hidden_size  # pixel shuffle 0.5: 4× channels
    assert projector.linear_2.out_features == 896


def test_same_preset_and_seed_give_identical_weights_and_decisions(tiny_policy):
    again = build_backbone(preset("tiny"))
    a, b = tiny_policy.model.state_dict(), again.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    other_seed = build_backbone(preset("tiny", seed=1))
    assert not torch.equal(other_seed.action_queries, again.action_queries)
    frame = synthetic_frames(1, seed=5)[0]
    policy2 = Policy(again, tiny_policy.gate)
    d1 = tiny_policy.infer(Frame(frame.image, frame.speed, frame.target_points, mode="language"))
    d2 = policy2.infer(Frame(frame.image, frame.speed, frame.target_points, mode="language"))
    assert d1.text == d2.text and np.array_equal(d1.route, d2.route) and np.array_equal(d1.hidden, d2.hidden)


def test_save_and_load_directory_round_trip(tiny_policy, tmp_path):
    save_backbone(tiny_policy.model, tmp_path / "bb")
    loaded = load_backbone(tmp_path / "bb")
    assert loaded.cfg == tiny_policy.cfg
    frame = synthetic_frames(1, seed=6)[0]
    d1 = tiny_policy.infer(Frame(frame.image, frame.speed, frame.target_points, mode="direct"))
    d2 = Policy(loaded, tiny_policy.gate).infer(Frame(frame.image, frame.speed, frame.target_points, mode="direct"))
    assert np.array_equal(d1.route, d2.route) and np.array_equal(d1.hidden, d2.hidden)


def test_bad_backbone_directory_names_the_file(tmp_path, tiny_policy):
    with pytest.raises(FileNotFoundError, match="bluevla_backbone.json"):
        load_backbone_dir(tmp_path)
    save_backbone(tiny_policy.model, tmp_path / "bb")
    (tmp_path / "bb" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="model.safetensors"):
        load_backbone_dir(tmp_path / "bb")
    with pytest.raises(ValueError, match="neither a preset"):
        load_backbone("no-such-preset")
    with pytest.raises(ValueError, match="unknown fields"):
        BackboneConfig.from_dict({**preset("tiny").to_dict(), "colour": "blue"})


def test_gate_of_another_size_fails_at_load_naming_both(tmp_path, tiny_policy):
    torch.manual_seed(0)
    export_gate(GateMLP(input_dim=512), tmp_path / "g512.onnx", threshold=0.5, source={"kind": "test"})
    gate = load_onnx_gate(tmp_path / "g512.onnx")
    assert gate.hidden_size == 512
    with pytest.raises(ValueError, match="512.*896"):
        check_gate_fits(gate, 896)
    with pytest.raises(ValueError, match="512.*896"):
        Policy(tiny_policy.model, gate)


def test_tampered_gate_file_is_refused(tmp_path):
    torch.manual_seed(0)
    export_gate(GateMLP(), tmp_path / "g.onnx", threshold=0.66, source={"kind": "test"})
    data = bytearray((tmp_path / "g.onnx").read_bytes())
    data[-1] ^= 1
    (tmp_path / "g.onnx").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        load_onnx_gate(tmp_path / "g.onnx")


def test_preprocess_crops_tiles_and_normalises_like_simlingo():
    image = np.zeros((512, 1024, 3), dtype=np.uint8)
    image[:359] = 255  # everything kept is white, the cropped bottom is black
    tiles = preprocess(image)
    assert tiles.cropped_size == (359, 1024) and tiles.grid == (2, 1)
    assert tiles.pixels.shape == (2, 3, 448, 448) and tiles.pixels.dtype == np.float32
    white = (1.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    np.testing.assert_allclose(tiles.pixels[0, :, 224, 224], white, rtol=1e-5)  # no black row survived
    # left half in tile 0, right half in tile 1
    image = np.zeros((512, 1024, 3), dtype=np.uint8)
    image[:, 512:] = 255
    tiles = preprocess(image)
    assert tiles.pixels[0].mean() < 0 < tiles.pixels[1].mean()


def test_encoded_images_match_arrays():
    image = synthetic_frames(1, seed=2)[0].image
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    np.testing.assert_array_equal(preprocess(buf.getvalue()).pixels, preprocess(image).pixels)


def test_tiling_rule_for_other_aspect_ratios():
    assert choose_grid(1024, 359, 2, 448) == (2, 1)
    assert choose_grid(448, 448, 2, 448) == (1, 1)
    assert choose_grid(400, 900, 2, 448) == (1, 2)
    assert choose_grid(1600, 400, 6, 448) == (4, 1)


def test_other_aspect_ratio_runs_end_to_end(tiny_policy):
    d = tiny_policy.infer(Frame(np.full((448, 448, 3), 80, np.uint8), 3.0, np.ones((2, 2)), mode="direct"))
    assert d.route.shape == (20, 2) and np.all(np.isfinite(d.route))


def test_simlingo_1b_preset_has_internvl2_1b_dimensions():
    """Built on the meta device (no memory, no init): the shapes and parameter count of InternVL2-1B."""
    from bluevla.models.backbone import SimLingoBackbone
    from bluevla.models.tokenizer import build_tokenizer

    with torch.device("meta"):
        model = SimLingoBackbone(preset("simlingo-1b"), build_tokenizer())
    vision = sum(p.numel() for p in model.vlm.model.vision_tower.parameters())
    language = sum(p.numel() for p in model.vlm.model.language_model.parameters())
    assert 300e6 < vision < 310e6  # InternViT-300M
    assert 490e6 < language < 500e6  # Qwen2-0.5B (tied LM head)
    assert model.vlm.model.multi_modal_projector.linear_1.in_features == 4096
    assert model.vlm.lm_head.out_features == 151_655
    assert len(model.vlm.model.language_model.layers) == 24
