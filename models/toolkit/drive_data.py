"""Expert data from `bluevla sim`'s own episode loop: the frames it would send, labelled by the privileged expert.

Each job drives one route (scenario, episode = seed) with one traffic seed through `clients/sim/episode.py` (its
rendering at the preset's camera size, target points, controller and outcome rules), with the privileged expert
(`clients/sim/expert.py`) as the model. Per decision it records the frame, speed and target points sent, and the
expert's clean labels: `route` (20 × ~1 m), `speed_wps` (10 × 0.25 s) and the commentary `text`.

Covariate shift (DAgger-style): what is *executed* is sometimes perturbed — for 1–3 s at a time the route is shifted
sideways by up to `lateral_m` and the speed waypoints scaled by up to ±`speed_frac` — while the label stays the
expert's clean answer from the state the perturbation led to, so the model sees how to recover.

DAgger proper (`driver=` a trained backbone): the model drives, in direct mode, exactly as it would behind the
service, and every state it reaches is labelled with the expert's answer from there, so the data covers the
model's own mistakes (the merge point it enters too fast, the exit lane change it starts beside a car) and what the
expert would have done instead. An episode ends where the model's drive ends (a collision included).

Shards: one compressed npz per job (`<scenario>_s<seed>.npz`), arrays only (loaded with allow_pickle=False):
images (n, H, W, 3) uint8, speed (n,), target_points (n, 2, 2), route (n, 20, 2), speed_wps (n, 10, 2) float32,
text (n,) unicode, perturbed (n,) bool, frame (n,) int32, terms (n, len(TERMS)) float32 (the expert's
`decision_terms`: what each commentary's reason rests on, NaN where there is none; shards collected before they
were recorded load with NaN); plus scalars scenario, seed, status.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bluevla.clients.sim.expert import TERMS, ExpertConfig

# Evaluation uses run seed 1000 and up (reports/, docs/simulator.md); training seeds must stay below this.
EVAL_SEED_FLOOR = 1000
SCENARIO_IDS = {"highway": 0, "merge": 1, "racetrack": 2, "exit": 3, "intersection": 4, "roundabout": 5}


@dataclass(frozen=True)
class NoiseConfig:
    start_prob: float = 0.05  # per decision: chance that a perturbation starts
    min_steps: int = 5  # its length in decisions (5 Hz): 1 s ...
    max_steps: int = 15  # ... to 3 s
    lateral_m: float = 1.2  # largest sideways shift of the executed route, metres
    speed_frac: float = 0.2  # largest relative change of the executed speed waypoints


def template(text: str) -> str:
    """The commentary with its numbers masked: which sentence (reason) it is, whatever the values."""
    return re.sub(r"\d+(\.\d+)?", "#", text.strip())


def token_kind(pieces: list[str], j: int) -> str:
    """What commentary token j (of the decoded `pieces`, EOS included) says: "first", "reason", "speed",
    "distance" or "other"."""
    if j == 0:
        return "first"
    if any(ch.isdigit() for ch in pieces[j]):
        rest = "".join(pieces[j:]).lstrip("0123456789 -")
        return "speed" if rest.startswith("m/s") else "distance"
    return "reason" if "".join(pieces[:j]).endswith("for the") else "other"


def label_row(obs: dict, clean: dict, *, perturbed: bool, terms: dict[str, float] | None = None) -> dict[str, Any]:
    """One recorded decision: what the sim sent (frame, speed, target points), the expert's clean answer and the
    terms its reason rests on (`decision_terms`; NaN where the expert gave none)."""
    terms = terms or {}
    return {"image": obs["image"], "speed": float(obs["speed"]),
            "target_points": np.asarray(obs["target_points"], np.float32),
            "route": clean["route"], "speed_wps": clean["speed_wps"], "text": clean["text"],
            "perturbed": perturbed, "frame": int(obs["frame"]),
            "terms": np.array([terms.get(k, np.nan) for k in TERMS], np.float32)}


class PerturbedExpert:
    """Wraps the expert: `infer` records its clean reply and returns a perturbed copy to be executed."""

    def __init__(self, expert: Any, noise: NoiseConfig, rng: np.random.Generator) -> None:
        self.expert, self.noise, self.rng = expert, noise, rng
        self.rows: list[dict[str, Any]] = []
        self._left, self._lateral, self._speed = 0, 0.0, 1.0

    def begin(self, env: Any, plan: Any) -> None:
        self.expert.begin(env, plan)

    def infer(self, obs: dict) -> dict:
        clean = self.expert.infer(obs)
        n = self.noise
        if self._left == 0 and self.rng.random() < n.start_prob:
            self._left = int(self.rng.integers(n.min_steps, n.max_steps + 1))
            self._lateral = float(self.rng.uniform(-n.lateral_m, n.lateral_m))
            self._speed = float(1.0 + self.rng.uniform(-n.speed_frac, n.speed_frac))
        self.rows.append(label_row(obs, clean, perturbed=self._left > 0, terms=getattr(self.expert, "terms", None)))
        if self._left == 0:
            return clean
        self._left -= 1
        route = clean["route"].copy()
        route[:, 1] += self._lateral * np.linspace(0.3, 1.0, len(route))  # ramp in: the car drifts off, not jumps
        return {**clean, "route": route, "speed_wps": clean["speed_wps"] * self._speed}


class ModelDriven:
    """DAgger: records the expert's clean reply as the label and returns the model's own direct-mode decision."""

    def __init__(self, expert: Any, policy: Any, camera_view: str | None = None) -> None:
        """`camera_view`: the view the frames are rendered in; a model trained on another is refused."""
        info = policy.info()
        trained_on = info.camera_view
        if camera_view is not None and trained_on != camera_view:
            raise ValueError(f"--driver: {info.backbone} was trained on the {trained_on!r} camera view, "
                             f"the frames would be {camera_view!r}: pass --camera-view {trained_on}")
        self.expert, self.policy = expert, policy
        self.rows: list[dict[str, Any]] = []

    def begin(self, env: Any, plan: Any) -> None:
        self.expert.begin(env, plan)

    def infer(self, obs: dict) -> dict:
        from bluevla.models.types import Frame

        clean = self.expert.infer(obs)
        self.rows.append(label_row(obs, clean, perturbed=False, terms=getattr(self.expert, "terms", None)))
        d = self.policy.infer(Frame(obs["image"], float(obs["speed"]), np.asarray(obs["target_points"], np.float32),
                                    mode="direct"))
        return {"route": d.route, "speed_wps": d.speed_wps, "text": "", "gate_prob": d.gate_prob,
                "language": False, "mode": "direct"}


_POLICIES: dict[str, Any] = {}  # per worker process: the driving model, loaded once


def _driving_policy(backbone: str) -> Any:
    if backbone not in _POLICIES:
        import torch

        from bluevla.models import load_policy

        torch.set_num_threads(1)  # one process per core
        _POLICIES[backbone] = load_policy(backbone, device="cpu")
    return _POLICIES[backbone]


def racetrack_starts(seeds: list[int]) -> list[dict[str, float]]:
    """The racetrack's start for each training route `episode = seed` (traffic seed `seed`), from the env's reset
    alone (one env, reset per seed): the gap (centre to centre, along the track) from the ego to highway-env's
    "front vehicle", which starts on the first bend, in the ego's lane, at 6-9 m/s, while the ego starts at 10 m/s
    8-70 m behind it."""
    from bluevla.clients.sim.scenarios import env_config, get_scenario, make_env, reset_seed

    sc = get_scenario("racetrack")
    env = make_env(sc, env_config(sc, 0, (64, 128), duration_s=1e6))  # the racetrack's config is the same per episode
    out = []
    try:
        for seed in seeds:
            env.reset(seed=reset_seed(seed, seed))
            u = env.unwrapped
            ego, front = u.vehicle, u.road.vehicles[1]
            lane = u.road.network.get_lane(ego.lane_index)
            ahead = lane.length - float(lane.local_coordinates(ego.position)[0])
            gap = ahead + float(u.road.network.get_lane(front.lane_index).local_coordinates(front.position)[0])
            out.append({"gap_m": float(gap), "ego_speed": float(ego.speed), "front_speed": float(front.speed)})
    finally:
        env.close()
    return out


def close_starts(seeds: list[int], max_gap_m: float = 22.0, max_front_speed: float = 7.8) -> list[int]:
    """The seeds whose racetrack route starts close behind a slow car (`racetrack_starts`): the expert brakes at
    once, a start that 1 of the 60 training routes of seeds 0-59 has and 5 of the 30 evaluation routes
    (docs/drive_model.md)."""
    return [seed for seed, start in zip(seeds, racetrack_starts(seeds))
            if start["gap_m"] < max_gap_m and start["front_speed"] < max_front_speed]


MERGE_RAMP_END_X = 230.0  # merge-v0's acceleration lane ends near x = 230 m; the route ends at x = 365


def expert_drives(scenario: str, seeds: list[int], expert: ExpertConfig | None = None, *,
                  run_seed: int | None = None) -> list[dict[str, Any]]:
    """The clean expert's drive of `scenario`'s route `episode = seed` (traffic seed `seed`; with `run_seed`,
    route `episode = seed` of that evaluation run), through `bluevla sim`'s episode loop without rendering (~2 s a
    route): per route, `rows` (one per decision: the ego's x and speed, the expert's commentary) and the outcome
    (`status`)."""
    from bluevla.clients.sim.episode import run_episode
    from bluevla.clients.sim.expert import Expert
    from bluevla.clients.sim.scenarios import env_config, get_scenario, make_env, route_id

    sc = get_scenario(scenario)
    out = []
    for seed in seeds:
        env = make_env(sc, env_config(sc, seed, (64, 128), duration_s=1e6))
        driver = Expert(expert or ExpertConfig())
        rows: list[dict[str, Any]] = []

        def infer(obs: dict, driver: Expert = driver, rows: list[dict[str, Any]] = rows) -> dict:
            ego = driver.env.vehicle
            reply = driver.infer(obs)
            rows.append({"x": float(ego.position[0]), "speed": float(ego.speed), "text": reply.get("text")})
            return reply

        try:
            ran = run_episode(env, sc, seed, seed=seed if run_seed is None else run_seed, mode="direct",
                              route_id=route_id(scenario, seed), infer=infer, camera_hw=(64, 128),
                              on_start=driver.begin, render=False)
        finally:
            env.close()
        out.append({"rows": rows, "status": ran.result.status})
    return out


def merge_drives(seeds: list[int], expert: ExpertConfig | None = None, *,
                 run_seed: int | None = None) -> list[dict[str, Any]]:
    """`expert_drives` of merge routes, summed up: decisions taken, the slowest speed past the ramp
    (x > MERGE_RAMP_END_X) and the outcome."""
    out = []
    for drive in expert_drives("merge", seeds, expert, run_seed=run_seed):
        past = [r["speed"] for r in drive["rows"] if r["x"] > MERGE_RAMP_END_X]
        out.append({"decisions": len(drive["rows"]), "status": drive["status"],
                    "min_speed_past_ramp": min(past) if past else None})
    return out


def is_slow_merge(drive: dict[str, Any], min_decisions: int = 84, max_speed: float = 15.5) -> bool:
    """Whether one of `merge_drives`' drives has the clean expert stuck behind a slower car past the ramp: it
    slows below `max_speed` there and needs `min_decisions` or more (the 17 s routes of docs/drive_model.md, where
    the model rear-ended that car)."""
    slowest = drive["min_speed_past_ramp"]
    return (drive["status"] == "Completed" and drive["decisions"] >= min_decisions and slowest is not None
            and slowest < max_speed)


def slow_merges(seeds: list[int], expert: ExpertConfig | None = None) -> list[int]:
    """The seeds whose merge route is a slow merge (`is_slow_merge`); 7 of the 60 training routes of seeds 0-59."""
    return [seed for seed, drive in zip(seeds, merge_drives(seeds, expert)) if is_slow_merge(drive)]


def shard_name(scenario: str, seed: int) -> str:
    """The file one collected route is written to (and looked for)."""
    return f"{scenario}_s{seed:03d}.npz"


def collect_job(scenario: str, seed: int, out_dir: str, camera_hw: tuple[int, int], noise: dict[str, Any],
                driver: str | None = None, camera_view: str = "world", expert: dict[str, Any] | None = None) -> dict:
    """Drive route `episode = seed` of `scenario` with traffic `seed`; write its shard; return a summary row.
    `driver`: a backbone (preset or directory) that drives while the expert labels (DAgger); None: the expert.
    `camera_view`: the frames' view (clients/sim/camera.py), the backbone's `camera_view`. `expert`: the labelling
    expert's ExpertConfig fields (None: its defaults)."""
    from bluevla.clients.sim.episode import run_episode
    from bluevla.clients.sim.expert import Expert
    from bluevla.clients.sim.scenarios import env_config, get_scenario, make_env, route_id

    if seed >= EVAL_SEED_FLOOR:
        raise ValueError(f"collect: training seed {seed} overlaps the evaluation seeds (>= {EVAL_SEED_FLOOR})")
    sc = get_scenario(scenario)
    episode = seed
    labeller = Expert(ExpertConfig(**(expert or {})))
    if driver is None:
        agent = PerturbedExpert(labeller, NoiseConfig(**noise),
                                np.random.default_rng([seed, SCENARIO_IDS.get(scenario, 99)]))
    else:
        agent = ModelDriven(labeller, _driving_policy(driver), camera_view)
    env = make_env(sc, env_config(sc, episode, camera_hw, duration_s=1e6, camera_view=camera_view))
    try:
        out = run_episode(env, sc, episode, seed=seed, mode="direct", route_id=route_id(scenario, episode),
                          infer=agent.infer, camera_hw=camera_hw, on_start=agent.begin, render=True,
                          camera_view=camera_view)
    finally:
        env.close()
    rows = agent.rows
    path = Path(out_dir) / shard_name(scenario, seed)
    np.savez_compressed(
        path, images=np.stack([r["image"] for r in rows]),
        speed=np.array([r["speed"] for r in rows], np.float32),
        target_points=np.stack([r["target_points"] for r in rows]),
        route=np.stack([r["route"] for r in rows]).astype(np.float32),
        speed_wps=np.stack([r["speed_wps"] for r in rows]).astype(np.float32),
        text=np.array([r["text"] for r in rows], dtype="<U96"),
        perturbed=np.array([r["perturbed"] for r in rows]), frame=np.array([r["frame"] for r in rows], np.int32),
        terms=np.stack([r["terms"] for r in rows]), scenario=np.array(scenario), seed=np.array(seed),
        status=np.array(out.result.status),
        camera_view=np.array(camera_view))
    return {"scenario": scenario, "seed": seed, "frames": len(rows), "status": out.result.status,
            "perturbed": int(sum(r["perturbed"] for r in rows)), "shard": path.name}


def weights_sha256(backbone: str | Path) -> str | None:
    """The sha256 of a backbone directory's model.safetensors (a preset name, or a folder without one: None): what a
    DAgger collection records of the weights that drove it."""
    from bluevla.models.gate import sha256_file

    path = Path(backbone) / "model.safetensors"
    return sha256_file(path) if path.is_file() else None


def collect(scenarios: list[str], seeds: list[int], out_dir: str | Path, camera_hw: tuple[int, int], *,
            workers: int = 1, noise: NoiseConfig | None = None, driver: str | None = None,
            progress: bool = True, camera_view: str = "world", expert: ExpertConfig | None = None) -> dict[str, Any]:
    """All (scenario, seed) jobs, `workers` processes at a time; writes `out_dir/collect.json` and returns it.
    `driver`: see `collect_job` (DAgger with a trained backbone at the wheel); `expert`: the labelling expert's
    ExpertConfig (None: its defaults, the latest rules)."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    noise_d = asdict(noise or NoiseConfig())
    expert_d = asdict(expert or ExpertConfig())
    jobs = [(s, seed) for seed in seeds for s in scenarios]
    rows: list[dict[str, Any]] = []
    bar = tqdm(total=len(jobs), unit="route", desc="collect", disable=not progress)
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(collect_job, s, seed, str(out_dir), tuple(camera_hw), noise_d, driver, camera_view,
                               expert_d)
                   for s, seed in jobs]
        for f in futures:
            rows.append(f.result())
            bar.update(1)
            bar.set_postfix(frames=sum(r["frames"] for r in rows), refresh=False)
    bar.close()
    by_scenario = {s: {"routes": sum(r["scenario"] == s for r in rows),
                       "frames": sum(r["frames"] for r in rows if r["scenario"] == s),
                       "completed": sum(r["scenario"] == s and r["status"] == "Completed" for r in rows)}
                   for s in scenarios}
    summary = {"camera_hw": list(camera_hw), "camera_view": camera_view, "seeds": [min(seeds), max(seeds)],
               "driver": driver or "expert", "driver_sha256": weights_sha256(driver) if driver else None,
               "noise": noise_d if driver is None else None, "expert": expert_d,
               "frames": sum(r["frames"] for r in rows), "scenarios": by_scenario, "jobs": rows}
    (out_dir / "collect.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def load_shards(data_dir: str | Path | list[str | Path], camera_view: str | None = None) -> dict[str, np.ndarray]:
    """All shards of a folder (or of several, in the order given) concatenated, each folder's sorted by name, so
    the order is fixed; `scenario` per row added. `camera_view`: refuse a shard rendered in another view (a shard
    from before views were recorded is `world`). The images (~220 kB a frame, 12 GB for the fine-tune's 56k) are
    written once into one array sized by a first pass, so loading peaks at their size, not twice it."""
    dirs = data_dir if isinstance(data_dir, list) else [data_dir]
    paths = [p for d in dirs for p in sorted(Path(d).glob("*.npz"))]
    if not paths:
        raise FileNotFoundError(f"{', '.join(map(str, dirs))}: no .npz shards "
                                "(run `bluevla train-backbone collect` first)")
    sizes = []
    for path in paths:  # first pass: views and row counts (reads the small arrays only)
        with np.load(path, allow_pickle=False) as z:
            view = str(z["camera_view"]) if "camera_view" in z.files else "world"
            if camera_view is not None and view != camera_view:
                raise ValueError(f"{path}: frames rendered in the {view!r} camera view, the backbone expects "
                                 f"{camera_view!r}: collect them again with this backbone")
            sizes.append(len(z["speed"]))
    images: np.ndarray | None = None
    arrays: dict[str, list[np.ndarray]] = {}
    start = 0
    for path, n in zip(paths, sizes):
        with np.load(path, allow_pickle=False) as z:
            shard_images = z["images"]
            if images is None:
                images = np.empty((sum(sizes), *shard_images.shape[1:]), shard_images.dtype)
            images[start:start + n] = shard_images
            start += n
            for key in ("speed", "target_points", "route", "speed_wps", "text", "perturbed", "frame"):
                arrays.setdefault(key, []).append(z[key])
            terms = z["terms"] if "terms" in z.files else np.full((n, len(TERMS)), np.nan, np.float32)
            arrays.setdefault("terms", []).append(terms)
            arrays.setdefault("scenario", []).append(np.full(n, str(z["scenario"]), dtype="<U16"))
            arrays.setdefault("seed", []).append(np.full(n, int(z["seed"]), dtype=np.int32))
    return {"images": images, **{k: np.concatenate(v) for k, v in arrays.items()}}
