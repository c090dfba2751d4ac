"""Gate training labels from closed-loop outcomes and recorded features (BLUE, no human labels).

1. Route label y_r = 1 if mean over seeds of (SR_lang − SR_direct) > τ (0.10), else 0; Δ is the language-impact
   analysis's (`bluevla.models.toolkit.impact.success_rate_delta`), compared exactly.
   A route without records in both modes gets no label and none of its frames are used.
2. Frame label = y_r inside the route's critical regions (`bluevla.models.toolkit.label_regions`), 0 outside.
   A route with y_r = 1
   and no critical cell (no cross-mode difference to locate) contributes route-granularity rows only.
3. Temporal redundancy cleaning per (run, route), frames in `frame` order: consecutive frames whose hidden states
   have cosine similarity >= 0.99 form a segment of length L; max(2, ⌈L^α⌉) evenly spaced frames of it are kept
   (α = 0.5; a segment of one frame keeps it).
4. Both granularities are mixed: every kept frame appears once with its route label and once with its frame label.

Features: frames of runs (any mode) that have a `features` folder. When several runs share one folder, a run takes
the rows whose `seed` and `mode` columns match it; a folder of one run gives it all its rows. Frames are matched to
routes by route key (`bluevla.models.toolkit.outcomes.route_key`), so `RouteScenario_4937_rep0` and `4937` are the
same route.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from bluevla.models.toolkit.impact import success_rate_delta
from bluevla.models.toolkit.label_regions import CHANNELS, Track, find_critical_regions
from bluevla.models.toolkit.outcomes import RouteOutcome, load_manifest, load_results, route_key

GRANULARITIES: tuple[str, ...] = ("route", "frame")


@dataclass(frozen=True)
class LabelConfig:
    tau: float = 0.10  # route label: mean (SR_lang − SR_direct) must exceed this
    cell_size_m: float = 5.0  # grid cell edge, metres (about a car length)
    max_cells_per_axis: int = 400  # longer routes get proportionally coarser cells
    weight_speed: float = 1.0  # channel weights of the critical-region score
    weight_acceleration: float = 0.5
    weight_heading: float = 0.5
    weight_spread: float = 1.0
    weight_infraction: float = 1.0
    infraction_sigma_m: float = 5.0  # Gaussian kernel std around each infraction location, metres
    region_threshold: float = 0.25  # score in [0, 1]; one weight-1 channel at its maximum reaches 0.25
    max_regions: int = 3  # connected regions kept per route, by peak score
    dilate_cells: int = 1  # grow kept regions by this many cells (frames approaching the spot count)
    cleaning_threshold: float = 0.99  # cosine similarity joining consecutive frames into a segment
    cleaning_alpha: float = 0.5  # a segment of L frames keeps max(2, ceil(L ** alpha))
    granularities: tuple[str, ...] = GRANULARITIES  # which label kinds to emit (mixed by default)

    def __post_init__(self) -> None:
        for name in ("cell_size_m", "infraction_sigma_m", "region_threshold", "cleaning_threshold"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if min(self.channel_weights.values()) < 0 or sum(self.channel_weights.values()) <= 0:
            raise ValueError(f"weights: must be >= 0 with a positive sum, got {self.channel_weights}")
        if self.max_cells_per_axis < 2 or self.max_regions < 1 or self.dilate_cells < 0:
            raise ValueError("max_cells_per_axis >= 2, max_regions >= 1 and dilate_cells >= 0 are required")
        if not 0 < self.cleaning_alpha <= 1:
            raise ValueError(f"cleaning_alpha: must be in (0, 1], got {self.cleaning_alpha}")
        if not self.granularities or set(self.granularities) - set(GRANULARITIES):
            raise ValueError(f"granularities: a non-empty subset of {GRANULARITIES}, got {self.granularities}")

    @property
    def channel_weights(self) -> dict[str, float]:
        return {name: float(getattr(self, f"weight_{name}")) for name in CHANNELS}


@dataclass(frozen=True)
class LabeledFrames:
    hidden: np.ndarray  # (N, d) float32 gate inputs
    label: np.ndarray  # (N,) float32 in {0, 1}
    route_id: np.ndarray  # (N,) str route keys (for route-disjoint splits)
    granularity: np.ndarray  # (N,) str "route" | "frame"

    def __len__(self) -> int:
        return int(self.label.shape[0])


@dataclass(frozen=True)
class LabelReport:
    route_labels: dict[str, dict[str, Any]]  # route key → {"label", "delta", "n_language", "n_direct"}
    unlabeled_routes: dict[str, str]  # route key → why it has no label
    critical_cells: dict[str, int] = field(default_factory=dict)  # route key → critical cells after dilation
    frames_recorded: int = 0  # frames of labelled routes before cleaning
    frames_kept: int = 0  # after cleaning
    frames_unmatched: int = 0  # recorded frames whose route has no label
    rows: dict[str, int] = field(default_factory=dict)  # granularity → rows emitted


@dataclass(frozen=True)
class RunData:
    """One run's outcomes and (optionally) its recorded features, as `label_runs` consumes them."""

    mode: str  # language | direct | gate
    seed: int
    outcomes: tuple[RouteOutcome, ...]
    features: Any = None  # bluevla.models.features.FeatureTable (only .hidden and .columns are used) or None


def route_labels(runs: list[RunData], tau: float) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """y_r per route key from the language- and direct-mode records (see the module docstring)."""
    samples: dict[str, dict[str, list[bool]]] = defaultdict(lambda: {"language": [], "direct": []})
    for run in runs:
        for record in run.outcomes:
            entry = samples[record.route_key]
            if run.mode in entry:
                entry[run.mode].append(record.success)
    labels, unlabeled = {}, {}
    threshold = Fraction(str(tau))
    for key, entry in samples.items():
        lang, direct = entry["language"], entry["direct"]
        if not lang or not direct:
            unlabeled[key] = "no language-mode record" if not lang else "no direct-mode record"
            continue
        delta = success_rate_delta(sum(lang), len(lang), sum(direct), len(direct))
        labels[key] = {"label": int(delta > threshold), "delta": float(delta),
                       "n_language": len(lang), "n_direct": len(direct)}
    return labels, unlabeled


def clean_redundant(hidden: np.ndarray, threshold: float = 0.99, alpha: float = 0.5) -> np.ndarray:
    """Indices (ascending) of the frames kept from one ordered sequence of hidden states (T, d)."""
    hidden = np.asarray(hidden, dtype=np.float64)
    count = hidden.shape[0]
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    norms = np.linalg.norm(hidden, axis=1)
    dots = np.einsum("td,td->t", hidden[:-1], hidden[1:])
    similarity = dots / np.maximum(norms[:-1] * norms[1:], 1e-12)  # (T-1,) consecutive cosine
    breaks = np.flatnonzero(similarity < threshold) + 1
    kept = []
    for start, stop in zip(np.r_[0, breaks], np.r_[breaks, count]):
        length = int(stop - start)
        keep = length if length < 2 else min(length, max(2, math.ceil(length**alpha)))
        kept.append(start + np.unique(np.round(np.linspace(0, length - 1, keep)).astype(np.int64)))
    return np.concatenate(kept)


def _rows_of_run(run: RunData) -> dict[str, np.ndarray]:
    """Route key → row indices into run.features, ordered by frame."""
    columns = run.features.columns
    keys = np.asarray([route_key(r) for r in columns["route_id"]])
    order = np.argsort(np.asarray(columns["frame"]), kind="stable")
    return {key: order[keys[order] == key] for key in np.unique(keys)}


def label_runs(runs: list[RunData], cfg: LabelConfig = LabelConfig()) -> tuple[LabeledFrames, LabelReport]:
    """Labelled, cleaned gate-training rows from runs with outcomes and features."""
    labels, unlabeled = route_labels(runs, cfg.tau)
    per_route: dict[str, list[tuple[RunData, np.ndarray]]] = defaultdict(list)
    unmatched = 0
    for run in runs:
        if run.features is None or len(run.features.hidden) == 0:
            continue
        for key, rows in _rows_of_run(run).items():
            if key in labels:
                per_route[key].append((run, rows))
            else:
                unmatched += len(rows)
    infractions: dict[str, dict[str, list[np.ndarray]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        for record in run.outcomes:
            xy = np.array([(loc.x, loc.y) for loc in record.infraction_locations], dtype=np.float64).reshape(-1, 2)
            infractions[record.route_key][run.mode].append(xy)

    hidden, label, route, granularity = [], [], [], []
    critical_cells, recorded, kept_total = {}, 0, 0
    for key in sorted(per_route):
        y_r = float(labels[key]["label"])
        tracks = [
            Track(run.mode, *(np.asarray(run.features.columns[c], dtype=np.float64)[rows]
                              for c in ("x", "y", "yaw", "speed", "acceleration")))
            for run, rows in per_route[key]
        ]
        regions = find_critical_regions(tracks, infractions[key], cfg)
        critical_cells[key] = int(regions.mask.sum())
        for run, rows in per_route[key]:
            recorded += len(rows)
            kept = rows[clean_redundant(run.features.hidden[rows], cfg.cleaning_threshold, cfg.cleaning_alpha)]
            kept_total += len(kept)
            frame_label = y_r * regions.contains(run.features.columns["x"][kept], run.features.columns["y"][kept])
            emit = {"route": np.full(len(kept), y_r), "frame": frame_label}
            for kind in cfg.granularities:
                if kind == "frame" and y_r == 1.0 and critical_cells[key] == 0:
                    continue  # nothing located: a frame label would wrongly call every frame 0
                hidden.append(run.features.hidden[kept])
                label.append(emit[kind])
                route.append(np.full(len(kept), key, dtype=object))
                granularity.append(np.full(len(kept), kind, dtype=object))
    dim = next((run.features.hidden.shape[1] for run in runs if run.features is not None), 0)
    frames = LabeledFrames(
        hidden=np.concatenate(hidden).astype(np.float32) if hidden else np.zeros((0, dim), np.float32),
        label=np.concatenate(label).astype(np.float32) if label else np.zeros(0, np.float32),
        route_id=np.concatenate(route).astype(str) if route else np.zeros(0, str),
        granularity=np.concatenate(granularity).astype(str) if granularity else np.zeros(0, str),
    )
    rows = {kind: int((frames.granularity == kind).sum()) for kind in cfg.granularities}
    report = LabelReport(labels, unlabeled, critical_cells, recorded, kept_total, unmatched, rows)
    return frames, report


def load_runs(manifest_path: str | Path) -> list[RunData]:
    """RunData for every run of a manifest; a features folder shared by several runs is split by seed and mode."""
    from bluevla.models.features import read_features  # pyarrow: only when features are read

    runs = load_manifest(manifest_path)
    users: dict[Path, int] = defaultdict(int)
    for run in runs:
        if run.features is not None:
            users[run.features.resolve()] += 1
    tables: dict[Path, Any] = {}
    loaded = []
    for run in runs:
        table = None
        if run.features is not None:
            folder = run.features.resolve()
            if folder not in tables:
                tables[folder] = read_features(folder)
            table = tables[folder]
            if users[folder] > 1 and len(table):
                pick = (table.columns["seed"] == run.seed) & (table.columns["mode"] == run.mode)
                table = type(table)(hidden=table.hidden[pick], columns={k: v[pick] for k, v in table.columns.items()})
        loaded.append(RunData(run.mode, run.seed, load_results(run.results).records, table))
    return loaded


def build_labeled(manifest_path: str | Path, cfg: LabelConfig = LabelConfig()) -> tuple[LabeledFrames, LabelReport]:
    return label_runs(load_runs(manifest_path), cfg)


def build_dataset(manifest_path: str | Path, cfg: LabelConfig = LabelConfig()) -> LabeledFrames:
    """The gate trainer's entry point: labelled, cleaned, mixed-granularity rows of a manifest's runs."""
    frames, _report = build_labeled(manifest_path, cfg)
    if len(frames) == 0:
        raise ValueError(f"{manifest_path}: no labelled frames (runs need features folders and routes need both "
                         "language- and direct-mode results)")
    return frames


__all__ = [
    "LabelConfig",
    "LabelReport",
    "LabeledFrames",
    "RunData",
    "build_dataset",
    "build_labeled",
    "clean_redundant",
    "label_runs",
    "route_labels",
]
