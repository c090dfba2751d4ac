"""The shared prefill, the two decoders and the policy's branch, on the real tiny backbone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bluevla.clients.synthetic import synthetic_frames
from bluevla.models.decoders import generate_cached, generate_reference
from bluevla.models.prefill import forward, fused_prefill, queries_after, reference_prefill
from bluevla.models.prompt import prompt_embeddings, prompt_text
from bluevla.models.types import Cancelled, Frame


@pytest.fixture(scope="module")
def frame():
    return synthetic_frames(1, seed=3)[0]


def as_frame(f, mode: str = "gate") -> Frame:
    return Frame(f.image, f.speed, f.target_points, mode=mode)


@pytest.fixture(scope="module")
def embeds(tiny_policy, frame):
    """Prompt embeddings (T, d) of one synthetic frame."""
    from bluevla.models.preprocess import preprocess

    model = tiny_policy.model
    tiles = preprocess(frame.image)
    with torch.inference_mode():
        image_tokens = model.image_features(torch.from_numpy(tiles.pixels))
        ids = tiny_policy.prompts.ids(frame.speed, image_tokens.shape[0])
        return prompt_embeddings(model, ids, image_tokens, torch.from_numpy(frame.target_points))


def test_prompt_ids_equal_whole_string_encoding(tiny_policy):
    tok = tiny_policy.model.tokenizer
    for speed in (0.0, 7.25, 13.96):
        whole = tok.encode(prompt_text(speed, 512), add_special_tokens=False).ids
        assert tiny_policy.prompts.ids(speed, 512).tolist() == whole
    assert prompt_text(13.96, 0).count("Current speed: 14.0 m/s.") == 1


def test_one_pass_gives_gate_input_and_direct_action(tiny_policy, embeds):
    model = tiny_policy.model
    with torch.inference_mode():
        fused = fused_prefill(model, embeds)
        prompt_only = reference_prefill(model, embeds)
        # prompt pass with a cache, then the queries through that cache: the two-pass way
        from transformers import DynamicCache

        cache = DynamicCache(config=model.language_model.config)
        forward(model, embeds, cache)
        two_pass_queries = queries_after(model, embeds[:0], cache)
    assert fused.hidden.shape == (896,)
    assert torch.allclose(fused.hidden, prompt_only.hidden, atol=1e-5), (fused.hidden - prompt_only.hidden).abs().max()
    assert torch.allclose(fused.query_hidden, two_pass_queries, atol=1e-5)
    # and the queries really change something: they are not the prompt's last state repeated
    assert not torch.allclose(fused.query_hidden[0], fused.hidden, atol=1e-3)


def test_cached_generation_matches_full_recompute(tiny_policy, embeds):
    model = tiny_policy.model
    with torch.inference_mode():
        cached = generate_cached(model, fused_prefill(model, embeds), max_new_tokens=24)
        reference = generate_reference(model, reference_prefill(model, embeds), max_new_tokens=24)
    assert len(cached.token_ids) == 24
    assert cached.token_ids == reference.token_ids
    assert cached.text == reference.text
    assert torch.allclose(cached.query_hidden, reference.query_hidden, atol=1e-4)


def test_a_language_frame_prefills_without_the_queries_and_decodes_the_same(tiny_policy, embeds):
    model = tiny_policy.model
    with torch.inference_mode():
        bare = fused_prefill(model, embeds, queries=False)
        fused = fused_prefill(model, embeds)
        assert bare.query_hidden is None and bare.cache.get_seq_length() == embeds.shape[0]
        assert torch.allclose(bare.hidden, fused.hidden, atol=1e-5)  # the gate sees the same state
        a = generate_cached(model, bare, max_new_tokens=12)
        b = generate_cached(model, fused, max_new_tokens=12)
    assert a.token_ids == b.token_ids
    assert torch.allclose(a.query_hidden, b.query_hidden, atol=1e-5)


def test_generation_stops_at_eos(tiny_policy, embeds):
    model = tiny_policy.model
    with torch.inference_mode():
        first = int(torch.argmax(model.logits(reference_prefill(model, embeds).hidden)))
    saved = model.eos_token_id
    model.eos_token_id = first  # make the model's first choice the end of its turn
    try:
        with torch.inference_mode():
            cached = generate_cached(model, fused_prefill(model, embeds), max_new_tokens=50)
            reference = generate_reference(model, reference_prefill(model, embeds), max_new_tokens=50)
    finally:
        model.eos_token_id = saved
    assert cached.token_ids == reference.token_ids == [first]


def test_modes_and_threshold(tiny_policy, frame):
    direct = tiny_policy.infer(as_frame(frame, "direct"))
    language = tiny_policy.infer(as_frame(frame, "language"))
    assert direct.text is None and not direct.language and direct.generated_tokens == 0
    assert language.language and language.generated_tokens == tiny_policy.max_new_tokens and language.text
    assert direct.gate_prob == pytest.approx(language.gate_prob, abs=1e-6)  # the gate runs in every mode
    assert direct.route.shape == (20, 2) and direct.speed_wps.shape == (10, 2)
    assert not np.allclose(direct.route, language.route)  # the text changes the action's context
    gate = tiny_policy.gate
    saved = gate.threshold
    try:
        gate.threshold = 0.0
        assert tiny_policy.infer(as_frame(frame)).language
        gate.threshold = 1.0 + 1e-6
        assert not tiny_policy.infer(as_frame(frame)).language
    finally:
        gate.threshold = saved
    timings = language.timings.as_dict()
    assert set(timings) == {"preprocess", "vision", "prefill", "gate", "decode_language", "decode_action", "total"}
    assert all(ms >= 0.0 for ms in timings.values())
    assert language.timings.decode_language > direct.timings.decode_language == 0.0
    assert direct.timings.total >= direct.timings.prefill > 0.0


def test_reference_strategy_decides_the_same(tiny_policy, frame):
    from bluevla.models.policy import Policy
    from bluevla.models.reference import ReferencePolicy

    # 12 tokens: the reference recomputes the whole sequence per token, so a full 100-token text costs ~20 s here
    reference = ReferencePolicy(tiny_policy.model, tiny_policy.gate, max_new_tokens=12)
    fused_policy = Policy(tiny_policy.model, tiny_policy.gate, max_new_tokens=12)
    assert reference.info().strategy == "reference" and fused_policy.info().strategy == "fused"
    for mode in ("direct", "gate"):
        fused = fused_policy.infer(as_frame(frame, mode))
        ref = reference.infer(as_frame(frame, mode))
        assert fused.language == ref.language
        np.testing.assert_allclose(ref.hidden, fused.hidden, atol=1e-5)
        np.testing.assert_allclose(fused.route, ref.route, atol=1e-4)
        np.testing.assert_allclose(fused.speed_wps, ref.speed_wps, atol=1e-4)


def test_streaming_pieces_and_cancellation(tiny_policy, frame):
    pieces, gates = [], []
    d = tiny_policy.infer(as_frame(frame, "language"), on_token=pieces.append,
                          on_gate=lambda p, lang: gates.append((p, lang)))
    assert "".join(pieces) == d.text
    assert gates == [(d.gate_prob, True)]
    assert d.ttft_ms is not None and len(d.inter_token_ms) == d.generated_tokens - 1
    count = []
    with pytest.raises(Cancelled):
        tiny_policy.infer(as_frame(frame, "language"), on_token=count.append, cancelled=lambda: len(count) >= 5)
    assert 5 <= len(count) < tiny_policy.max_new_tokens


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"speed": float("nan")}, "speed"),
        ({"speed": "fast"}, "speed"),
        ({"target_points": np.zeros((3, 2))}, "target_points"),
        ({"target_points": np.array([[np.inf, 0], [1, 1]])}, "target_points"),
        ({"mode": "sometimes"}, "mode"),
        ({"image": np.zeros((10, 10), np.uint8)}, "image"),
        ({"image": np.zeros((10, 10, 3), np.float32)}, "image"),
        ({"image": b"not an image"}, "image"),
    ],
)
def test_bad_inputs_name_the_field(tiny_policy, frame, kwargs, field):
    """A Frame built by hand is guarded once (construction); encoded bytes fail where they are decoded."""
    args = {"image": frame.image, "speed": frame.speed, "target_points": frame.target_points, "mode": "direct"}
    args.update(kwargs)
    with pytest.raises(ValueError, match=f"^{field}:"):
        tiny_policy.infer(Frame(**args))


def test_device_is_reported_and_checked(tiny_policy):
    expected = "cuda" if torch.cuda.is_available() else "cpu"  # load_policy's device="auto"
    assert tiny_policy.info().device.startswith(expected)
    from bluevla.models import load_policy

    with pytest.raises(ValueError, match="^device:"):
        load_policy("tiny", gate_kind="never", device="warp-drive")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here: the GPU path is not tested")
def test_cuda_policy_decides_like_the_cpu_one(tiny_policy, frame):
    from bluevla.models import load_policy

    gpu = load_policy("tiny", gate_kind="never", device="cuda")
    assert gpu.info().device.startswith("cuda")
    cpu = load_policy("tiny", gate_kind="never", device="cpu")
    a = cpu.infer(as_frame(frame, "direct"))
    b = gpu.infer(as_frame(frame, "direct"))
    np.testing.assert_allclose(a.route, b.route, atol=1e-3)
    np.testing.assert_allclose(a.hidden, b.hidden, atol=1e-3)
    # greedy text may part ways where two logits tie within GPU rounding; the branch itself must run
    spoken = gpu.infer(as_frame(frame, "language"))
    assert spoken.language and spoken.generated_tokens == gpu.max_new_tokens and spoken.route.shape == (20, 2)


def test_a_backbone_with_the_speed_in_its_queries_decides_alike_in_every_path(tiny_policy, frame):
    """`query_speed`: the frame's queries carry its speed through the fused prefill, the reference's passes, the
    language action after the text and the batched decode alike."""
    from bluevla.models.backbone import with_query_speed
    from bluevla.models.policy import Policy
    from bluevla.models.reference import ReferencePolicy

    model = with_query_speed(tiny_policy.model)
    torch.manual_seed(0)
    torch.nn.init.normal_(model.speed_mlp[2].weight, std=0.5)  # as if trained: the speed now moves the action
    fused, reference = (cls(model, tiny_policy.gate, max_new_tokens=6) for cls in (Policy, ReferencePolicy))
    slow, fast = (Frame(frame.image, v, frame.target_points, mode="direct") for v in (3.0, 25.0))
    assert np.abs(fused.infer(slow).speed_wps - fused.infer(fast).speed_wps).max() > 1e-3
    for f in (slow, Frame(fast.image, fast.speed, fast.target_points, mode="language")):
        a, b = fused.infer(f), reference.infer(f)
        np.testing.assert_allclose(a.route, b.route, atol=1e-4)
        np.testing.assert_allclose(a.speed_wps, b.speed_wps, atol=1e-4)
    frames = [Frame(frame.image, v, frame.target_points, mode="language") for v in (3.0, 25.0)]
    alone = [fused.infer(f) for f in frames]
    runs = fused.begin(frames)
    batch = fused.decode_batch()
    for run in runs:
        batch.add(run)
    while batch.rows:
        batch.step()
    for run, ref in zip(runs, alone):
        np.testing.assert_allclose(fused.finish(run).speed_wps, ref.speed_wps, atol=1e-5)
