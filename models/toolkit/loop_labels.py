"""The loop's labelling step: collection episodes → a run manifest → BLUE's labels, with a digest to compare runs.

The collection server records every frame of every collection episode into one features folder. From the
complete episodes this writes `OUT/labels/`:
- `results/<mode>_s<seed>.json`: one leaderboard result file per (mode, seed), the episodes' records merged;
- `features/`: the frames of those episodes only, one row per (route, seed, mode, frame): rows recorded before
  an episode's last attempt started (an interrupted attempt's, `loop_runs.started_at`) are dropped, and of
  repeated frames the last recorded is kept; ordered by mode, seed, route, frame;
- `manifest.json`: the two joined, so `bluevla gate train --manifest OUT/labels/manifest.json` and
  `bluevla analyze impact` read exactly what the loop labelled.
Labels then come from `bluevla.models.toolkit.labels.build_labeled` on that manifest. The same recorded inputs
give byte-identical label inputs and labels (`labels_digest`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from bluevla.models.toolkit.loop_runs import Episode, read_stats, started_at


def episode_rows(table: Any, route_id: str, seed: int, mode: str, since: float) -> np.ndarray:
    """Row indices of one episode's frames in a FeatureTable, recorded at or after `since`, one per frame (the
    last recorded), in frame order."""
    cols = table.columns
    pick = np.flatnonzero((cols["route_id"] == route_id) & (cols["seed"] == seed) & (cols["mode"] == mode)
                          & (cols["time"] >= since))
    last: dict[int, int] = {}
    for i in pick[np.argsort(cols["time"][pick], kind="stable")]:
        last[int(cols["frame"][i])] = int(i)
    return np.asarray([last[f] for f in sorted(last)], dtype=np.int64)


def recorded_frames(table: Any, episode: Episode, folder: Path) -> int:
    """How many of a collection episode's frames its last attempt left in the features table."""
    stats = read_stats(folder)
    return len(episode_rows(table, stats.route_id, episode.seed, episode.config, started_at(folder)))


def write_label_inputs(episodes: list[tuple[Episode, Path]], features_dir: Path, out_dir: Path) -> Path:
    """Write OUT/labels/{results/, features/, manifest.json} (module docstring) and return the manifest path."""
    from bluevla.clients.sim.results import manifest_entry, results_document, write_json
    from bluevla.models.features import FeatureRecorder, read_features

    table = read_features(features_dir)
    out_dir = Path(out_dir)
    for stale in (out_dir / "results", out_dir / "features"):
        shutil.rmtree(stale, ignore_errors=True)
    groups: dict[tuple[str, int], list[tuple[Episode, Path]]] = defaultdict(list)
    for episode, folder in sorted(episodes, key=lambda e: (e[0].config, e[0].seed, e[0].scenario, e[0].route)):
        groups[(episode.config, episode.seed)].append((episode, folder))
    runs, rows = [], []
    for (mode, seed), members in sorted(groups.items()):
        records = []
        for _episode, folder in members:
            records.extend(json.loads((folder / "results.json").read_text())["_checkpoint"]["records"])
            stats = read_stats(folder)
            found = episode_rows(table, stats.route_id, seed, mode, started_at(folder))
            if len(found) < stats.frames:
                raise ValueError(f"{features_dir}: {len(found)} recorded frames for the {stats.frames} frames of "
                                 f"{folder}; its features were lost (drive it again: delete {folder / 'summary.json'})")
            rows.append(found)
        results = out_dir / "results" / f"{mode}_s{seed}.json"
        write_json(results, results_document(records))
        runs.append(manifest_entry(mode, seed, results, out_dir / "features", out_dir))
    (out_dir / "features").mkdir(parents=True, exist_ok=True)
    with FeatureRecorder(out_dir / "features", shard_rows=1 << 30, max_age_s=None) as recorder:
        for i in np.concatenate(rows) if rows else []:
            recorder.write(table.hidden[i], {name: _plain(values[i]) for name, values in table.columns.items()})
    manifest = out_dir / "manifest.json"
    write_json(manifest, {"runs": runs})
    return manifest


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def labels_digest(frames: Any, report: Any) -> dict[str, str]:
    """sha256 of the route labels and of the rows' (route, granularity, label) sequence, and of their hidden
    states: equal digests mean the same labels (and inputs)."""
    labels = hashlib.sha256(json.dumps(report.route_labels, sort_keys=True).encode())
    for route, kind, label in zip(frames.route_id.tolist(), frames.granularity.tolist(), frames.label.tolist()):
        labels.update(f"{route}|{kind}|{label:g}\n".encode())
    hidden = hashlib.sha256(np.ascontiguousarray(frames.hidden, dtype=np.float32).tobytes())
    return {"labels_sha256": labels.hexdigest(), "hidden_sha256": hidden.hexdigest()}


def label_collection(manifest: Path, tau: float) -> tuple[Any, dict[str, Any]]:
    """(LabeledFrames, summary) of a labels manifest: route labels, unlabelled routes, critical cells, row counts
    and the digest; also written to the manifest's folder as labels.json."""
    from bluevla.clients.sim.results import write_json
    from bluevla.models.toolkit.labels import LabelConfig, build_labeled

    frames, report = build_labeled(manifest, LabelConfig(tau=tau))
    positives = int((frames.label >= 0.5).sum())
    summary = {
        "tau": tau, "route_labels": report.route_labels, "unlabeled_routes": report.unlabeled_routes,
        "critical_cells": report.critical_cells, "frames_recorded": report.frames_recorded,
        "frames_kept": report.frames_kept, "rows": report.rows, "n_rows": len(frames), "positive_rows": positives,
        "positive_routes": sorted(k for k, v in report.route_labels.items() if v["label"] == 1),
        **labels_digest(frames, report),
    }
    write_json(Path(manifest).parent / "labels.json", summary)
    return frames, summary


__all__ = ["episode_rows", "label_collection", "labels_digest", "recorded_frames", "write_label_inputs"]
