"""Backbone training on a tiny generated dataset: the packed pass matches inference, the loss falls, shards load;
and `train-backbone reproduce` end to end on one short highway route."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from bluevla.clients.sim.expert import TERMS, ExpertConfig
from bluevla.models.backbone import build_backbone, load_backbone_dir, save_backbone, with_query_speed
from bluevla.models.config import DRIVE, LanguageConfig, VisionConfig
from bluevla.models.default_gate import _NoGate
from bluevla.models.policy import Policy
from bluevla.models.prefill import forward, fused_prefill, queries_after
from bluevla.models.prompt import PromptBuilder
from bluevla.models.tokenizer import EOS
from bluevla.models.toolkit.drive_batch import aux_loss, layout, losses, overspeed_l1, packed_forward
from bluevla.models.toolkit.drive_data import EVAL_SEED_FLOOR, ModelDriven, load_shards, token_kind, weights_sha256
from bluevla.models.toolkit.drive_eval import _by_scenario, teacher_forced_by_kind, template, token_accuracy
from bluevla.models.toolkit.drive_ship import SHIPPED_RECIPE, DaggerRound, Finetune, Recipe, _collected, reproduce
from bluevla.models.toolkit.drive_train import (
    MAX_BUCKET_BOOST,
    Dataset,
    SampleMaker,
    TrainConfig,
    action_buckets,
    aux_head,
    aux_targets,
    aux_weight_at,
    batch_order,
    cpu_has_native_bf16,
    end_speed,
    make_dataset,
    sampling_weights,
    slow_rows,
    train,
)
from bluevla.models.types import Frame

# The drive preset's layout (2×1 tiles, top-down camera, drive tokenizer), shrunk to train in seconds; in the
# ego_forward view, so that reproduce's end-to-end test drives the turned crop too.
SMALL = dataclasses.replace(
    DRIVE, name="drive-test", camera_size=(32, 64), camera_view="ego_forward",
    vision=VisionConfig(hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64, image_size=32, patch_size=8),
    language=LanguageConfig(hidden_size=64, num_layers=1, num_heads=2, num_kv_heads=1, intermediate_size=128,
                            vocab_size=512, head_dim=32, max_position_embeddings=512))
TEXTS = ("Keeping the lane at 20 m/s.", "Slowing down for the car ahead, 12 m away.")


def toy_dataset(n: int = 48, seed: int = 0) -> Dataset:
    """Frames whose targets follow from what is drawn: a bright block ahead means slow down (and say so)."""
    rng = np.random.default_rng(seed)
    images = np.zeros((n, 32, 64, 3), np.uint8)
    blocked = rng.random(n) < 0.5
    images[blocked, 12:20, 40:48] = 255
    speed = rng.uniform(5, 25, n).astype(np.float32)
    steps = np.where(blocked, 0.5, 1.5)[:, None, None] * np.ones((n, 10, 2)) * [1.0, 0.0]
    route = np.cumsum(np.ones((n, 20, 2)) * [1.0, 0.0], axis=1)
    tp = np.tile(np.array([[10.0, 0.0], [30.0, 0.0]], np.float32), (n, 1, 1))
    text = np.array([TEXTS[int(b)] for b in blocked])
    return Dataset(images, speed, tp, route.astype(np.float32), np.cumsum(steps, 1).astype(np.float32), text,
                   np.full(n, "toy"), np.zeros(n, np.int32))


def test_layout_lets_the_commentary_see_the_prompt_but_not_the_direct_queries():
    positions, allowed = layout(t=3, n_q=2, n_text=2)
    assert positions.tolist() == [0, 1, 2, 3, 4, 3, 4, 5, 6]  # the commentary starts where the queries did
    text_row, lang_query = 5, 7
    assert allowed[text_row, :3].all() and not allowed[text_row, 3:5].any()
    assert allowed[lang_query, :3].all() and allowed[lang_query, 5:7].all() and not allowed[lang_query, 3:5].any()
    assert not allowed[0, 1]  # the prompt stays causal


def test_packed_pass_equals_the_inference_path():
    torch.manual_seed(0)
    model = build_backbone(SMALL)
    data = toy_dataset(2)
    sample = SampleMaker(model)(data, 1)
    policy = Policy(model, _NoGate())
    inputs = policy._inputs(Frame(data.images[1], float(data.speed[1]), data.target_points[1], mode="direct"))
    with torch.no_grad():
        pre = fused_prefill(model, policy._embed(inputs))
        _, hidden, [(t, n_text)] = packed_forward(model, [sample])
        pre.cache.crop(-model.cfg.num_queries)
        text_hidden = forward(model, model.embed_tokens(sample.text_ids[:-1]), pre.cache)
        lang_queries = queries_after(model, model.embed_tokens(sample.text_ids[-1:]), pre.cache)
    q = model.cfg.num_queries
    assert torch.allclose(hidden[0, t:t + q], pre.query_hidden, atol=1e-5)
    assert torch.allclose(hidden[0, t + q:t + q + n_text - 1], text_hidden, atol=1e-5)
    assert torch.allclose(hidden[0, t + q + n_text:t + 2 * q + n_text], lang_queries, atol=1e-5)


def test_prompt_speed_noise_blurs_only_the_training_prompts_reproducibly():
    torch.manual_seed(0)
    model = build_backbone(SMALL)
    data = toy_dataset(4)
    exact = SampleMaker(model)
    sample = exact(data, 0)
    n_image = len(sample.pixels) * model.cfg.tokens_per_tile
    assert torch.equal(sample.prompt_ids, PromptBuilder(model.tokenizer).ids(float(data.speed[0]), n_image))
    noisy, again = (SampleMaker(model, speed_noise=3.0, seed=7) for _ in range(2))
    speeds = [noisy.prompt_speed(10.0) for _ in range(200)]
    assert speeds == [again.prompt_speed(10.0) for _ in range(200)]  # seeded: reproduce rebuilds the same weights
    assert 2.5 < np.std(speeds) < 3.5 and abs(np.mean(speeds) - 10.0) < 0.6
    assert min(noisy.prompt_speed(0.5) for _ in range(200)) == 0.0  # clipped: no negative speed is ever written
    assert any(not torch.equal(noisy(data, i).prompt_ids, exact(data, i).prompt_ids) for i in range(4))
    assert all(torch.equal(exact(data, i).prompt_ids, SampleMaker(model)(data, i).prompt_ids) for i in range(4))
    relative = SampleMaker(model, speed_noise_rel=0.2, seed=7)  # std 0.2 x speed: fast speeds blurred more
    slow, fast = ([relative.prompt_speed(v) - v for _ in range(400)] for v in (5.0, 25.0))
    assert 0.7 < np.std(slow) < 1.3 and 4.0 < np.std(fast) < 6.0


def test_the_commentary_can_state_the_speed_the_noisy_prompt_states():
    torch.manual_seed(0)
    model = build_backbone(SMALL)
    data = toy_dataset(8)
    builder = PromptBuilder(model.tokenizer)
    n_image = len(SampleMaker(model)(data, 0).pixels) * model.cfg.tokens_per_tile
    spoken = SampleMaker(model, speed_noise=3.0, seed=7, text_speed_from_prompt=True)
    twin = SampleMaker(model, speed_noise=3.0, seed=7)  # the same noise draws, the expert's own text
    for i in range(len(data)):
        sample, plain = spoken(data, i), twin(data, i)
        assert torch.equal(sample.prompt_ids, plain.prompt_ids)
        text = model.tokenizer.decode(sample.text_ids.tolist())
        if str(data.text[i]).startswith("Keeping"):  # "at N m/s.": N is the prompt's speed, rounded
            prompted = next(v / 10 for v in range(400) if torch.equal(builder.ids(v / 10, n_image), sample.prompt_ids))
            assert f"at {prompted:.0f} m/s." in text
        else:  # no speed in the sentence: the expert's text unchanged
            assert torch.equal(sample.text_ids, plain.text_ids)
    assert any(not torch.equal(spoken(data, i).text_ids, twin(data, i).text_ids) for i in range(len(data)))
    exact = SampleMaker(model, text_speed_from_prompt=True)  # exact prompts: the expert's text, whatever it says
    assert all(torch.equal(exact(data, i).text_ids, SampleMaker(model)(data, i).text_ids) for i in range(len(data)))


def test_reason_weight_weighs_the_first_word_and_the_reason_in_the_text_loss_only():
    torch.manual_seed(0)
    model = build_backbone(SMALL)
    data = toy_dataset(4)
    plain = [SampleMaker(model)(data, i) for i in range(4)]
    heavy = [SampleMaker(model, reason_weight=4.0)(data, i) for i in range(4)]
    tok = model.tokenizer
    for s in heavy:
        pieces = [tok.decode([i]) for i in s.text_ids.tolist()]
        kinds = [token_kind(pieces, j) for j in range(len(pieces))]
        assert s.text_weights.tolist() == [4.0 if k in ("first", "reason") else 1.0 for k in kinds]
    assert any(k == "reason" for s in heavy for k in
               [token_kind([tok.decode([i]) for i in s.text_ids.tolist()], j) for j in range(len(s.text_ids))])
    with torch.no_grad():
        a, b = losses(model, plain), losses(model, heavy)
        _, hidden, sizes = packed_forward(model, heavy)
    assert (a.direct_l1, a.language_l1, a.text_ce) == (b.direct_l1, b.language_l1, b.text_ce)  # reported unweighted
    ce, w = [], []
    for h, s, (t, n_text) in zip(hidden, heavy, sizes):  # the weighted mean, recomputed per token
        from bluevla.models.toolkit.drive_batch import commentary_logits
        ce += torch.nn.functional.cross_entropy(commentary_logits(model, h, t, n_text), s.text_ids,
                                                reduction="none").tolist()
        w += s.text_weights.tolist()
    weighted = float(np.mean(np.multiply(ce, w)))
    assert float(b.total) == pytest.approx(b.direct_l1 + b.language_l1 + weighted, rel=1e-5)
    assert weighted > a.text_ce


def test_slow_rows_are_the_experts_braking_with_a_car_close():
    wps = lambda v: np.cumsum(np.full((10, 2), [v * 0.25, 0.0]), axis=0)  # noqa: E731 - speed waypoints at v m/s
    terms = lambda gap: np.array([gap if k == "gap_m" else np.nan for k in TERMS])  # noqa: E731
    rows = [(12.0, 9.0, 15.0), (12.0, 9.0, -4.0), (12.0, 11.0, 15.0), (12.0, 9.0, 25.0), (12.0, 9.0, np.nan)]
    got = slow_rows(np.array([r[0] for r in rows]), np.stack([wps(r[1]) for r in rows]),
                    np.stack([terms(r[2]) for r in rows]))
    # brakes by 3 m/s with a car 15 m ahead or alongside: slow; by 1 m/s, a car 25 m away or none: not
    assert got.tolist() == [True, True, False, False, False]


def test_slow_weight_weighs_the_speed_l1_of_the_slow_rows_only():
    torch.manual_seed(0)
    model = build_backbone(SMALL)
    data = toy_dataset(6)
    speed = data.speed.copy()
    speed[:3] = np.linalg.norm(data.speed_wps[:3, -1] - data.speed_wps[:3, -2], axis=-1) / 0.25 + 5.0
    gaps = np.array([10.0, 30.0, np.nan, 10.0, 10.0, 10.0])  # row 0 slow; 1 car too far; 2 no car; 3-5 not braking
    speed[3:] = np.linalg.norm(data.speed_wps[3:, -1] - data.speed_wps[3:, -2], axis=-1) / 0.25
    data = dataclasses.replace(data, speed=speed,
                               terms=np.stack([[g if k == "gap_m" else np.nan for k in TERMS] for g in gaps]))
    assert slow_rows(data.speed, data.speed_wps, data.terms).tolist() == [True] + [False] * 5
    heavy = [SampleMaker(model, slow_weight=5.0)(data, i) for i in range(6)]
    assert [s.speed_weight for s in heavy] == [5.0] + [1.0] * 5
    assert all(SampleMaker(model)(data, i).speed_weight == 1.0 for i in range(6))
    with torch.no_grad():
        a, b = losses(model, [SampleMaker(model)(data, i) for i in range(6)]), losses(model, heavy)
        _, hidden, sizes = packed_forward(model, heavy[:1])
    assert (a.direct_l1, a.language_l1, a.text_ce) == (b.direct_l1, b.language_l1, b.text_ce)  # reported unweighted
    t, n_text = sizes[0]
    n_q = model.cfg.num_queries
    extra = 0.0
    for queries in (hidden[0, t:t + n_q], hidden[0, t + n_q + n_text:t + 2 * n_q + n_text]):  # both modes
        extra += 4.0 * float(torch.nn.functional.l1_loss(model.action_from_queries(queries)[1], heavy[0].speed_wps))
    assert float(b.total) - float(a.total) == pytest.approx(extra / 6, rel=1e-4)
    assert extra > 0



def test_overspeed_weight_counts_the_speed_waypoints_ahead_of_the_experts_only_and_can_keep_to_rows_near_a_car():
    target = torch.tensor(np.cumsum(np.full((10, 2), [2.0, 0.0]), axis=0), dtype=torch.float32)  # 8 m/s
    faster, slower = target * 1.5, target * 0.5
    assert float(overspeed_l1(slower, target)) == 0.0
    assert float(overspeed_l1(faster, target)) == pytest.approx(float(torch.nn.functional.l1_loss(faster, target)))
    mixed = torch.cat([faster[:5], slower[5:]])  # ahead over the first half only
    assert float(overspeed_l1(mixed, target)) == pytest.approx(float((faster - target)[:5].abs().mean(-1).sum()) / 10)
    torch.manual_seed(0)
    model = build_backbone(SMALL)
    data = toy_dataset(4)
    gaps = (8.0, -3.0, 40.0, np.nan)  # a car ahead, one alongside, one far, none
    data = dataclasses.replace(data, terms=np.stack([[g if k == "gap_m" else np.nan for k in TERMS] for g in gaps]))
    plain = [SampleMaker(model)(data, i) for i in range(4)]
    every = [SampleMaker(model, overspeed_weight=3.0)(data, i) for i in range(4)]
    near = [SampleMaker(model, overspeed_weight=3.0, overspeed_car_m=20.0)(data, i) for i in range(4)]
    assert [s.overspeed_weight for s in every] == [3.0] * 4 and [s.overspeed_weight for s in near] == [3, 3, 1, 1]
    with torch.no_grad():
        a, b = losses(model, plain), losses(model, every)
    assert (a.direct_l1, a.language_l1) == (b.direct_l1, b.language_l1)  # reported unweighted
    assert float(b.total) > float(a.total)  # the untrained model's plans run ahead somewhere: they weigh more

def test_aux_targets_read_what_the_experts_reason_rests_on():
    def terms(**kw):
        base = {"gap_m": np.nan, "obstacle_speed": np.nan, "curve_m": 5.0, "curve_limit": 9.0, "v0": 20.0,
                "cruise": 25.0, "interaction": 1.5, "free": 0.2}
        return np.array([{**base, **kw}[k] for k in TERMS], np.float32)

    car = aux_targets(terms(gap_m=15.0, obstacle_speed=8.0), speed=12.0)
    np.testing.assert_allclose(car.numpy(), [1.0, 0.75, -0.8, 1.0, 1.3], rtol=1e-6)
    for far in (terms(), terms(gap_m=75.0, obstacle_speed=8.0)):  # no car, or beyond the look-ahead
        none = aux_targets(far, speed=12.0).numpy()
        assert none[0] == 0.0 and np.isnan(none[1:3]).all() and np.isfinite(none[3:]).all()
    assert aux_targets(np.full(len(TERMS), np.nan, np.float32), speed=12.0) is None  # not recorded


def toy_terms(data: Dataset) -> np.ndarray:
    """Decision terms that match the toy frames: a car 10 m ahead at the ego's speed where the block is drawn, none
    elsewhere."""
    blocked = np.array([t.startswith("Slowing") for t in data.text])
    out = np.full((len(data), len(TERMS)), np.nan, np.float32)
    col = {k: i for i, k in enumerate(TERMS)}
    out[blocked, col["gap_m"]], out[blocked, col["obstacle_speed"]] = 10.0, data.speed[blocked]
    out[:, col["v0"]], out[:, col["cruise"]], out[:, col["free"]] = 20.0, 20.0, 0.0
    out[:, col["interaction"]] = blocked.astype(np.float32)
    return out


def test_the_aux_loss_joins_the_total_only_when_asked_and_falls_in_training(tmp_path):
    torch.manual_seed(0)
    model = build_backbone(SMALL)
    data = toy_dataset(6)
    data.terms = toy_terms(data)
    samples = [SampleMaker(model)(data, i) for i in range(6)]
    head = aux_head(SMALL.language.hidden_size, seed=0)
    with torch.no_grad():
        plain, with_aux = losses(model, samples), losses(model, samples, aux_head=head, aux_weight=0.5)
        hidden, sizes = packed_forward(model, samples)[1:]
        last = torch.stack([h[t - 1] for h, (t, _) in zip(hidden, sizes)])
        expected = float(aux_loss(head, last, torch.stack([s.aux for s in samples])))
    assert plain.aux is None and with_aux.aux == pytest.approx(expected, rel=1e-5)
    assert float(with_aux.total - plain.total) == pytest.approx(0.5 * expected, rel=1e-4)
    data = toy_dataset()
    data.terms = toy_terms(data)
    config = TrainConfig(steps=25, batch_size=8, lr=3e-3, warmup_steps=3, seed=0, bf16_autocast=False,
                         balance_scenarios=False, aux_weight=1.0, log_every=1)
    train(SMALL, data, config, progress=False, log_path=tmp_path / "log.jsonl")
    aux = [json.loads(line)["aux"] for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert len(aux) == 25 and np.mean(aux[-5:]) < 0.85 * aux[0]


def test_the_aux_head_can_be_asked_for_the_car_only_and_fade_out():
    model = build_backbone(SMALL)
    data = toy_dataset(6)
    data.terms = toy_terms(data)
    blocked = next(i for i, t in enumerate(data.text) if t.startswith("Slowing"))
    every, car = SampleMaker(model)(data, blocked).aux, SampleMaker(model, aux_outputs="car")(data, blocked).aux
    assert torch.equal(car[:3], every[:3]) and torch.isfinite(every).all() and torch.isnan(car[3:]).all()
    bend = SampleMaker(model, aux_outputs="car+bend")(data, blocked).aux
    assert torch.equal(bend[:4], every[:4]) and torch.isnan(bend[4:]).all()
    with pytest.raises(ValueError, match="aux_outputs"):
        SampleMaker(model, aux_outputs="bend")
    from bluevla.models.toolkit.drive_train import AUX_OUTPUT_SETS
    from bluevla.service.cli import build_parser

    base = ["train-backbone", "train", "--data", str(Path(__file__).parent), "--out", "o", "--aux-outputs"]
    for name in AUX_OUTPUT_SETS:  # the CLI lists the sets itself (it does not import torch): the same names
        assert build_parser().parse_args([*base, name]).aux_outputs == name
    with pytest.raises(SystemExit):
        build_parser().parse_args([*base, "bend"])
    c = TrainConfig(aux_weight=1.0, aux_until=100)
    assert [aux_weight_at(s, c) for s in (0, 50, 100, 150)] == [1.0, 0.5, 0.0, 0.0]
    assert aux_weight_at(150, TrainConfig(aux_weight=0.3)) == 0.3  # 0: constant
    # the faded head's loss is still logged, and only what it is asked for moves the total
    samples = [SampleMaker(model, aux_outputs="car")(data, i) for i in range(6)]
    head = aux_head(SMALL.language.hidden_size, seed=0)
    with torch.no_grad():
        plain, faded = losses(model, samples), losses(model, samples, aux_head=head, aux_weight=0.0)
    assert faded.aux is not None and float(faded.total) == pytest.approx(float(plain.total), rel=1e-6)


def test_path_weight_scales_the_route_l1_in_the_total_only():
    torch.manual_seed(0)
    model = build_backbone(SMALL)
    data = toy_dataset(4)
    samples = [SampleMaker(model)(data, i) for i in range(4)]
    with torch.no_grad():
        plain, heavy = losses(model, samples), losses(model, samples, path_weight=3.0)
        hidden = packed_forward(model, samples)[1]
    assert (plain.direct_l1, plain.language_l1, plain.text_ce) == (heavy.direct_l1, heavy.language_l1, heavy.text_ce)
    assert float(plain.total) == pytest.approx(plain.direct_l1 + plain.language_l1 + plain.text_ce, rel=1e-6)
    n_q, routes = model.cfg.num_queries, []
    for h, s in zip(hidden, samples):  # both modes' route L1, recomputed from the packed rows
        t, n_text = len(s.prompt_ids), len(s.text_ids)
        for q in (h[t:t + n_q], h[t + n_q + n_text:t + 2 * n_q + n_text]):
            routes.append(float(torch.nn.functional.l1_loss(model.action_from_queries(q)[0], s.route)))
    assert float(heavy.total - plain.total) == pytest.approx(2.0 * 2 * np.mean(routes), rel=1e-4)


def test_a_few_steps_make_every_loss_fall():
    data = toy_dataset()
    config = TrainConfig(steps=25, batch_size=8, lr=3e-3, warmup_steps=3, seed=0, bf16_autocast=False,
                         balance_scenarios=False)  # epochs: every toy frame seen once per 6 steps
    _, summary = train(SMALL, data, config, progress=False, val=data)
    first, val = summary["first"], summary["validation"]
    assert val["direct_l1"] < 0.5 * first["direct_l1"]
    assert val["language_l1"] < 0.5 * first["language_l1"]
    assert val["text_ce"] < 0.7 * first["text_ce"]



def test_queries_with_the_speed_grow_weights_unchanged_and_learn_the_speed_the_noisy_prompt_hides(tmp_path):
    data = toy_dataset(32, seed=3)  # the speed targets follow the ego's speed, which no image shows
    data.speed_wps[:] = np.cumsum(np.ones((32, 10, 2)) * [1.0, 0.0] * (data.speed[:, None, None] / 10.0), 1)
    config = TrainConfig(steps=4, batch_size=8, lr=3e-3, warmup_steps=1, seed=0, bf16_autocast=False,
                         balance_scenarios=False, prompt_speed_noise=30.0)
    plain, _ = train(SMALL, data, config, progress=False)
    grown = with_query_speed(plain)
    assert grown.cfg.query_speed and not plain.cfg.query_speed
    frame = Frame(data.images[0], float(data.speed[0]), data.target_points[0], mode="direct")
    a, b = (Policy(m, _NoGate()).infer(frame) for m in (plain, grown))
    np.testing.assert_array_equal(a.speed_wps, b.speed_wps)  # the new MLP adds nothing until trained
    with pytest.raises(ValueError, match="speed"):
        grown.query_embeddings()

    def spread(model) -> float:  # how far apart the end speeds at 5 and 25 m/s land, same image
        policy = Policy(model, _NoGate())
        low, high = (end_speed(policy.infer(Frame(data.images[0], v, data.target_points[0], mode="direct")).speed_wps)
                     for v in (5.0, 25.0))
        return float(high - low)

    longer = dataclasses.replace(config, steps=40)
    without, _ = train(SMALL, data, longer, progress=False, init=plain)
    with_it, summary = train(dataclasses.replace(SMALL, query_speed=True), data, longer, progress=False,
                             init=with_query_speed(plain), val=data)
    assert spread(with_it) > 5.0 and spread(with_it) > 3 * abs(spread(without))  # the targets: 8 m/s apart
    save_backbone(with_it, tmp_path / "b")
    again = load_backbone_dir(tmp_path / "b")
    assert again.cfg.query_speed and spread(again) == pytest.approx(spread(with_it), abs=1e-4)
    noisy, twin = (SampleMaker(with_it, speed_input_noise=2.0, seed=5) for _ in range(2))
    draws = [noisy(data, i).speed for i in range(8)]
    assert draws == [twin(data, i).speed for i in range(8)] and draws != [float(v) for v in data.speed[:8]]
    assert [SampleMaker(with_it)(data, i).speed for i in range(8)] == [float(v) for v in data.speed[:8]]

def test_shards_load_back_without_pickle_and_stuck_frames_are_dropped(tmp_path):
    data = toy_dataset(6)
    text = data.text.copy()
    text[0] = "Slowing down for the bend at 0 m/s."
    speed = data.speed.copy()
    speed[0] = 0.0
    np.savez_compressed(tmp_path / "toy_s000.npz", images=data.images, speed=speed, target_points=data.target_points,
                        route=data.route, speed_wps=data.speed_wps, text=text, perturbed=np.zeros(6, bool),
                        frame=np.arange(6), scenario=np.array("highway"), seed=np.array(3))
    loaded = make_dataset(load_shards(tmp_path))
    assert len(loaded) == 5 and set(loaded.scenario) == {"highway"} and set(loaded.seed) == {3}
    assert loaded.terms.shape == (5, len(TERMS)) and np.isnan(loaded.terms).all()  # an older shard
    terms = np.arange(6 * len(TERMS), dtype=np.float32).reshape(6, len(TERMS))
    np.savez_compressed(tmp_path / "toy_s001.npz", images=data.images, speed=data.speed,
                        target_points=data.target_points, route=data.route, speed_wps=data.speed_wps,
                        text=data.text, perturbed=np.zeros(6, bool),
                        frame=np.arange(6), scenario=np.array("merge"), seed=np.array(4), terms=terms)
    both = make_dataset(load_shards(tmp_path))
    np.testing.assert_array_equal(both.terms[both.seed == 4], terms)


def test_balanced_batches_draw_each_scenario_equally_often():
    data = toy_dataset(40)
    data.scenario = np.array(["highway"] * 4 + ["racetrack"] * 36)  # highway: 10 % of the rows
    order = batch_order(data, TrainConfig(steps=500, batch_size=8, seed=1))
    share = float(np.mean(data.scenario[order] == "highway"))
    assert 0.45 < share < 0.55
    plain = batch_order(data, TrainConfig(steps=500, batch_size=8, seed=1, balance_scenarios=False))
    assert float(np.mean(data.scenario[plain] == "highway")) < 0.15


def test_buckets_read_the_reason_and_the_braking_from_the_labels():
    data = toy_dataset(4)
    data.text = np.array([TEXTS[0], TEXTS[1], TEXTS[1], TEXTS[0]])
    data.speed_wps = np.cumsum(np.full((4, 10, 2), [1.5, 0.0]), axis=1).astype(np.float32)  # ends at 6 m/s
    data.speed = np.array([6.0, 6.0, 14.0, 2.0], np.float32)  # 2.5 s to 6 m/s: 0, 0, -3.2, +1.6 m/s²
    assert list(action_buckets(data)) == ["Keeping the lane at # m/s.|steady", "Slowing down for the car ahead, # m "
                                          "away.|steady", "Slowing down for the car ahead, # m away.|hard_brake",
                                          "Keeping the lane at # m/s.|accel"]


def test_bucket_power_draws_a_rare_situation_more_often_within_its_scenario_and_caps_the_boost():
    data = toy_dataset(200)
    data.text = np.array([TEXTS[1]] * 10 + [TEXTS[0]] * 190)  # the car ahead: 5 % of the rows
    data.scenario = np.array(["merge"] * 100 + ["highway"] * 100)
    data.speed_wps = np.cumsum(np.full((200, 10, 2), [1.5, 0.0]), axis=1).astype(np.float32)
    data.speed = np.full(200, 6.0, np.float32)  # every row steady: the reason alone makes the buckets
    rare = np.arange(200) < 10
    uniform = sampling_weights(data, TrainConfig())
    assert np.isclose(uniform[rare].sum(), 0.5 * 10 / 100)  # scenarios equal, uniform within one
    sqrt = sampling_weights(data, TrainConfig(bucket_power=0.5))
    assert np.isclose(sqrt.sum(), 1.0) and np.isclose(sqrt[data.scenario == "merge"].sum(), 0.5)
    assert np.isclose(sqrt[rare].sum(), 0.5 * np.sqrt(10) / (np.sqrt(10) + np.sqrt(90)))  # 0.13 of merge's draws
    equal = sampling_weights(data, TrainConfig(bucket_power=1.0))  # an equal share would be 10x: capped at 5x
    assert np.isclose(equal[rare].max() / uniform[rare].max(), MAX_BUCKET_BOOST, rtol=0.05)
    order = batch_order(data, TrainConfig(steps=500, batch_size=8, seed=1, bucket_power=0.5))
    assert 0.10 < float(np.mean(rare[order])) < 0.16


def test_bf16_autocast_only_where_the_cpu_has_native_bf16():
    assert cpu_has_native_bf16("flags : fpu sse avx2 amx_bf16 amx_tile")
    assert cpu_has_native_bf16("flags : avx512f avx512_bf16")
    assert not cpu_has_native_bf16("flags : fpu sse avx2 fma")  # emulated bf16: ~15x slower, so off


def test_token_accuracy_counts_missing_tokens_as_wrong():
    assert token_accuracy([1, 2, 3], [1, 2, 3]) == 1.0
    assert token_accuracy([1, 9], [1, 2, 3, 4]) == 0.25


def test_commentary_accuracy_splits_by_scenario():
    split = _by_scenario(np.array(["exit", "merge", "exit"]), [1.0, 0.5, 0.0], [True, True, False])
    assert split == {"exit": {"frames": 2, "token_accuracy": 0.5, "template_match": 0.5},
                     "merge": {"frames": 1, "token_accuracy": 0.5, "template_match": 1.0}}


def test_teacher_forced_commentary_splits_into_the_kinds_of_token():
    torch.manual_seed(0)
    model = build_backbone(SMALL)
    tok = model.tokenizer
    for text, kinds in ((TEXTS[0], {"first", "speed", "other"}), (TEXTS[1], {"first", "reason", "distance", "other"})):
        pieces = [tok.decode([i]) for i in tok.encode(text + EOS, add_special_tokens=False).ids]
        found = [token_kind(pieces, j) for j in range(len(pieces))]
        assert set(found) == kinds and found.count("first") == 1
        assert "".join(p for p, k in zip(pieces, found) if k in ("speed", "distance")).strip() == \
            ("20" if "m/s" in text else "12")
    data = toy_dataset(6)
    split = teacher_forced_by_kind(model, data, np.arange(6), batch_size=4)
    expected = sum(len(tok.encode(str(t) + EOS, add_special_tokens=False).ids) for t in data.text)
    assert sum(v["tokens"] for v in split.values()) == expected
    assert abs(sum(v["share_of_ce"] for v in split.values()) - 1.0) < 1e-6
    assert all(0.0 <= v["accuracy"] <= 1.0 and v["ce"] > 0.0 for v in split.values())  # untrained: nothing is free


def test_a_commentarys_template_is_its_reason_whatever_the_numbers():
    assert template("Slowing down for the car ahead, 16 m away.") == template("Slowing down for the car ahead, 7 m "
                                                                             "away.") == "Slowing down for the car "\
                                                                                         "ahead, # m away."
    assert template("Keeping the lane at 24.5 m/s. ") == "Keeping the lane at # m/s."
    assert template("Slowing down for the bend at 9 m/s.") != template("Slowing down for the car ahead, 9 m away.")


def test_a_weight_average_is_returned_without_changing_the_training_it_follows():
    data = toy_dataset()
    config = TrainConfig(steps=8, batch_size=8, lr=3e-3, warmup_steps=2, seed=0, bf16_autocast=False,
                         balance_scenarios=False)
    last, plain = train(SMALL, data, config, progress=False, val=data)
    averaged, summary = train(SMALL, data, dataclasses.replace(config, ema_decay=0.9), progress=False, val=data)
    assert summary["last"]["loss"] == plain["last"]["loss"]  # the same optimisation: the average is only a shadow
    assert summary["validation_last_step"] == plain["validation"]
    assert summary["validation"] != plain["validation"]
    # the average of the 8 steps' weights with warm-up decays min(0.9, (1+t)/(10+t)), recomputed from scratch here
    fresh = build_backbone(dataclasses.replace(SMALL, seed=0))
    name, start = next((n, p.detach().clone()) for n, p in fresh.named_parameters() if p.ndim >= 2)
    got, final = dict(averaged.named_parameters())[name], dict(last.named_parameters())[name]
    assert not torch.equal(got, final)
    assert (got - start).norm() < (final - start).norm()  # it lags behind the last step, toward the start


def test_a_dagger_round_goes_on_from_the_given_weights_and_refuses_another_shape():
    data = toy_dataset()
    config = TrainConfig(steps=6, batch_size=8, lr=3e-3, warmup_steps=2, seed=0, bf16_autocast=False,
                         balance_scenarios=False)
    first, _ = train(SMALL, data, config, progress=False)
    before = {k: v.clone() for k, v in first.state_dict().items()}
    again, summary = train(SMALL, data, dataclasses.replace(config, steps=3), progress=False, val=data, init=first)
    assert again is first  # trained in place, not rebuilt from the seed
    changed = [k for k, v in again.state_dict().items() if not torch.equal(v, before[k])]
    assert changed and summary["first"]["loss"] < 0.9 * 38.0  # starts where the first round ended, not from scratch
    other = dataclasses.replace(SMALL, num_speed_queries=SMALL.num_speed_queries + 1)
    with pytest.raises(ValueError, match="init"):
        train(other, data, config, progress=False, init=first)


class _FixedExpert:
    """The label side of a DAgger step: always the same clean answer."""

    def begin(self, env, plan):
        pass

    def infer(self, obs):
        return {"route": np.full((20, 2), 7.0, np.float32), "speed_wps": np.full((10, 2), 3.0, np.float32),
                "text": "Keeping the lane at 20 m/s."}


def test_model_driven_collection_executes_the_model_and_records_the_expert():
    torch.manual_seed(0)
    data = toy_dataset(2)
    policy = Policy(build_backbone(SMALL), _NoGate())
    agent = ModelDriven(_FixedExpert(), policy)
    obs = {"image": data.images[0], "speed": 12.0, "target_points": data.target_points[0], "frame": 4}
    executed = agent.infer(obs)
    model = policy.infer(Frame(data.images[0], 12.0, data.target_points[0], mode="direct"))
    np.testing.assert_allclose(executed["route"], model.route)  # what drives is the model ...
    np.testing.assert_allclose(executed["speed_wps"], model.speed_wps)
    [row] = agent.rows  # ... what is learnt is the expert's answer from that state
    assert float(row["route"][0, 0]) == 7.0 and row["text"].startswith("Keeping") and not row["perturbed"]
    with pytest.raises(ValueError, match="camera view"):  # a model never drives on frames of another view
        ModelDriven(_FixedExpert(), policy, camera_view="world")
    assert ModelDriven(_FixedExpert(), policy, camera_view=SMALL.camera_view).policy is policy


def test_shards_of_several_folders_load_in_the_order_given(tmp_path):
    data = toy_dataset(3)
    for name, seed in (("a", 1), ("b", 2)):
        (tmp_path / name).mkdir()
        np.savez_compressed(tmp_path / name / "toy_s000.npz", images=data.images, speed=data.speed,
                            target_points=data.target_points, route=data.route, speed_wps=data.speed_wps,
                            text=data.text, perturbed=np.zeros(3, bool), frame=np.arange(3),
                            scenario=np.array("merge"), seed=np.array(seed))
    loaded = load_shards([tmp_path / "b", tmp_path / "a"])
    assert loaded["seed"].tolist() == [2, 2, 2, 1, 1, 1]
    with pytest.raises(FileNotFoundError, match="no .npz shards"):
        load_shards([tmp_path])


def test_reproduce_collects_trains_and_ships_and_keeps_collected_shards(tmp_path):
    pytest.importorskip("highway_env")
    quick = TrainConfig(steps=3, batch_size=4, lr=1e-3, warmup_steps=1, seed=0, log_every=1, bf16_autocast=False)
    recipe = Recipe(scenarios=("highway",), train_seeds=(0,), val_seeds=(90,), train=quick,
                    finetune=Finetune(routes=(("highway", (1,)),), train=dataclasses.replace(quick, steps=2)),
                    dagger=(DaggerRound(routes=(("highway", (2,)),), train=dataclasses.replace(quick, steps=2)),),
                    cautious=dataclasses.replace(quick, steps=2, overspeed_weight=3.0, overspeed_car_m=20.0))
    work, out = tmp_path / "work", tmp_path / "drive"
    summary = reproduce(SMALL, work, out, recipe, progress=False)
    # the fine-tune went on from the first training's weights, on both folders of shards
    assert summary["inits"][0] == str(work / "base") and (work / "base" / "model.safetensors").is_file()
    assert (work / "finetune" / "model.safetensors").is_file()
    assert summary["data"][:2] == [str(work / "data"), str(work / "extra_highway")]
    assert (work / "extra_highway" / "highway_s001.npz").is_file()
    assert summary["base"]["last"]["step"] == 2 and len((work / "finetune_log.jsonl").read_text().splitlines()) == 2
    # then the DAgger round: the fine-tuned weights drove its route, and its training went on from them
    dagger = work / "dagger1_highway"
    assert summary["before"]["init"] == str(work / "finetune") and summary["data"][2:] == [str(dagger)]
    assert summary["before"]["last"]["step"] == 1 and len((work / "dagger1_log.jsonl").read_text().splitlines()) == 2
    # and the shipped training went on from the round's weights on the same shards, cautious near a car
    assert summary["init"] == str(work / "dagger1") and (work / "dagger1" / "model.safetensors").is_file()
    assert summary["inits"] == [str(work / "base"), str(work / "finetune"), str(work / "dagger1")]
    assert summary["recipe"]["cautious"]["overspeed_weight"] == 3.0
    assert summary["last"]["step"] == 1 and len((work / "cautious_log.jsonl").read_text().splitlines()) == 2
    drove = json.loads((dagger / "collect.json").read_text())
    assert drove["driver"] == str(work / "finetune") and drove["noise"] is None
    assert drove["driver_sha256"] == weights_sha256(work / "finetune") != weights_sha256(work / "base")
    with np.load(dagger / "highway_s002.npz", allow_pickle=False) as shard:
        assert not shard["perturbed"].any() and len(shard["text"]) > 0  # the model drove; the expert labelled
    hw, view = SMALL.camera_size, SMALL.camera_view
    assert _collected(dagger, ("highway",), (2,), hw, view, driver=work / "finetune")
    assert not _collected(dagger, ("highway",), (2,), hw, view, driver=work / "base")  # other weights drove
    assert not _collected(dagger, ("highway",), (2,), hw, view)  # not the expert's own drive
    with np.load(work / "data" / "highway_s000.npz", allow_pickle=False) as shard:
        assert shard["images"].shape[1:] == (*SMALL.camera_size, 3) and len(shard["text"]) > 20
        terms = dict(zip(TERMS, shard["terms"].T))  # the expert's decision terms, one row per decision
        assert shard["terms"].shape == (len(shard["text"]), len(TERMS)) and np.isfinite(terms["v0"]).all()
        named = np.char.find(shard["text"].astype(str), "car ahead") >= 0  # a named car has its gap recorded
        assert np.isfinite(terms["gap_m"][named]).all()
        spoken = [int(str(t).split(", ")[1].split(" m")[0]) for t in shard["text"][named]]
        assert np.array_equal(np.round(terms["gap_m"][named]).astype(int), spoken)
        assert all(str(t).startswith(("Keeping the lane at", "Slowing down for the", "Waiting for a gap"))
                   for t in shard["text"])
    assert (out / "model.safetensors").is_file() and (out / "default_gate.onnx").is_file()
    load_backbone_dir(out)  # what was shipped loads back
    logged = [json.loads(line) for line in (work / "train_log.jsonl").read_text().splitlines()]
    assert len(logged) >= 3 and all(np.isfinite(row["loss"]) for row in logged)
    written = json.loads((work / "train.json").read_text())
    assert written["recipe"]["train_seeds"] == [0] and written["recipe"]["train"]["steps"] == 3
    finetune = written["recipe"]["finetune"]
    assert finetune["routes"] == [["highway", [1]]] and finetune["train"]["steps"] == 2
    assert summary["gate"]["frames"] > 0
    # a rerun keeps what is collected (the same routes, camera and noise) and drives again otherwise
    assert _collected(work / "data", recipe.scenarios, recipe.train_seeds, hw, view)
    assert not _collected(work / "data", recipe.scenarios, (0, 1), hw, view)  # seed 1 was never driven
    assert not _collected(work / "val", ("merge",), recipe.val_seeds, hw, view)
    assert not _collected(work / "data", recipe.scenarios, recipe.train_seeds, (64, 128), view)  # another camera
    assert not _collected(work / "data", recipe.scenarios, recipe.train_seeds, hw, "world")  # another view
    assert json.loads((work / "data" / "collect.json").read_text())["expert"]["merging_leaders"] is False
    assert not _collected(work / "data", recipe.scenarios, recipe.train_seeds, hw, view, ExpertConfig())  # labels
    # shards rendered in one view are refused by a backbone that expects another
    assert str(load_shards(work / "data", "ego_forward")["text"][0])
    with pytest.raises(ValueError, match="camera view"):
        load_shards(work / "data", "world")


def test_the_shipped_recipe_is_what_trained_the_shipped_weights_on_disjoint_seeds():
    from pathlib import Path

    shipped = json.loads((Path(__file__).parents[4] / "reports" / "drive_train.json").read_text())["config"]
    recipe = dataclasses.asdict(SHIPPED_RECIPE.train)
    # auto: bf16 autocast where the CPU has native bf16 (the shipped run's AVX512-BF16 machine), fp32 elsewhere
    assert recipe.pop("bf16_autocast") is None and isinstance(shipped.pop("bf16_autocast"), bool)
    assert set(shipped) <= set(recipe)
    defaults = dataclasses.asdict(TrainConfig())  # a field added after the report was written: its default
    assert recipe == {k: shipped.get(k, defaults[k]) for k in recipe}
    assert not set(SHIPPED_RECIPE.train_seeds) & set(SHIPPED_RECIPE.val_seeds)
    assert max(SHIPPED_RECIPE.train_seeds + SHIPPED_RECIPE.val_seeds) < EVAL_SEED_FLOOR
    # and the fine-tune that followed it (reports/drive_finetune.json), on routes disjoint from the others
    finetune = json.loads((Path(__file__).parents[4] / "reports" / "drive_finetune.json").read_text())["config"]
    recipe = dataclasses.asdict(SHIPPED_RECIPE.finetune.train)
    assert recipe.pop("bf16_autocast") is None and isinstance(finetune.pop("bf16_autocast"), bool)
    assert set(finetune) <= set(recipe)
    assert recipe == {k: finetune.get(k, defaults[k]) for k in recipe}
    assert [scenario for scenario, _ in SHIPPED_RECIPE.finetune.routes] == ["racetrack", "merge"]
    for _, seeds in SHIPPED_RECIPE.finetune.routes:
        extra = set(seeds)
        assert not extra & set(SHIPPED_RECIPE.train_seeds + SHIPPED_RECIPE.val_seeds) and max(extra) < EVAL_SEED_FLOOR


def test_the_shipped_weights_are_what_the_recipes_dagger_rounds_and_cautious_training_made():
    from pathlib import Path

    from bluevla.models.backbone import WEIGHTS_ROOT
    from bluevla.models.config import BackboneConfig

    root = Path(__file__).parents[4]
    rounds = json.loads((root / "reports" / "drive_dagger_exit.json").read_text())["rounds"]
    defaults = dataclasses.asdict(TrainConfig())
    used = set(SHIPPED_RECIPE.train_seeds + SHIPPED_RECIPE.val_seeds)
    measured_rounds = [rounds[f"round_{i}"] for i in range(1, len(SHIPPED_RECIPE.dagger) + 1)]
    for measured, planned in zip(measured_rounds, SHIPPED_RECIPE.dagger, strict=True):
        config, recipe = dict(measured["training"]["config"]), dataclasses.asdict(planned.train)
        assert recipe.pop("bf16_autocast") is None and isinstance(config.pop("bf16_autocast"), bool)
        assert recipe == {k: config.get(k, defaults[k]) for k in recipe}
        ((scenario, seeds),) = planned.routes
        assert measured["collected"]["scenarios"][scenario]["routes"] == len(seeds)
        assert not set(seeds) & used and max(seeds) < EVAL_SEED_FLOOR  # disjoint from training, held-out, evaluation
        used |= set(seeds)
    # the last round's weights went on into the cautious training, whose weights are the package's
    cautious = json.loads((root / "reports" / "drive_cautious.json").read_text())
    assert cautious["training"]["init_weights_sha256"] == measured_rounds[-1]["weights_sha256"]
    config, recipe = dict(cautious["training"]["config"]), dataclasses.asdict(SHIPPED_RECIPE.cautious)
    assert recipe.pop("bf16_autocast") is None and isinstance(config.pop("bf16_autocast"), bool)
    assert recipe == {k: config.get(k, defaults[k]) for k in recipe}
    package = WEIGHTS_ROOT / "drive"  # in the drive preset's shape
    assert (root / cautious["kept_in"]).resolve() == package.resolve()
    assert weights_sha256(package) == cautious["weights_sha256"]
    assert BackboneConfig.from_dict(json.loads((package / "bluevla_backbone.json").read_text())) == DRIVE


def test_close_starts_are_the_racetrack_routes_that_start_behind_a_slow_car():
    pytest.importorskip("highway_env")
    from bluevla.models.toolkit.drive_data import close_starts, racetrack_starts
    from bluevla.models.toolkit.drive_ship import RACETRACK_CLOSE_STARTS

    assert close_starts(list(range(60))) == [52]  # the one such start in seeds 0-59 (docs/drive_model.md)
    start, far = racetrack_starts([52, 0])
    assert 8.0 < start["gap_m"] < 22.0 and start["front_speed"] < start["ego_speed"] - 2.0
    assert far["gap_m"] >= 22.0 or far["front_speed"] >= 7.8
    assert racetrack_starts([0]) == [far]  # a reset per seed: the same start whatever came before
    # the fine-tune's routes are close_starts' choice (checked on a slice of its range: ~5 s per 100 seeds)
    assert close_starts(list(range(100, 300))) == [s for s in RACETRACK_CLOSE_STARTS if s < 300]
    assert min(RACETRACK_CLOSE_STARTS) >= 100 and max(RACETRACK_CLOSE_STARTS) < EVAL_SEED_FLOOR


def test_the_drive_preset_is_the_shipped_weights_config_so_reproduce_rebuilds_them():
    from pathlib import Path

    from bluevla.models.config import BackboneConfig

    shipped = Path(__file__).parents[4] / "models" / "weights" / "drive" / "bluevla_backbone.json"
    assert BackboneConfig.from_dict(json.loads(shipped.read_text())) == DRIVE  # camera view included


def test_train_backbone_takes_another_camera_view_for_a_candidate():
    from bluevla.models.toolkit.drive_cli import _config
    from bluevla.service.cli import build_parser

    other = "ego_forward" if DRIVE.camera_view == "world" else "world"
    args = build_parser().parse_args(["train-backbone", "reproduce", "--work", "w", "--out", "o",
                                      "--camera-view", other])
    cfg = _config("drive", args.camera_view)
    assert cfg.camera_view == other and dataclasses.replace(cfg, camera_view=DRIVE.camera_view) == DRIVE
    assert _config("drive", None) == DRIVE
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train-backbone", "collect", "--out", "o", "--camera-view", "side"])


def test_train_takes_a_deeper_vision_tower_and_builds_it(tmp_path, capsys):
    from bluevla.models.toolkit.drive_cli import _config
    from bluevla.service.cli import build_parser

    args = build_parser().parse_args(["train-backbone", "train", "--data", str(tmp_path), "--out", "o",
                                      "--vision-layers", "3"])
    cfg = _config(args.backbone, args.camera_view, args.vision_layers)
    assert cfg.vision.num_layers == 3 != DRIVE.vision.num_layers
    assert dataclasses.replace(cfg, vision=DRIVE.vision) == DRIVE
    assert len(build_backbone(cfg).vlm.model.vision_tower.encoder.layer) == 3
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train-backbone", "train", "--data", str(tmp_path), "--out", "o",
                                   "--vision-layers", "0"])
    assert "--vision-layers: must be at least 1, got 0" in capsys.readouterr().err


def test_reproduce_takes_another_training_seed_and_keeps_the_rest_of_the_recipe():
    from bluevla.models.toolkit.drive_cli import _recipe
    from bluevla.models.toolkit.drive_ship import SHIPPED_RECIPE
    from bluevla.service.cli import build_parser

    base = ["train-backbone", "reproduce", "--work", "w", "--out", "o"]
    assert _recipe(build_parser().parse_args(base)) == SHIPPED_RECIPE
    recipe = _recipe(build_parser().parse_args([*base, "--train-seed", "3", "--steps", "50", "--bucket-power", "0.5",
                                                "--ema", "0.99", "--lr", "5e-4", "--warmup", "200",
                                                "--prompt-speed-noise", "4", "--prompt-speed-noise-rel", "0.15",
                                                "--path-weight", "2"]))
    train = recipe.train
    assert (train.seed, train.steps, train.bucket_power, train.ema_decay, train.lr, train.warmup_steps,
            train.prompt_speed_noise, train.prompt_speed_noise_rel, train.path_weight) == (
        3, 50, 0.5, 0.99, 5e-4, 200, 4.0, 0.15, 2.0)
    assert SHIPPED_RECIPE.train.seed != 3
    assert dataclasses.replace(recipe, train=SHIPPED_RECIPE.train) == SHIPPED_RECIPE  # data and the rest unchanged
    dagger = SHIPPED_RECIPE.dagger  # the shipped weights' two exit rounds; --no-dagger stops after the fine-tune
    assert [r.routes for r in dagger] == [(("exit", tuple(range(100, 160))),), (("exit", tuple(range(160, 220))),)]
    assert all(r.train.steps == 600 for r in dagger)
    assert _recipe(build_parser().parse_args([*base, "--no-dagger"])) == dataclasses.replace(SHIPPED_RECIPE, dagger=())
    cautious = SHIPPED_RECIPE.cautious  # then 600 steps with the cautious speed near a car; --no-cautious skips them
    assert (cautious.steps, cautious.overspeed_weight, cautious.overspeed_car_m) == (600, 3.0, 20.0)
    assert _recipe(build_parser().parse_args([*base, "--no-cautious"])) == dataclasses.replace(SHIPPED_RECIPE,
                                                                                             cautious=None)


def test_slow_merges_are_the_merge_routes_stuck_behind_a_slower_car():
    pytest.importorskip("highway_env")
    from bluevla.models.toolkit.drive_data import is_slow_merge, merge_drives
    from bluevla.models.toolkit.drive_ship import MERGE_SLOW_LEADERS, SHIPPED_LABELS

    stuck, free = merge_drives([101, 104], SHIPPED_LABELS)  # ~2 s a route, no rendering
    assert stuck["status"] == free["status"] == "Completed"
    assert stuck["min_speed_past_ramp"] < 15.5 and stuck["decisions"] >= 84
    assert free["min_speed_past_ramp"] >= 15.5 or free["decisions"] < 84
    # the fine-tune's merge routes are slow_merges' choice: 101 is one, 104 is not
    assert is_slow_merge(stuck) and not is_slow_merge(free)
    assert 101 in MERGE_SLOW_LEADERS and 104 not in MERGE_SLOW_LEADERS and min(MERGE_SLOW_LEADERS) >= 100


def test_make_dataset_compacts_the_images_in_place_as_a_selection_would():
    from bluevla.models.toolkit.drive_train import _compact_rows

    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2500, 2, 3, 3), dtype=np.uint8)  # > one 1024-row chunk
    keep = rng.random(2500) > 0.3
    keep[:5] = False  # the first rows dropped: every kept row moves
    expected = images[keep].copy()
    got = _compact_rows(images, keep)
    assert np.array_equal(got, expected) and np.shares_memory(got, images)  # no second copy of the frames
