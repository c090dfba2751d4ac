"""Train a gate MLP on labelled hidden states with BLUE's recipe, validate on held-out routes, export checked ONNX.

Recipe (paper appendix, release config): Linear(d,128) → ReLU → Dropout(0.5) → Linear(128,1) → sigmoid, BCE,
Adam lr 1e-3 with weight decay 0.05, cosine learning-rate schedule over the epochs, batch 512, 100 epochs. As the
release (`test_ratio` 0), the default trains on all the data and keeps the model of the last epoch (no
best-epoch selection). A hold-out (`val_fraction` > 0) is an option: whole routes (frames of one route are
near-duplicates: a frame-level split would leak), stratified by route label, each class keeping at least one
route in training. Training data with one class only is refused: a gate learnt from it says nothing.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bluevla.models.toolkit.gate_calibrate import threshold_for_ratio
from bluevla.models.toolkit.gate_metrics import best_f1_threshold, binary_scores


@dataclass(frozen=True)
class TrainingData:
    hidden: np.ndarray  # (N, d) float32 gate inputs
    label: np.ndarray  # (N,) float32 in {0, 1}: 1 = language helps this frame
    route_id: np.ndarray  # (N,) str: the split is by route

    def __post_init__(self) -> None:
        n = self.hidden.shape[0]
        if self.hidden.ndim != 2 or self.label.shape != (n,) or self.route_id.shape != (n,):
            raise ValueError(
                f"training data: hidden (N, d), label (N,), route_id (N,) expected; got {self.hidden.shape}, "
                f"{self.label.shape}, {self.route_id.shape}"
            )
        if n == 0:
            raise ValueError("training data: no frames")


@dataclass(frozen=True)
class TrainConfig:
    hidden_dim: int = 128  # MLP width
    dropout: float = 0.5
    lr: float = 1e-3  # Adam
    weight_decay: float = 0.05  # Adam's L2 term, as in the release
    epochs: int = 100
    batch_size: int = 512
    pos_weight: float = 1.0  # BCE weight on positive frames
    val_fraction: float = 0.0  # of routes held out; 0 = the release's recipe (train on all, last epoch)
    seed: int = 0


@dataclass(frozen=True)
class TrainResult:
    module: Any  # bluevla.models.toolkit.gate_export.GateMLP, eval mode
    train_metrics: dict[str, Any]  # at the chosen threshold
    val_metrics: dict[str, Any] | None  # None when no route was held out
    train_routes: list[str]
    val_routes: list[str]
    val_hidden: np.ndarray  # (M, d) held-out inputs, for the export's parity check
    val_probs: np.ndarray  # (M,)
    val_labels: np.ndarray  # (M,)
    losses: list[float]  # mean training loss per epoch


def _route_classes(route_id: np.ndarray, label: np.ndarray) -> tuple[list[str], list[str]]:
    """(positive routes, negative routes): a route is positive when any of its frames is labelled 1."""
    routes = sorted(set(route_id.tolist()))
    positive = [r for r in routes if label[route_id == r].max() >= 0.5]
    return positive, [r for r in routes if r not in set(positive)]


def split_routes(route_id: np.ndarray, label: np.ndarray, fraction: float, seed: int) -> tuple[list, list]:
    """(train routes, val routes): round(fraction · n) of each route class held out, at least one of a class with
    two or more routes, never its last one; refused when that holds out nothing."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"--val-fraction: must be in [0, 1), got {fraction}")
    routes = sorted(set(route_id.tolist()))
    if fraction == 0.0:
        return routes, []
    rng = np.random.default_rng(seed)
    val: list[str] = []
    for group in _route_classes(route_id, label):
        if len(group) >= 2:
            count = min(len(group) - 1, max(1, round(fraction * len(group))))
            val.extend(rng.permutation(group)[:count].tolist())
    if not val:
        positive, negative = _route_classes(route_id, label)
        raise ValueError(f"--val-fraction {fraction}: {len(positive)} positive and {len(negative)} negative "
                         "routes; holding out whole routes would take a class's only route out of training. "
                         "Use --val-fraction 0 (the release's recipe) or more routes")
    train = [r for r in routes if r not in set(val)]
    return train, sorted(val)


def require_both_classes(label: np.ndarray, where: str) -> None:
    """Refuse frames that are all 0 or all 1, naming where they come from."""
    positives = int((label >= 0.5).sum())
    if positives in (0, len(label)):
        kind = "1 (language helps)" if positives else "0 (direct suffices)"
        raise ValueError(f"{where}: all {len(label)} frames are labelled {kind}; a gate needs both classes "
                         "(check the labels, or --tau for a manifest)")


def module_probabilities(module: Any, hidden: np.ndarray) -> np.ndarray:
    import torch

    with torch.no_grad():
        return module(torch.from_numpy(np.ascontiguousarray(hidden, dtype=np.float32))).numpy()


def train_gate(data: TrainingData, config: TrainConfig, *, threshold: float = 0.66, progress: bool = True,
               choose_threshold: str | None = None, target_ratio: float | None = None) -> tuple[TrainResult, float]:
    """Train with `config`; returns the result and the threshold: given, or chosen on the validation frames
    (`choose_threshold="f1"`: best F1; `target_ratio`: that activation ratio)."""
    import torch
    from tqdm import tqdm

    from bluevla.models.toolkit.gate_export import GateMLP

    if config.epochs < 1 or config.batch_size < 1 or config.lr <= 0:
        raise ValueError("--epochs, --batch-size and --lr must be positive")
    require_both_classes(data.label, "training data")
    train_routes, val_routes = split_routes(data.route_id, data.label, config.val_fraction, config.seed)
    in_val = np.isin(data.route_id, val_routes)
    require_both_classes(data.label[~in_val], f"training data after holding out {len(val_routes)} routes")
    x_train = torch.from_numpy(np.ascontiguousarray(data.hidden[~in_val], dtype=np.float32))  # (n, d)
    y_train = torch.from_numpy(np.ascontiguousarray(data.label[~in_val], dtype=np.float32))  # (n,)

    torch.manual_seed(config.seed)
    module = GateMLP(input_dim=data.hidden.shape[1], hidden_dim=config.hidden_dim, dropout=config.dropout)
    optimizer = torch.optim.Adam(module.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=config.epochs)
    loss_fn = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(config.pos_weight))
    order = torch.Generator().manual_seed(config.seed)
    losses: list[float] = []
    bar = tqdm(range(config.epochs), desc="gate train", unit="epoch", disable=not progress)
    for _epoch in bar:
        module.train()
        total, seen = 0.0, 0
        for batch in torch.randperm(len(x_train), generator=order).split(config.batch_size):
            optimizer.zero_grad(set_to_none=True)
            loss = loss_fn(module.logits(x_train[batch]), y_train[batch])
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(batch)
            seen += len(batch)
        schedule.step()
        losses.append(total / max(seen, 1))
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
    module.eval()

    val_hidden = np.ascontiguousarray(data.hidden[in_val], dtype=np.float32)
    val_labels = data.label[in_val]
    val_probs = module_probabilities(module, val_hidden) if len(val_hidden) else np.zeros(0, np.float32)
    if choose_threshold is not None and target_ratio is not None:
        raise ValueError("--choose-threshold and --target-ratio both choose the threshold: give one")
    if (choose_threshold is not None or target_ratio is not None) and not len(val_probs):
        raise ValueError("choosing the threshold on validation needs held-out routes (--val-fraction > 0)")
    if choose_threshold == "f1":
        threshold = best_f1_threshold(val_labels, val_probs)
    elif choose_threshold is not None:
        raise ValueError(f"--choose-threshold: unknown {choose_threshold!r}; known: f1")
    elif target_ratio is not None:
        threshold = threshold_for_ratio(val_probs, target_ratio)
    train_probs = module_probabilities(module, x_train.numpy())
    result = TrainResult(
        module=module,
        train_metrics=binary_scores(y_train.numpy(), train_probs, threshold),
        val_metrics=binary_scores(val_labels, val_probs, threshold) if len(val_probs) else None,
        train_routes=train_routes,
        val_routes=val_routes,
        val_hidden=val_hidden,
        val_probs=val_probs,
        val_labels=val_labels,
        losses=losses,
    )
    return result, float(threshold)


def load_npz_dataset(path: str | Path) -> TrainingData:
    """An .npz with `hidden` (N, d), `label` (N,), `route_id` (N,) (no pickled objects)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training data not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = sorted({"hidden", "label", "route_id"} - set(data.files))
            if missing:
                raise ValueError(f"{path}: missing arrays {missing} (has {sorted(data.files)})")
            hidden, label, route = data["hidden"], data["label"], data["route_id"]
    except (OSError, EOFError) as exc:
        raise ValueError(f"{path}: not a readable .npz ({exc})") from exc
    return TrainingData(np.asarray(hidden, np.float32), np.asarray(label, np.float32), route.astype(str))


def load_features_with_labels(directory: str | Path, labels_path: str | Path | None = None, *,
                              cleaning_threshold: float | None = None,
                              cleaning_alpha: float | None = None) -> TrainingData:
    """Recorded features (a FeatureRecorder directory) with route labels from a JSON {route_id: 0 | 1}
    (`labels.json` inside the directory unless given); frames of unlabelled routes are left out. The frames are
    cleaned as the manifest path cleans them (`bluevla.models.toolkit.labels.clean_redundant` per seed, mode and
    route, in frame order; LabelConfig's threshold and alpha unless given)."""
    from bluevla.models.features import read_features
    from bluevla.models.toolkit.labels import LabelConfig, clean_redundant

    directory = Path(directory)
    labels_path = Path(labels_path) if labels_path is not None else directory / "labels.json"
    if not labels_path.is_file():
        raise FileNotFoundError(f"route labels not found: {labels_path} (a JSON object route_id -> 0 or 1)")
    try:
        route_labels = {str(k): float(v) for k, v in json.loads(labels_path.read_text()).items()}
    except (json.JSONDecodeError, AttributeError, TypeError, ValueError) as exc:
        raise ValueError(f"{labels_path}: expected a JSON object route_id -> 0 or 1 ({exc})") from exc
    table = read_features(directory)
    routes = table.columns["route_id"].astype(str)
    keep = np.isin(routes, list(route_labels))
    if not keep.any():
        raise ValueError(f"{directory}: no recorded frame belongs to a route in {labels_path}")
    defaults = LabelConfig()
    threshold = defaults.cleaning_threshold if cleaning_threshold is None else cleaning_threshold
    alpha = defaults.cleaning_alpha if cleaning_alpha is None else cleaning_alpha
    seeds, modes = np.asarray(table.columns["seed"]), np.asarray(table.columns["mode"]).astype(str)
    frames = np.asarray(table.columns["frame"])
    kept: list[np.ndarray] = []
    for group in sorted({(int(s), m, r) for s, m, r in zip(seeds[keep], modes[keep], routes[keep])}):
        rows = np.flatnonzero(keep & (seeds == group[0]) & (modes == group[1]) & (routes == group[2]))
        rows = rows[np.argsort(frames[rows], kind="stable")]
        kept.append(rows[clean_redundant(table.hidden[rows], threshold, alpha)])
    rows = np.sort(np.concatenate(kept))
    label = np.asarray([route_labels[r] for r in routes[rows]], dtype=np.float32)
    return TrainingData(table.hidden[rows], label, routes[rows])


def load_manifest_dataset(manifest: str | Path, *, tau: float = 0.10,
                          label_overrides: dict[str, Any] | None = None) -> TrainingData:
    """Labels built from closed-loop outcomes by `bluevla.models.toolkit.labels` (route + frame granularity,
    cleaned), with any LabelConfig field overridden (`gate train --label KEY=VALUE`)."""
    from bluevla.models.toolkit.labels import LabelConfig, build_dataset

    built = build_dataset(manifest, LabelConfig(**{"tau": tau, **(label_overrides or {})}))
    return TrainingData(np.asarray(built.hidden, np.float32), np.asarray(built.label, np.float32),
                        np.asarray(built.route_id).astype(str))


def report(result: TrainResult, threshold: float, config: TrainConfig, meta: dict[str, Any]) -> dict[str, Any]:
    return {
        "config": dataclasses.asdict(config),
        "threshold": threshold,
        "train": result.train_metrics,
        "val": result.val_metrics,
        "train_routes": len(result.train_routes),
        "val_routes": result.val_routes,
        "final_loss": result.losses[-1],
        "gate": {"sha256": meta["sha256"], "parity_max_abs_diff": meta["parity_max_abs_diff"]},
    }


def format_metrics(name: str, metrics: dict[str, Any] | None) -> str:
    if metrics is None:
        return f"{name}: (no routes held out)"
    auc = "n/a (one class)" if metrics["auc"] is None else f"{metrics['auc']:.4f}"
    return (f"{name}: frames {metrics['n']} (positive {metrics['positives']})  AUC {auc}  F1 {metrics['f1']:.4f}  "
            f"activation ratio {metrics['activation_ratio']:.4f}  accuracy {metrics['accuracy']:.4f}")

