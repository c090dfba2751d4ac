"""Why the `drive` model gets the commentary's reason wrong: what the expert's reason depends on, and what of it the
model's own state carries.

Usage (venv's python, repo root; ~15 min on 2 cores):
    python reports/measure_commentary_reason.py BACKBONE TRAIN_SHARDS VAL_SHARDS > reports/commentary_reason.json
e.g. `drive WORK/data WORK/val` (the recipe's shards, `bluevla train-backbone collect`).

1. Replay: the held-out routes of VAL_SHARDS are driven again exactly as `collect` drove them (same perturbed
   expert, same seeds: the same frames); per decision it records the expert's internals (the nearest obstacle's
   gap and speed, the IDM's interaction and free-road terms, the binding curve) and the model's greedy
   language-mode text on the frame. Out: how often the model gives the expert's reason, by scenario and by the
   gap to the car the expert names, and whether that car lies within the frame.
2. What one frame could tell: a small classifier from what a single frame shows (the ego's speed, the nearest
   obstacle's gap and whether the frame shows it, how far the frame reaches ahead, the scenario), cross-validated
   over the replayed routes' seeds, against the expert's reason; then with more added, one set at a time: the
   binding bend where the frame shows it, that bend wherever it is, the cruise and free-road speeds, the
   obstacle's speed and the IDM terms (the last two sets are not in a frame; they are the expert's rules).
3. Probes: a small classifier (one hidden layer of 64-128, fit on TRAIN_SHARDS frames, scored on VAL_SHARDS) from
   four inputs to the expert's reason: the prompt's state (speed, target points, scenario); that plus the expert's
   own action (route and speed waypoints: what it does); that plus the model's direct action instead; and the
   model's prefill hidden state (where its first commentary token is read from). And whether the model's state
   holds the gap to the nearest car at all: a regressor from its prefill hidden state and from its image tokens,
   scored against the expert's recorded gap (shards collected with the expert's terms, since 2026-12-24).
"""

from __future__ import annotations

import json
import sys
from collections import Counter

import numpy as np
import torch
from measure_camera_view import view_ahead  # reports/: the frame's reach ahead along the ego's heading

from bluevla.clients.sim.episode import run_episode
from bluevla.clients.sim.expert import TERMS, Expert
from bluevla.clients.sim.scenarios import env_config, get_scenario, make_env, route_id
from bluevla.models import load_policy
from bluevla.models.toolkit.drive_data import SCENARIO_IDS, NoiseConfig, PerturbedExpert, load_shards
from bluevla.models.toolkit.drive_ship import SHIPPED_LABELS
from bluevla.models.toolkit.drive_train import AUX_PRESENT_M, SampleMaker, make_dataset
from bluevla.models.types import Frame

PROBE_TRAIN_FRAMES = 6000


def reason(text: str) -> str:
    """The commentary's reason in one word."""
    for word, key in (("car", "car"), ("bend", "bend"), ("Keeping", "keep"), ("gap", "gap")):
        if word in text:
            return key
    return text[:16]


def expert_terms(expert: Expert, v: float) -> dict:
    """The expert's last decision's terms (`decision_terms`) as the rows below use them: None where there is none."""
    t = {k: (None if not np.isfinite(x) else float(x)) for k, x in expert.terms.items()}
    return {"v": v, "gap": t["gap_m"], "obstacle_speed": t["obstacle_speed"], "interaction": t["interaction"],
            "free": t["free"], "v0": t["v0"], "cruise": t["cruise"],
            "curve_m": t["curve_m"] if t["curve_m"] is not None else expert.config.curve_preview_m,
            "curve_limit": t["curve_limit"] if t["curve_limit"] is not None else min(t["cruise"], 40.0)}


def replay(policy, scenario: str, seed: int, rows: list[dict]) -> None:
    hw = policy.model.cfg.camera_size
    sc = get_scenario(scenario)
    expert = Expert(SHIPPED_LABELS)
    agent = PerturbedExpert(expert, NoiseConfig(), np.random.default_rng([seed, SCENARIO_IDS.get(scenario, 99)]))
    env = make_env(sc, env_config(sc, seed, hw, duration_s=1e6))
    cfg = env.unwrapped.config
    size = (hw[1] / cfg["scaling"], hw[0] / cfg["scaling"], *cfg["centering_position"])

    def infer(obs: dict) -> dict:
        reply = agent.infer(obs)
        frame = Frame(obs["image"], float(obs["speed"]), np.asarray(obs["target_points"], np.float32),
                      mode="language")
        text = policy.infer(frame).text or ""
        rows.append({**expert_terms(expert, float(obs["speed"])), "scenario": scenario, "seed": seed,
                     "expert": reason(reply["text"]), "model": reason(text),
                     "ahead": view_ahead(float(expert.env.vehicle.heading), *size)})
        return reply

    try:
        run_episode(env, sc, seed, seed=seed, mode="direct", route_id=route_id(scenario, seed), infer=infer,
                    camera_hw=hw, on_start=agent.begin, render=True)
    finally:
        env.close()


def replay_summary(rows: list[dict]) -> dict:
    right = np.array([r["expert"] == r["model"] for r in rows])
    out = {"frames": len(rows), "reason_right": float(right.mean()), "by_scenario": {}}
    for name in sorted({r["scenario"] for r in rows}):
        mine = [r for r in rows if r["scenario"] == name]
        wrong = Counter((r["expert"], r["model"]) for r in mine if r["expert"] != r["model"])
        out["by_scenario"][name] = {
            "frames": len(mine), "reason_right": float(np.mean([r["expert"] == r["model"] for r in mine])),
            "expert_reasons": dict(Counter(r["expert"] for r in mine)),
            "confusions": [{"expert": e, "model": m, "frames": n} for (e, m), n in wrong.most_common(4)]}
    cars = [r for r in rows if r["expert"] == "car" and r["gap"] is not None]
    by_gap = {}
    for lo, hi in ((-1e9, 20.0), (20.0, 40.0), (40.0, 1e9)):
        chosen = [r for r in cars if lo <= r["gap"] < hi]
        by_gap[f"{max(lo, 0):.0f}-{hi:.0f} m" if hi < 1e9 else f">= {lo:.0f} m"] = {
            "frames": len(chosen), "model_says_car": float(np.mean([r["model"] == "car" for r in chosen]))
            if chosen else None}
    visible = [r["gap"] + 2.5 < r["ahead"] for r in cars]
    out["car_frames"] = {"frames": len(cars), "within_frame": float(np.mean(visible)),
                         "model_says_car_within_frame": float(np.mean([r["model"] == "car"
                                                                       for r, v in zip(cars, visible) if v])),
                         "model_says_car_beyond_frame": float(np.mean([r["model"] == "car"
                                                                       for r, v in zip(cars, visible) if not v])),
                         "by_gap": by_gap}
    return out


def one_frame_ceiling(rows: list[dict]) -> dict:
    """How well the expert's reason follows from quantities of one decision, cross-validated: each replayed seed's
    routes scored by a classifier fit on the other seeds'. From what a frame shows (the ego's speed, the nearest
    obstacle's gap, whether it lies within the frame, how far the frame reaches ahead, the scenario) up, one
    feature set at a time: plus the binding bend where the frame shows it; plus that bend wherever it is; plus the
    cruise speed and the free-road speed `v0` (neither is in a frame or the prompt: v0 < cruise is the bend rule
    itself); plus the obstacle's speed and the IDM terms (the obstacle rule itself)."""
    scenarios = sorted({r["scenario"] for r in rows})
    seeds = np.array([r["seed"] for r in rows])
    classes = sorted({r["expert"] for r in rows})
    y = np.array([classes.index(r["expert"]) for r in rows])

    def shown(r: dict) -> list[float]:
        gap = min(r["gap"], 80.0) if r["gap"] is not None else 80.0
        return [r["v"], gap, float(r["gap"] is None), min(r["ahead"], 80.0), float(gap + 2.5 < r["ahead"]),
                *[float(r["scenario"] == s) for s in scenarios]]

    def bend_in_frame(r: dict) -> list[float]:
        seen = r["curve_m"] < r["ahead"]
        return [*shown(r), r["curve_limit"] if seen else 40.0, r["curve_m"] if seen else 80.0, float(seen)]

    def bend(r: dict) -> list[float]:
        return [*shown(r), r["curve_limit"], r["curve_m"]]

    def speeds(r: dict) -> list[float]:
        return [*bend(r), r["cruise"], r["v0"]]

    def idm(r: dict) -> list[float]:
        speed = r["obstacle_speed"] if r["obstacle_speed"] is not None else r["v"]
        return [*speeds(r), speed, r["interaction"], r["free"]]

    out = {}
    for name, make in (("what one frame shows: speed, gap", shown), ("plus the bend where the frame shows it",
                                                                      bend_in_frame),
                       ("plus the bend wherever it is", bend), ("plus the cruise and free-road speeds (unseen)",
                                                                speeds),
                       ("plus the obstacle's speed and the IDM terms (unseen)", idm)):
        x = np.array([make(r) for r in rows], np.float32)
        right = np.zeros(len(rows), bool)
        for held in np.unique(seeds):
            fit, test = seeds != held, seeds == held
            right[test] = probe_predict(x[fit], y[fit], x[test], 64, epochs=1500) == y[test]
        out[name] = {"reason_right": float(right.mean()),
                     "by_scenario": {s: float(right[[r["scenario"] == s for r in rows]].mean()) for s in scenarios}}
    return out


def features(policy, data, idx) -> dict[str, np.ndarray]:
    hidden, route, wps = [], [], []
    for i in idx:
        out = policy.infer(Frame(data.images[i], float(data.speed[i]), data.target_points[i].astype(np.float32),
                                 mode="direct"))
        hidden.append(out.hidden)
        route.append(out.route.ravel())
        wps.append(out.speed_wps.ravel())
    n = len(idx)
    return {"hidden": np.array(hidden), "model_action": np.concatenate([np.array(route), np.array(wps)], 1),
            "expert_action": np.concatenate([data.route[idx].reshape(n, -1), data.speed_wps[idx].reshape(n, -1)], 1),
            "prompt": np.concatenate([data.speed[idx, None], data.target_points[idx].reshape(n, -1)], 1),
            "reason": np.array([reason(str(t)) for t in data.text[idx]]), "scenario": data.scenario[idx],
            "rows": np.asarray(idx)}


def probe(x_train, y_train, x_val, y_val, hidden: int) -> float:
    return float((probe_predict(x_train, y_train, x_val, hidden) == y_val).mean())


def probe_predict(x_train, y_train, x_val, hidden: int, epochs: int = 300) -> np.ndarray:
    """A one-hidden-layer classifier fit on (x_train, y_train) (standardised inputs, AdamW, full batch): its
    classes for x_val."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    xt = torch.tensor((x_train - mu) / sd, dtype=torch.float32)
    xv = torch.tensor((x_val - mu) / sd, dtype=torch.float32)
    torch.manual_seed(0)
    k = int(y_train.max()) + 1 + 8  # room for classes only the held-out part has (never predicted: wrong)
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], hidden), torch.nn.GELU(), torch.nn.Linear(hidden, k))
    opt = torch.optim.AdamW(net.parameters(), 3e-3, weight_decay=1e-2)
    yt = torch.tensor(y_train)
    for _ in range(epochs):
        opt.zero_grad()
        torch.nn.functional.cross_entropy(net(xt), yt).backward()
        opt.step()
    with torch.no_grad():
        return net(xv).argmax(1).numpy()


def probes(policy, train_dir: str, val_dir: str) -> dict:
    view = policy.model.cfg.camera_view
    train, val = make_dataset(load_shards(train_dir, view)), make_dataset(load_shards(val_dir, view))
    rng = np.random.default_rng(0)
    ft = features(policy, train, np.sort(rng.choice(len(train), min(PROBE_TRAIN_FRAMES, len(train)), replace=False)))
    fv = features(policy, val, np.arange(len(val)))
    classes = sorted(set(ft["reason"]) | set(fv["reason"]))
    scenarios = sorted(set(ft["scenario"]))
    yt = np.array([classes.index(c) for c in ft["reason"]])
    yv = np.array([classes.index(c) for c in fv["reason"]])

    def prompt(f):
        return np.concatenate([f["prompt"], np.stack([f["scenario"] == s for s in scenarios], 1)], 1)

    inputs = {"prompt state (speed, target points, scenario)": lambda f: prompt(f),
              "prompt state + the expert's action": lambda f: np.concatenate([prompt(f), f["expert_action"]], 1),
              "prompt state + the model's direct action": lambda f: np.concatenate([prompt(f), f["model_action"]], 1),
              "the model's prefill hidden state": lambda f: f["hidden"]}
    out = {"train_frames": len(yt), "val_frames": len(yv),
           "majority": float(max(np.mean(yv == k) for k in range(len(classes))))}
    for name, make in inputs.items():
        out[name] = probe(make(ft), yt, make(fv), yv, 128 if "hidden" in name else 64)
    out["gap"] = gap_probes(policy, train, val, ft, fv)
    return out


def gap_probes(policy, train, val, ft: dict, fv: dict) -> dict:
    """Does the model's state hold the gap to the nearest car on the route (the shards' expert terms)? A small
    regressor (L1) from the prefill hidden state, and from the image tokens entering the LLM (each token's 32
    principal components), fit on TRAIN frames with a car within AUX_PRESENT_M, scored on VAL's: mean error
    against the median's, and the share within 5 m."""
    col = TERMS.index("gap_m")
    gap_t, gap_v = train.terms[ft["rows"], col], val.terms[fv["rows"], col]
    if np.isnan(gap_t).all() or np.isnan(gap_v).all():
        return {"skipped": "shards collected before the expert's terms were recorded (2026-12-24)"}
    near_t, near_v = gap_t < AUX_PRESENT_M, gap_v < AUX_PRESENT_M  # NaN (no car) compares False
    model = policy.model
    make = SampleMaker(model)  # the serving preprocessing

    @torch.no_grad()
    def image_tokens(data, rows):
        return torch.stack([model.image_features(make(data, int(i)).pixels.to(model.dtype)).float()
                            for i in rows])  # (n, n_img, d)

    it, iv = image_tokens(train, ft["rows"][near_t]), image_tokens(val, fv["rows"][near_v])
    mean = it.reshape(-1, it.shape[-1]).mean(0)
    _, _, pcs = torch.pca_lowrank(it.reshape(-1, it.shape[-1]) - mean, q=32, center=False)
    inputs = {"the model's prefill hidden state": (ft["hidden"][near_t], fv["hidden"][near_v]),
              "the image tokens (32 components each)": (((it - mean) @ pcs).reshape(len(it), -1).numpy(),
                                                        ((iv - mean) @ pcs).reshape(len(iv), -1).numpy())}
    truth = gap_v[near_v]
    out = {"train_frames": int(near_t.sum()), "val_frames": int(near_v.sum()),
           "median_mae_m": float(np.abs(truth - np.median(gap_t[near_t])).mean())}
    for name, (xt, xv) in inputs.items():
        err = np.abs(regress(xt, gap_t[near_t], xv) - truth)
        out[name] = {"mae_m": float(err.mean()), "within_5_m": float((err < 5.0).mean())}
    return out


def regress(x_train, y_train, x_val, hidden: int = 128, epochs: int = 400) -> np.ndarray:
    """A one-hidden-layer regressor fit with L1 on (x_train, y_train) (standardised inputs): its values for x_val."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    xt = torch.tensor((x_train - mu) / sd, dtype=torch.float32)
    xv = torch.tensor((x_val - mu) / sd, dtype=torch.float32)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(xt.shape[1], hidden), torch.nn.GELU(), torch.nn.Linear(hidden, 1))
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
    yt = torch.tensor(y_train, dtype=torch.float32)
    for _ in range(epochs):
        opt.zero_grad()
        torch.nn.functional.l1_loss(net(xt).squeeze(1), yt).backward()
        opt.step()
    with torch.no_grad():
        return net(xv).squeeze(1).numpy()


def main() -> None:
    backbone, train_dir, val_dir = sys.argv[1:4]
    policy = load_policy(backbone, gate_kind="never")
    val = load_shards(val_dir, policy.model.cfg.camera_view)
    routes = sorted({(str(s), int(d)) for s, d in zip(val["scenario"], val["seed"])})
    rows: list[dict] = []
    for scenario, seed in routes:
        replay(policy, scenario, seed, rows)
    result = {"backbone": backbone, "routes": [f"{s}/{d}" for s, d in routes], "replay": replay_summary(rows),
              "one_frame_ceiling": one_frame_ceiling(rows), "probes": probes(policy, train_dir, val_dir)}
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
