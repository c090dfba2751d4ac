"""The batched decode (bluevla.models.batching) against the one-frame path, on the real tiny backbone: frames
join the batch at different steps with prompts of different lengths, leave at different steps, and each one's
tokens, action and hidden state come out as if it had been decoded alone."""

from __future__ import annotations

import numpy as np
import pytest

from bluevla.clients.synthetic import synthetic_frames
from bluevla.models.policy import Policy
from bluevla.models.types import Frame

SPEEDS = (0.0, 12.25, 100.0, 3.5, 27.75)  # prompts of 572, 573 and 574 tokens: the rows need padding


@pytest.fixture(scope="module")
def policy(tiny_policy):
    return Policy(tiny_policy.model, tiny_policy.gate, max_new_tokens=12)  # 12 tokens keep the test short


@pytest.fixture(scope="module")
def frames():
    return [Frame(f.image, s, f.target_points, mode="language") for f, s in zip(synthetic_frames(5, seed=7), SPEEDS)]


def alone(policy, frame):
    """The one-frame path, as `Policy.infer` runs it, keeping the token ids."""
    run = policy.begin([frame])[0]
    run.generation = policy._generate(run.prefill, on_token=None, cancelled=None)
    return run.generation.token_ids, policy.finish(run)


@pytest.fixture(scope="module")
def references(policy, frames):
    return [alone(policy, f) for f in frames]


def assert_same(decision, ids, ref_ids, ref):
    assert ids == ref_ids and decision.text == ref.text
    np.testing.assert_allclose(decision.route, ref.route, atol=1e-5)
    np.testing.assert_allclose(decision.speed_wps, ref.speed_wps, atol=1e-5)
    np.testing.assert_allclose(decision.hidden, ref.hidden, atol=1e-5)
    assert decision.generated_tokens == ref.generated_tokens


def test_prompt_lengths_differ(policy, frames):
    runs = policy.begin(frames)
    assert len({r.prefill.cache.get_seq_length() for r in runs}) == 3


def test_rows_joining_and_leaving_at_different_steps_equal_the_one_frame_path(policy, frames, references):
    runs = policy.begin(frames)  # vision batched over all five frames
    batch = policy.decode_batch()
    pieces = [[] for _ in runs]
    rows = [batch.add(runs[0], on_token=pieces[0].append)]
    widths = []
    for step in range(30):
        if step == 3:  # two longer prompts join a batch already 3 tokens in
            rows += [batch.add(runs[i], on_token=pieces[i].append) for i in (1, 2)]
        if step == 7:
            rows += [batch.add(runs[i], on_token=pieces[i].append) for i in (3, 4)]
        if not len(batch):
            break
        widths.append(len(batch))
        batch.step()
    assert not len(batch) and max(widths) >= 4  # up to 4 rows decoded in one forward
    for i, run in enumerate(runs):
        assert "".join(pieces[i]) == run.generation.text  # the streamed pieces are the text
        ref_ids, ref = references[i]
        assert_same(policy.finish(run), run.generation.token_ids, ref_ids, ref)


def test_a_removed_row_leaves_the_others_untouched(policy, frames, references):
    runs = policy.begin(frames[:3])
    batch = policy.decode_batch()
    rows = [batch.add(r) for r in runs]
    for _ in range(4):
        batch.step()
    batch.remove([rows[1]])  # its client left
    assert len(batch) == 2 and runs[1].generation is None
    while len(batch):
        batch.step()
    for i in (0, 2):
        ref_ids, ref = references[i]
        assert_same(policy.finish(runs[i]), runs[i].generation.token_ids, ref_ids, ref)


def test_a_frame_done_at_its_first_token_never_joins(tiny_policy, frames):
    policy = Policy(tiny_policy.model, tiny_policy.gate, max_new_tokens=1)
    run = policy.begin(frames[:1])[0]
    batch = policy.decode_batch()
    row = batch.add(run)
    assert row.done and not len(batch) and len(run.generation.token_ids) == 1
    ref = policy.infer(frames[0])
    np.testing.assert_allclose(policy.finish(run).route, ref.route, atol=1e-5)


def test_a_bfloat16_backbone_serves_both_branches_close_to_float32(tiny_policy, frames):
    """`--dtype bfloat16` (the GPU default): weights and activations in bf16, the gate and outputs float32."""
    from bluevla.models import load_policy

    bf16 = load_policy("tiny", dtype="bfloat16", max_new_tokens=4)
    fp32 = Policy(tiny_policy.model, tiny_policy.gate, max_new_tokens=4)
    assert bf16.info().dtype == "bfloat16" and fp32.info().dtype == "float32"
    for mode in ("direct", "language"):
        frame = Frame(frames[0].image, frames[0].speed, frames[0].target_points, mode=mode)
        a, b = fp32.infer(frame), bf16.infer(frame)
        assert b.route.dtype == np.float32 and b.hidden.dtype == np.float32
        np.testing.assert_allclose(b.route, a.route, atol=0.05)  # bf16 keeps ~3 significant digits
        np.testing.assert_allclose(b.hidden, a.hidden, atol=0.1)
    with pytest.raises(ValueError, match="dtype"):
        load_policy("tiny", dtype="int8")


def test_a_step_writes_into_the_cache_in_place_and_it_grows_when_out_of_room():
    import torch

    from bluevla.models.batching import RoomyLayer

    keys, values = torch.randn(2, 1, 5, 4), torch.randn(2, 1, 5, 4)
    layer = RoomyLayer(keys, values, room=2)
    buffer = layer._k.data_ptr()
    for step in range(3):
        k, v = torch.full((2, 1, 1, 4), float(step)), torch.full((2, 1, 1, 4), -float(step))
        out_k, out_v = layer.update(k, v)
        assert out_k.shape[2] == 6 + step and layer.get_seq_length() == 6 + step
        assert torch.equal(out_k[:, :, :5], keys) and torch.equal(out_v[:, :, -1:], v)
        assert (layer._k.data_ptr() == buffer) == (step < 2)  # two steps in the room, the third copies once
    layer.crop(-3)
    assert torch.equal(layer.keys, keys) and layer.get_seq_length() == 5


def test_the_batch_cache_keeps_room_for_the_whole_text(policy, frames):
    runs = policy.begin(frames[:2])
    batch = policy.decode_batch()
    for run in runs:
        batch.add(run)
    layer = batch._cache.layers[0]
    buffer = layer._k.data_ptr()
    for _ in range(5):
        batch.step()
    assert batch._cache.layers[0]._k.data_ptr() == buffer  # no step reallocated the cache
