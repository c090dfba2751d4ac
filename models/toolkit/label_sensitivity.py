"""How much the learned gate depends on the frame-label reconstruction (`bluevla gate sensitivity`).

BLUE's paper does not give the frame-level labelling's details: the critical-region channels and their weights,
the region threshold, how many regions, the cell size, the dilation, the redundancy cleaning and the mixing of
route and frame labels are bluevla's reconstruction (`labels.LabelConfig`, every field a parameter: `gate train
--label KEY=VALUE`). This module changes one of them at a time, rebuilds the labels of one manifest, trains a
gate on them with the same recipe and seed, and compares each gate with the default one on a fixed set of
frames: the default labelling's kept frames, each once. Per variant:

- `rows`, `positive_rows`: the labelled rows it trains on (both granularities when mixed);
- `ratio`: the share of the fixed frames that take language at θ;
- `agreement`: the share of the fixed frames whose decision equals the default gate's;
- `rank_correlation`: Spearman's ρ between its probabilities and the default gate's on those frames;
- `top_overlap`: of the default gate's top `TOP_SHARE` of those frames (what a gate calibrated to that language
  ratio would send to language), the share this gate also ranks in its top `TOP_SHARE` (telling where θ sends
  no frame, or every frame, to language under both);
- `auc_default_labels`: its AUC against the default frame labels (how well it still finds what the default
  labelling marks), when those have both classes.

A variant whose labels have one class cannot train a gate (`gate_train.require_both_classes`); its row says so.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from bluevla.models.toolkit.labels import GRANULARITIES, LabelConfig, LabeledFrames

# the main parameters and the values tried around the default (one at a time)
DEFAULT_VARIATIONS: dict[str, tuple[Any, ...]] = {
    "region_threshold": (0.15, 0.4),
    "cell_size_m": (2.5, 10.0),
    "dilate_cells": (0, 2),
    "max_regions": (1, 6),
    "weight_spread": (0.0,),
    "weight_infraction": (0.0,),
    "cleaning_threshold": (0.95, 0.999),
    "granularities": (("route",), ("frame",)),
}


TOP_SHARE = 0.2  # the top_overlap's language ratio


def top_overlap(probs: np.ndarray, reference: np.ndarray, share: float = TOP_SHARE) -> float | None:
    """Share of `reference`'s top `share` frames (by probability) that are also in `probs`'s top `share`."""
    k = int(round(share * len(probs)))
    if k < 1:
        return None
    mine = set(np.argsort(-probs, kind="stable")[:k].tolist())
    theirs = np.argsort(-reference, kind="stable")[:k].tolist()
    return sum(i in mine for i in theirs) / k


def parse_label_overrides(items: list[str] | None) -> dict[str, Any]:
    """`KEY=VALUE` strings → LabelConfig fields, typed by the field's default (granularities: `route+frame`).
    Raises ValueError naming the key (and the known ones) or the value."""
    known = {f.name: f for f in dataclasses.fields(LabelConfig)}
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in known:
            raise ValueError(f"--label {item!r}: expected KEY=VALUE with KEY one of {sorted(known)}")
        out[key] = _typed(key, raw.strip(), known[key].default)
    return out


def _typed(key: str, raw: str, default: Any) -> Any:
    if key == "granularities":
        parts = tuple(p for p in raw.split("+") if p)
        if not parts or set(parts) - set(GRANULARITIES):
            raise ValueError(f"--label granularities={raw!r}: '+'-joined names of {list(GRANULARITIES)}")
        return parts
    try:
        return int(raw) if isinstance(default, int) else float(raw)
    except ValueError:
        raise ValueError(f"--label {key}={raw!r}: expected {'an integer' if isinstance(default, int) else 'a number'}"
                         ) from None


def _fixed_frames(frames: LabeledFrames) -> tuple[np.ndarray, np.ndarray]:
    """Each kept frame once: the frame-granularity rows (the route rows repeat the same hidden states)."""
    kind = "frame" if "frame" in set(frames.granularity.tolist()) else "route"
    rows = frames.granularity == kind
    return np.ascontiguousarray(frames.hidden[rows], dtype=np.float32), frames.label[rows]


def _spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    from bluevla.models.toolkit.gate_metrics import average_ranks

    if len(a) < 2:
        return None
    ra, rb = average_ranks(a), average_ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return None
    return float(np.corrcoef(ra, rb)[0, 1])


def sensitivity(manifest: str | Path, *, base: LabelConfig | None = None,
                variations: dict[str, tuple[Any, ...]] | None = None, train_config: Any = None,
                threshold: float = 0.66) -> dict[str, Any]:
    """The report of the module docstring, as a JSON-ready dict (`rows`: the default first)."""
    from bluevla.models.toolkit.gate_metrics import roc_auc
    from bluevla.models.toolkit.gate_train import TrainConfig, TrainingData, module_probabilities, train_gate
    from bluevla.models.toolkit.labels import label_runs, load_runs

    base = base or LabelConfig()
    variations = DEFAULT_VARIATIONS if variations is None else variations
    train_config = train_config or TrainConfig()
    runs = load_runs(manifest)  # read once: every variant relabels the same recorded frames

    default_frames, _ = label_runs(runs, base)
    if len(default_frames) == 0:
        raise ValueError(f"{manifest}: no labelled frames (runs need features folders and both modes' results)")
    fixed, fixed_labels = _fixed_frames(default_frames)
    default_probs: np.ndarray | None = None
    rows: list[dict[str, Any]] = []
    plan: list[tuple[str, Any]] = [("default", None)] + [(k, v) for k, vs in variations.items() for v in vs]
    for key, value in plan:
        cfg = base if key == "default" else dataclasses.replace(base, **{key: value})
        frames = default_frames if key == "default" else label_runs(runs, cfg)[0]
        entry: dict[str, Any] = {
            "parameter": key, "value": _jsonable(value if key != "default" else None),
            "rows": len(frames), "positive_rows": int((frames.label >= 0.5).sum()),
        }
        try:
            result, _ = train_gate(TrainingData(np.asarray(frames.hidden, np.float32),
                                                np.asarray(frames.label, np.float32),
                                                np.asarray(frames.route_id).astype(str)),
                                   train_config, threshold=threshold, progress=False)
        except ValueError as exc:
            entry["status"] = f"not trained: {exc}"
            rows.append(entry)
            if key == "default":
                break
            continue
        probs = module_probabilities(result.module, fixed)
        decisions = probs >= threshold
        if default_probs is None:
            default_probs = probs
        entry.update(status="trained", ratio=float(decisions.mean()),
                     agreement=float((decisions == (default_probs >= threshold)).mean()),
                     rank_correlation=_spearman(probs, default_probs),
                     top_overlap=top_overlap(probs, default_probs),
                     auc_default_labels=roc_auc(fixed_labels, probs))
        rows.append(entry)
    return {"manifest": str(manifest), "threshold": threshold, "fixed_frames": int(len(fixed)),
            "fixed_positive_frames": int((fixed_labels >= 0.5).sum()),
            "base": {k: _jsonable(v) for k, v in dataclasses.asdict(base).items()},
            "train_config": dataclasses.asdict(train_config), "rows": rows}


def _jsonable(value: Any) -> Any:
    return "+".join(value) if isinstance(value, tuple) else value


def markdown(report: dict[str, Any]) -> str:
    """The report's rows as a markdown table."""
    def num(v: Any, fmt: str) -> str:
        return "–" if v is None else format(v, fmt)

    lines = [f"Label sensitivity: {report['fixed_frames']} fixed frames ({report['fixed_positive_frames']} positive "
             f"under the default labels), θ = {report['threshold']:g}", "",
             f"| parameter | value | rows | positive rows | ratio | agreement | rank ρ | top {100 * TOP_SHARE:g} % "
             "overlap | AUC vs default labels |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in report["rows"]:
        if r.get("status") != "trained":
            lines.append(f"| {r['parameter']} | {num(r['value'], '')} | {r['rows']} | {r['positive_rows']} | "
                         f"{r.get('status', '')} | | | | |")
            continue
        lines.append(f"| {r['parameter']} | {num(r['value'], '')} | {r['rows']} | {r['positive_rows']} | "
                     f"{r['ratio']:.3f} | {r['agreement']:.3f} | {num(r['rank_correlation'], '.3f')} | "
                     f"{num(r['top_overlap'], '.3f')} | {num(r['auc_default_labels'], '.3f')} |")
    return "\n".join(lines) + "\n"


__all__ = ["DEFAULT_VARIATIONS", "TOP_SHARE", "markdown", "parse_label_overrides", "sensitivity", "top_overlap"]
