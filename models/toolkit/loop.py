"""`bluevla loop`: BLUE's whole workflow from one command, resumable, into one output folder.

1. collect: one `bluevla serve --record` of the backbone; every route × collection seed × {language, direct}
   driven through it with feature recording; on the same server the always-language and always-direct
   evaluation runs (held-out seeds, nothing recorded).
2. labels: the collection's outcomes and features → `OUT/labels/manifest.json` → language impact, route and frame
   labels (`loop_labels`).
3. train: the gate MLP with the paper's recipe on those labels, exported to `OUT/gate/learned.onnx` (θ given by
   --threshold). Labels of one class only are refused by the trainer; the loop reports that and goes on.
4. evaluate, each configuration on its own server: the learned gate; random at the learned gate's closed-loop
   ratio; speed / acceleration / steering gates at thresholds swept over the collection's frames; then the
   complexity gate and the route-level oracle composed from the always-mode runs (`loop_baselines`).
5. report: report.json, report.md, report.png (`loop_report`).

Seeds: collection `first_seed … first_seed + seeds − 1`, evaluation the next `eval_seeds`; all ≥ 1000, the
backbone's training data uses seeds below. Every episode is a folder of its own (`loop_runs`); a second run
with the same --out skips what is complete and re-derives labels, gate and report from the files.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from bluevla.clients.protocol import DEFAULT_THRESHOLD
from bluevla.models.gate_baselines import KINEMATIC_KINDS
from bluevla.models.toolkit.loop_runs import Episode, ServeProcess, drive, is_complete, read_stats, serve_args

MIN_SEED = 1000  # the drive backbone's training data (train-backbone collect) uses seeds below
MODES = ("language", "direct")
STATE = "loop.json"
RULES = {"speed": "speed ≥ {t:.3g} m/s", "acceleration": "‖accel‖ ≥ {t:.3g} m/s²", "steering": "|steer| ≥ {t:.3g}"}


@dataclass(frozen=True)
class LoopConfig:
    out: Path  # the loop's folder: every episode, label, gate and report lives under it
    backbone: str = "drive"  # served by every server of the loop
    scenarios: tuple[str, ...] = ("highway",)
    routes: int = 4  # episode indices 0 … routes − 1 of each scenario
    seeds: int = 2  # collection seeds
    eval_seeds: int = 2  # held-out evaluation seeds, after the collection seeds
    first_seed: int = MIN_SEED
    max_steps: int | None = None  # agent steps per route at most; None: the route's time limit
    threshold: float = DEFAULT_THRESHOLD  # θ of the learned gate
    tau: float = 0.10  # route label margin
    sweep_ratios: tuple[float, ...] = (0.1, 0.25, 0.5)  # activation ratios the kinematic thresholds aim at
    sweep_kinds: tuple[str, ...] = KINEMATIC_KINDS  # the kinematic gates swept (one server per threshold each)
    epochs: int = 100  # gate training
    device: str | None = None  # the servers' --device
    timeout_s: float = 120.0  # per reply
    ready_timeout_s: float = 600.0  # per server start
    clients: int = 1  # simulator clients driving collection episodes at once (results do not depend on it)
    learned_ratios: tuple[float, ...] = ()  # extra learned-gate rows: θ giving these ratios on the collection

    def __post_init__(self) -> None:
        from bluevla.clients.sim.scenarios import SCENARIOS

        unknown = [name for name in self.scenarios if name not in SCENARIOS]
        if unknown or not self.scenarios:
            raise ValueError(f"--scenarios: unknown scenario {unknown[0]!r}; choose from {', '.join(SCENARIOS)}"
                             if unknown else "--scenarios: give at least one")
        for name in ("routes", "seeds", "eval_seeds", "epochs", "clients"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(self, name)}")
        if self.first_seed < MIN_SEED:
            raise ValueError(f"--first-seed: must be >= {MIN_SEED} (the backbone's training data uses the seeds "
                             f"below), got {self.first_seed}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"--max-steps: must be >= 1, got {self.max_steps}")
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"--threshold: must be in [0, 1], got {self.threshold}")
        if not self.sweep_ratios or not all(0.0 < r <= 1.0 for r in self.sweep_ratios):
            raise ValueError(f"--sweep-ratios: ratios in (0, 1], got {self.sweep_ratios}")
        unknown = [k for k in self.sweep_kinds if k not in KINEMATIC_KINDS]
        if unknown:
            raise ValueError(f"--sweep-kinds: unknown kind {unknown[0]!r}; choose from {', '.join(KINEMATIC_KINDS)}")
        if not all(0.0 < r <= 1.0 for r in self.learned_ratios):
            raise ValueError(f"--learned-ratios: ratios in (0, 1], got {self.learned_ratios}")

    @property
    def collection_seeds(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))

    @property
    def evaluation_seeds(self) -> list[int]:
        start = self.first_seed + self.seeds
        return list(range(start, start + self.eval_seeds))

    def identity(self) -> dict[str, Any]:
        """What the results depend on: a folder started with other values is not resumed."""
        keys = ("backbone", "scenarios", "routes", "first_seed", "max_steps", "threshold", "tau", "sweep_ratios",
                "epochs")
        values = {k: getattr(self, k) for k in keys}
        values.update(scenarios=list(self.scenarios), sweep_ratios=list(self.sweep_ratios),
                      collection_seeds=self.collection_seeds, evaluation_seeds=self.evaluation_seeds)
        return values


def check_resume(cfg: LoopConfig) -> None:
    """Write OUT/loop.json on the first run; refuse an --out started with other settings, naming them. More
    evaluation seeds than before (--eval-seeds raised: the old ones a prefix of the new) are accepted: the
    collection, labels and gate stay, and every row is then measured over the longer list of seeds."""
    from bluevla.clients.sim.results import write_json

    path = Path(cfg.out) / STATE
    mine = cfg.identity()
    if path.is_file():
        state = json.loads(path.read_text())
        theirs = state.get("identity", {})
        differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        old_eval, new_eval = theirs.get("evaluation_seeds") or [], mine["evaluation_seeds"]
        if differ == ["evaluation_seeds"] and new_eval[:len(old_eval)] == old_eval:
            write_json(path, {**state, "identity": mine})  # more held-out seeds: the evaluation grows
            return
        if differ:
            raise ValueError(f"--out {cfg.out}: started with other settings ({', '.join(differ)}: "
                             + "; ".join(f"{k} {theirs.get(k)!r} there, {mine.get(k)!r} now" for k in differ)
                             + "); resume with the same settings (or more --eval-seeds) or use another --out")
        return
    write_json(path, {"identity": mine})


@dataclass
class Progress:
    """One bar over every episode of the loop; messages printed above it."""

    enabled: bool
    bar: Any = None
    started: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)  # collection clients step it from threads

    def __enter__(self) -> Progress:
        from tqdm import tqdm

        self.bar = tqdm(total=0, unit="route", desc="loop", disable=not self.enabled, file=sys.stderr)
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()

    def add(self, episodes: int) -> None:
        self.bar.total += episodes
        self.bar.refresh()

    def step(self, what: str) -> None:
        with self.lock:
            self.bar.set_description(what)
            self.bar.update(1)

    def say(self, message: str) -> None:
        stamp = f"[{time.monotonic() - self.started:6.0f} s] "
        if self.enabled:
            self.bar.write(stamp + message, file=sys.stderr)
        else:
            print(stamp + message, file=sys.stderr)


def episodes_of(cfg: LoopConfig, phase: str, configs: tuple[str, ...], seeds: list[int]) -> list[Episode]:
    """Every scenario × route × seed × configuration, route by route."""
    return [Episode(phase, config, sc, seed, r) for sc in cfg.scenarios for r in range(cfg.routes) for seed in seeds
            for config in configs]


def drive_all(cfg: LoopConfig, progress: Progress, name: str, extra: list[str],
              work: list[tuple[Episode, str, bool]], servers: list[dict[str, Any]], *,
              pending: set[Episode] | None = None) -> None:
    """Drive (episode, mode, record) items not yet complete through one server started for them (none is started
    when nothing is pending); the server is stopped by PID afterwards, whatever happens. Recorded items (the
    collection) go `cfg.clients` at a time, each a `bluevla sim` process of its own, so the batched engine serves
    them together; the others one at a time, so that their latencies compare with every gate's evaluation."""
    out = Path(cfg.out)
    waiting = pending if pending is not None else {e for e, _, _ in work if not is_complete(e.folder(out))}
    todo = [item for item in work if item[0] in waiting]
    for _ in range(len(work) - len(todo)):
        progress.step(f"{name} (done before)")
    if not todo:
        return
    features = out / "collect" / "features"
    log = out / "servers" / f"{name}.log"
    progress.say(f"{name}: starting bluevla serve {' '.join(extra)} ({len(todo)} routes to drive)")
    with ServeProcess(serve_args(cfg.backbone, device=cfg.device, extra=extra), log,
                      ready_timeout_s=cfg.ready_timeout_s) as server:
        progress.say(f"{name}: ready on {server.url} after {server.ready_s:.1f} s")
        servers.append({"config": name, "args": extra, "ready_s": server.ready_s, "log": str(log.relative_to(out))})

        def one(item: tuple[Episode, str, bool], in_process: bool = True) -> None:
            episode, mode, record = item
            try:
                drive(episode, out, server.url, mode=mode, max_steps=cfg.max_steps, record=record,
                      features=features, timeout_s=cfg.timeout_s, in_process=in_process)
            except RuntimeError as exc:
                state = "running" if server.alive() else "exited"
                raise RuntimeError(f"{exc}; the server has {state}, its log: {log}\n{server.log_tail()}") from None
            progress.step(f"{name} {episode.scenario} s{episode.seed} r{episode.route}")

        together = [item for item in todo if item[2]] if cfg.clients > 1 else []
        if together:
            with ThreadPoolExecutor(max_workers=cfg.clients) as pool:  # threads only wait on sim processes
                futures = [pool.submit(one, item, False) for item in together]
                try:
                    for future in as_completed(futures):
                        future.result()
                finally:  # the first failure: nothing new starts, the running ones finish
                    for future in futures:
                        future.cancel()
        for item in todo:
            if item not in together:
                one(item)


def collect(cfg: LoopConfig, progress: Progress, servers: list[dict[str, Any]]) -> list[Episode]:
    """Phase 1: collection episodes (recorded) and the always-mode evaluation episodes on one server."""
    from bluevla.models.features import read_features
    from bluevla.models.toolkit.loop_labels import recorded_frames

    out = Path(cfg.out)
    features = out / "collect" / "features"
    episodes = episodes_of(cfg, "collect", MODES, cfg.collection_seeds)
    always = episodes_of(cfg, "eval", MODES, cfg.evaluation_seeds)
    table = read_features(features) if features.is_dir() else None
    pending = set()
    for e in episodes:  # complete, and its frames recorded (a hard crash can lose the recorder's buffer)
        folder = e.folder(out)
        if not is_complete(folder) or table is None or recorded_frames(table, e, folder) < read_stats(folder).frames:
            pending.add(e)
    pending |= {e for e in always if not is_complete(e.folder(out))}
    work = [(e, e.config, True) for e in episodes] + [(e, e.config, False) for e in always]
    progress.add(len(work))
    drive_all(cfg, progress, "collect", ["--record", str(features), "--record-mode", "opt-in"], work, servers,
              pending=pending)
    return episodes


def train(cfg: LoopConfig, frames: Any, labels: dict[str, Any]) -> dict[str, Any]:
    """Phase 3: train and export the learned gate, or say why not. A gate already trained on the same labels and
    inputs is kept."""
    from bluevla.models.toolkit.gate_export import export_gate
    from bluevla.models.toolkit.gate_train import TrainConfig, TrainingData, train_gate

    gate = Path(cfg.out) / "gate" / "learned.onnx"
    meta_path = gate.with_suffix(".json")
    digest = {k: labels[k] for k in ("labels_sha256", "hidden_sha256")}
    rel = str(gate.relative_to(cfg.out))
    if gate.is_file() and meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        if meta.get("source", {}).get("labels") == digest and meta.get("threshold") == cfg.threshold:
            return {"status": "trained", "gate": rel, "sha256": meta["sha256"], "threshold": cfg.threshold,
                    "frames": meta["source"]["frames"], "train_metrics": meta["source"]["train_metrics"],
                    "reused": True}
    gate.unlink(missing_ok=True)
    meta_path.unlink(missing_ok=True)
    config = TrainConfig(epochs=cfg.epochs, seed=0)
    try:
        data = TrainingData(frames.hidden, frames.label, frames.route_id)
        result, threshold = train_gate(data, config, threshold=cfg.threshold, progress=False)
    except ValueError as exc:  # no frames, or one class only: the trainer's own words
        return {"status": "not trained", "reason": str(exc), "frames": len(frames),
                "positive_frames": int((frames.label >= 0.5).sum())}
    source = {"type": "trained", "by": "bluevla loop", "manifest": "labels/manifest.json", "labels": digest,
              "frames": len(frames), "config": asdict(config), "train_metrics": result.train_metrics}
    meta = export_gate(result.module, gate, threshold=threshold, source=source, check_inputs=frames.hidden[:4096])
    return {"status": "trained", "gate": rel, "sha256": meta["sha256"], "threshold": threshold,
            "frames": len(frames), "train_metrics": result.train_metrics, "reused": False}


def learned_thresholds(cfg: LoopConfig, training: dict[str, Any]) -> list[tuple[float, float]]:
    """(target ratio, θ) for each of `cfg.learned_ratios`: the learned gate's θ that gives that language ratio on
    the collection's recorded frames (`gate_calibrate.threshold_for_ratio`)."""
    from bluevla.models.features import read_features
    from bluevla.models.gate import load_onnx_gate
    from bluevla.models.toolkit.gate_calibrate import threshold_for_ratio

    if not cfg.learned_ratios:
        return []
    probs = load_onnx_gate(Path(cfg.out) / training["gate"]).probabilities(
        read_features(Path(cfg.out) / "labels" / "features").hidden)
    return [(r, float(threshold_for_ratio(probs, r))) for r in cfg.learned_ratios]


def label_sensitivity(cfg: LoopConfig, manifest: Path, training: dict[str, Any],
                      labels: dict[str, Any]) -> dict[str, Any] | None:
    """Phase 3b: the learned gate against gates trained on one-parameter variants of the frame labels
    (`label_sensitivity`), written to OUT/labels/sensitivity.{json,md}; None when no gate was learnt. Like the
    gate, a measurement made on the same labels and inputs with the same recipe is kept (a resumed run does not
    train the 14 variants again)."""
    from bluevla.clients.sim.results import write_json
    from bluevla.models.toolkit.gate_train import TrainConfig
    from bluevla.models.toolkit.label_sensitivity import markdown, sensitivity
    from bluevla.models.toolkit.labels import LabelConfig

    if training["status"] != "trained":
        return None
    path = Path(cfg.out) / "labels" / "sensitivity.json"
    made_from = {"labels_sha256": labels["labels_sha256"], "hidden_sha256": labels["hidden_sha256"],
                 "tau": cfg.tau, "epochs": cfg.epochs, "threshold": cfg.threshold}
    if path.is_file():
        kept = json.loads(path.read_text())
        if kept.get("made_from") == made_from:
            return kept
    report = sensitivity(manifest, base=LabelConfig(tau=cfg.tau), train_config=TrainConfig(epochs=cfg.epochs, seed=0),
                         threshold=cfg.threshold)
    report["made_from"] = made_from
    write_json(path, report)
    path.with_suffix(".md").write_text(markdown(report))
    return report


def _stats(cfg: LoopConfig, config: str) -> list[Any]:
    return [read_stats(e.folder(cfg.out)) for e in episodes_of(cfg, "eval", (config,), cfg.evaluation_seeds)]


def _ratio(stats: list[Any]) -> float:
    frames = sum(s.frames for s in stats)
    return sum(s.language_frames for s in stats) / frames if frames else 0.0


def complexity_scores(cfg: LoopConfig) -> dict[str, Any]:
    """The composite complexity score of every collection and evaluation episode, standardised over the collection
    episodes (`loop_baselines`); the parts are cached in OUT/complexity.json."""
    from bluevla.clients.sim.results import write_json
    from bluevla.clients.sim.scenarios import route_id
    from bluevla.models.toolkit.loop_baselines import (
        COMPLEXITY_PARTS,
        COMPLEXITY_RADIUS_M,
        ComplexityParts,
        complexity_parts,
        composite_scores,
    )

    path = Path(cfg.out) / "complexity.json"
    cached = json.loads(path.read_text()).get("parts", {}) if path.is_file() else {}  # an older file: recomputed
    parts: dict[tuple[str, int], ComplexityParts] = {}
    phases: dict[str, list[tuple[str, int]]] = {}
    for phase, seeds in (("collection", cfg.collection_seeds), ("evaluation", cfg.evaluation_seeds)):
        phases[phase] = []
        for e in episodes_of(cfg, phase, ("",), seeds):
            rid = route_id(e.scenario, e.route)
            key = f"{rid}|{e.seed}"
            if key not in cached:
                cached[key] = asdict(complexity_parts(e.scenario, e.route, e.seed))
            parts[(rid, e.seed)] = ComplexityParts(**cached[key])
            phases[phase].append((rid, e.seed))
    scores = composite_scores(parts, phases["collection"])
    write_json(path, {"score": "sum of the parts' z-scores over the collection episodes",
                      "parts_names": list(COMPLEXITY_PARTS), "radius_m": COMPLEXITY_RADIUS_M, "parts": cached,
                      "scores": {f"{rid}|{seed}": v for (rid, seed), v in scores.items()}})
    return {phase: {k: scores[k] for k in keys} for phase, keys in phases.items()}


def evaluate(cfg: LoopConfig, progress: Progress, training: dict[str, Any], sweep: dict[str, list[dict]],
             servers: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Phase 4: every gate on the evaluation seeds; returns the report's rows."""
    from bluevla.models.gate_baselines import DEFAULT_RANDOM_RATE
    from bluevla.models.toolkit.loop_baselines import (
        COMPLEXITY_RADIUS_M,
        complexity_episodes,
        complexity_threshold,
        oracle_episodes,
    )
    from bluevla.models.toolkit.loop_report import row

    seeds = cfg.evaluation_seeds
    n_sweep = sum(len(v) for v in sweep.values())
    n_learned = (1 + len(cfg.learned_ratios)) if training["status"] == "trained" else 0  # each with a random row
    progress.add(len(episodes_of(cfg, "eval", ("",), seeds)) * (n_sweep + max(n_learned, 1) + n_learned))

    def gate_runs(name: str, extra: list[str]) -> list[Any]:
        work = [(e, "gate", False) for e in episodes_of(cfg, "eval", (name,), seeds)]
        drive_all(cfg, progress, name, extra, work, servers)
        return _stats(cfg, name)

    rows_by_kind: dict[str, list[dict[str, Any]]] = {}
    learned_ratio = None
    if training["status"] == "trained":
        # named by the gate's hash: a gate trained on other labels is never credited with an older gate's runs
        learned = gate_runs(f"learned_{training['sha256'][:12]}", ["--gate", str(Path(cfg.out) / training["gate"]),
                                        "--threshold", repr(training["threshold"])])
        learned_ratio = _ratio(learned)
        rows_by_kind["mlp"] = [row(f"learned (θ = {training['threshold']:g})", "mlp", learned,
                                   threshold=training["threshold"])]
    else:
        rows_by_kind["mlp"] = [row("learned", "mlp", [], note=f"not trained: {training['reason']}")]
    rate = learned_ratio if learned_ratio is not None else DEFAULT_RANDOM_RATE
    why = "the learned gate's closed-loop ratio" if learned_ratio is not None else \
        f"no learned gate: BLUE's {DEFAULT_RANDOM_RATE}"

    def random_row(rate: float, why: str, paired: str | None) -> dict[str, Any]:
        runs = gate_runs(f"random_{rate:.4f}", ["--gate-kind", "random", "--threshold", repr(1.0 - rate),
                                                 "--seed", "0"])
        return {**row(f"random (rate {rate:.3f})", "random", runs, threshold=rate, note=f"rate = {why}"),
                "paired_with": paired}

    rows_by_kind["random"] = [random_row(rate, why, rows_by_kind["mlp"][0]["gate"] if learned_ratio is not None
                                         else None)]
    if training["status"] == "trained":
        for target, threshold in learned_thresholds(cfg, training):  # a serving convenience beside the method's θ
            name = f"learned_{training['sha256'][:12]}_t{threshold:.6g}"
            runs = gate_runs(name, ["--gate", str(Path(cfg.out) / training["gate"]), "--threshold", repr(threshold)])
            gate = f"learned (θ = {threshold:.3g}: ratio {target:g} of the collection's frames)"
            rows_by_kind["mlp"].append(row(gate, "mlp", runs, threshold=threshold,
                                           note="θ calibrated to a ratio (a serving convenience, not the method)"))
            rows_by_kind["random"].append(random_row(_ratio(runs), "that learned row's closed-loop ratio", gate))
    for kind in KINEMATIC_KINDS:
        if kind not in sweep:
            rows_by_kind[kind] = [row(kind, kind, [], note="not swept (--sweep-kinds)")]
            continue
        entries = sweep[kind]
        rows_by_kind[kind] = []
        for entry in entries:
            t = entry["threshold"]
            name = f"{kind}_{t:.6g}"
            runs = gate_runs(name, ["--gate-kind", kind, "--threshold", repr(t)])
            rows_by_kind[kind].append(row(RULES[kind].format(t=t), kind, runs, threshold=t,
                                          note=f"language on {entry['ratio']:.3f} of the collection's frames "
                                               f"(aimed at {entry['target_ratio']:g})"))
        if not entries:
            rows_by_kind[kind].append(row(kind, kind, [], note="no recorded frames to sweep on"))

    language, direct = _stats(cfg, "language"), _stats(cfg, "direct")
    scores = complexity_scores(cfg)
    target = learned_ratio if learned_ratio is not None else DEFAULT_RANDOM_RATE
    c_threshold = complexity_threshold(list(scores["collection"].values()), target)
    composed = complexity_episodes(language, direct, scores["evaluation"], c_threshold)
    complexity = row(f"complexity ≥ {c_threshold:.2f}", "complexity", composed, threshold=c_threshold,
                     composed=True,
                     note=f"composite of sub-scenarios, weather, traffic within {COMPLEXITY_RADIUS_M:g} m and "
                          f"opposing traffic at the start (z-scores summed); threshold aimed at {target:.3f} of the "
                          f"collection's episodes ({why}); composed from the always-mode runs")
    oracle_runs, chosen = oracle_episodes(language, direct)
    oracle = row("route oracle", "oracle", oracle_runs, composed=True,
                 note=f"language on {sum(m == 'language' for m in chosen.values())} of {len(chosen)} routes; "
                      "composed from the always-mode runs")
    return [row("always language", "language", language), row("always direct", "direct", direct),
            *rows_by_kind["random"], *rows_by_kind["speed"], *rows_by_kind["acceleration"],
            *rows_by_kind["steering"], complexity, oracle, *rows_by_kind["mlp"]]


def _add_run(out: Path, wall_s: float) -> tuple[float, int]:
    """Append this run's wall time to OUT/loop.json; (the folder's total over its recorded runs, their count)."""
    from bluevla.clients.sim.results import write_json

    path = out / STATE
    state = json.loads(path.read_text())
    state["runs"] = [*state.get("runs", []), {"finished": time.time(), "wall_s": wall_s}]
    write_json(path, state)
    return sum(r["wall_s"] for r in state["runs"]), len(state["runs"])


def run_loop(cfg: LoopConfig, *, progress: bool = True) -> dict[str, Any]:
    """The whole loop (module docstring); returns the report, also written to OUT/report.{json,md,png}."""
    from bluevla.clients.sim.results import write_json
    from bluevla.models.features import read_features
    from bluevla.models.toolkit.impact import analyze_impact
    from bluevla.models.toolkit.loop_baselines import sweep_thresholds
    from bluevla.models.toolkit.loop_labels import label_collection, write_label_inputs
    from bluevla.models.toolkit.loop_report import write_report

    started = time.monotonic()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    check_resume(cfg)
    servers: list[dict[str, Any]] = []
    with Progress(progress) as bar:
        episodes = collect(cfg, bar, servers)
        bar.say("labels: outcomes and features → labels/manifest.json → impact, route and frame labels")
        manifest = write_label_inputs([(e, e.folder(out)) for e in episodes], out / "collect" / "features",
                                      out / "labels")
        impact = analyze_impact(manifest, margin=cfg.tau)
        write_json(out / "labels" / "impact.json", impact)
        frames, labels = label_collection(manifest, cfg.tau)
        bar.say(f"labels: {labels['n_rows']} rows, {labels['positive_rows']} positive; "
                f"sha256 {labels['labels_sha256'][:16]}")
        training = train(cfg, frames, labels)
        bar.say("train: " + (f"{training['gate']} ({training['frames']} rows)" if training["status"] == "trained"
                             else f"not trained: {training['reason']}"))
        sens = label_sensitivity(cfg, manifest, training, labels)
        if sens is not None:
            bar.say(f"labels: sensitivity of the learned gate over {len(sens['rows']) - 1} label variants → "
                    "labels/sensitivity.md")
        sweep = sweep_thresholds(read_features(out / "labels" / "features").columns, cfg.sweep_ratios,
                                 cfg.sweep_kinds)
        rows = evaluate(cfg, bar, training, sweep, servers)
    report = {
        "format": "bluevla.loop_report/1",
        "config": {**cfg.identity(), "out": str(out), "device": cfg.device},
        "seeds": {"collection": cfg.collection_seeds, "evaluation": cfg.evaluation_seeds},
        "rows": rows,
        "labels": {k: v for k, v in labels.items() if k not in ("critical_cells",)},
        "impact": impact["summary"],
        "training": training,
        "sensitivity": sens,
        "sweep": sweep,
        "servers": servers,
        "wall_s": time.monotonic() - started,
    }
    report["wall_s_total"], report["runs_of_folder"] = _add_run(out, report["wall_s"])
    write_report(report, out)
    return report


__all__ = ["LoopConfig", "MIN_SEED", "run_loop"]
