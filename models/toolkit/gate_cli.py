"""`bluevla gate …`: import-blue, train, export, calibrate. Parsers only here; handlers import torch lazily."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from bluevla.clients.protocol import DEFAULT_THRESHOLD


def register(subparsers: argparse._SubParsersAction) -> None:
    gate = subparsers.add_parser("gate", help="gate tooling: import the released gate, train, export, calibrate")
    sub = gate.add_subparsers(dest="gate_command", metavar="GATE_COMMAND", required=True)

    imp = sub.add_parser("import-blue", help="released BLUE checkpoint (.pt) → checked ONNX gate + metadata JSON")
    imp.add_argument("checkpoint", type=Path, help="blue_simlingo_gate.pt (SHA256SUMS / .json beside it are checked)")
    imp.add_argument("--out", type=Path, required=True, help="GATE.onnx (GATE.json is written beside it)")
    imp.add_argument("--threshold", type=float, default=None,
                     help=f"decision threshold (default: the release metadata's, else {DEFAULT_THRESHOLD})")
    imp.add_argument("--sha256", default=None, help="expected sha256 of the checkpoint (besides files next to it)")
    imp.add_argument("--check-inputs", type=Path, default=None,
                     help="hidden states to check ONNX vs torch on: features DIR, .npy or .npz with 'hidden'")
    imp.set_defaults(func=_import_blue)

    train = sub.add_parser("train", help="train a gate MLP on labelled hidden states (BLUE's recipe)")
    data = train.add_mutually_exclusive_group(required=True)
    data.add_argument("--manifest", type=Path, help="outcome manifest: labels built by bluevla.models.toolkit.labels")
    data.add_argument("--features", type=Path,
                      help=".npz with hidden/label/route_id, or a features DIR with route labels (--labels)")
    train.add_argument("--labels", type=Path, default=None,
                       help="JSON {route_id: 0|1} for --features DIR (default DIR/labels.json)")
    train.add_argument("--tau", type=float, default=0.10,
                       help="--manifest: a route is labelled 1 if mean(SR_lang - SR_direct) > tau")
    train.add_argument("--label", action="append", default=None, metavar="KEY=VALUE",
                       help="--manifest: a frame-labelling parameter (labels.LabelConfig: region_threshold, "
                            "cell_size_m, dilate_cells, max_regions, weight_*, cleaning_*, granularities=route+frame"
                            ", …; docs/toolkit.md); repeatable")
    train.add_argument("--out", type=Path, required=True, help="GATE.onnx (GATE.json is written beside it)")
    train.add_argument("--hidden-dim", type=int, default=128)
    train.add_argument("--dropout", type=float, default=0.5)
    train.add_argument("--lr", type=float, default=1e-3)
    train.add_argument("--weight-decay", type=float, default=0.05)
    train.add_argument("--epochs", type=int, default=100)
    train.add_argument("--batch-size", type=int, default=512)
    train.add_argument("--pos-weight", type=float, default=1.0, help="BCE weight on positive frames")
    train.add_argument("--val-fraction", type=float, default=0.0,
                       help="fraction of routes held out, stratified by route label (default 0: the release "
                            "trains on all data and keeps the last epoch)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD,
                       help=f"decision threshold θ (default {DEFAULT_THRESHOLD}, the method's)")
    train.add_argument("--choose-threshold", choices=["f1"], default=None,
                       help="choose θ on the held-out routes (max F1; the paper's NAVSIM recipe) instead")
    train.add_argument("--target-ratio", type=float, default=None,
                       help="serving convenience: choose θ giving this activation ratio on the held-out routes")
    train.add_argument("--json", type=Path, default=None, help="write the metrics report here")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(func=_train)

    sens = sub.add_parser("sensitivity", help="how the learned gate changes with each frame-labelling parameter")
    sens.add_argument("--manifest", type=Path, required=True, help="outcome manifest (e.g. a loop's labels/manifest)")
    sens.add_argument("--tau", type=float, default=0.10, help="route label threshold of every variant")
    sens.add_argument("--vary", action="append", default=None, metavar="KEY=V1,V2",
                      help="values to try for one parameter (repeatable; default: the main ones, see docs)")
    sens.add_argument("--epochs", type=int, default=100, help="gate training epochs per variant")
    sens.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD, help="θ the gates are compared at")
    sens.add_argument("--json", type=Path, default=None, help="write the report here (and a .md beside it)")
    sens.set_defaults(func=_sensitivity)

    export = sub.add_parser("export", help="GateMLP weights (.safetensors or weights-only .pt) → checked ONNX gate")
    export.add_argument("weights", type=Path)
    export.add_argument("--out", type=Path, required=True)
    export.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD)
    export.add_argument("--dropout", type=float, default=0.5, help="recorded in metadata (inactive at inference)")
    export.add_argument("--check-inputs", type=Path, default=None, help="features DIR, .npy or .npz with 'hidden'")
    export.set_defaults(func=_export)

    cal = sub.add_parser("calibrate", help="threshold for a target activation ratio from recorded features",
                         description=f"A serving convenience, not BLUE's method (which fixes θ = "
                                     f"{DEFAULT_THRESHOLD}): the threshold giving a wanted share of language frames "
                                     "on recorded traffic.")
    cal.add_argument("--features", type=Path, required=True, help="features DIR (or .npz with gate_prob / hidden)")
    cal.add_argument("--target-ratio", type=float, default=0.214, help="wanted fraction of frames with language")
    cal.add_argument("--score", default="gate_prob", choices=["gate_prob", "speed", "acceleration", "steering"],
                     help="recorded gate probability, or a kinematic feature (for the baseline gates)")
    cal.add_argument("--gate", type=Path, default=None,
                     help="recompute probabilities from the recorded hidden states with this ONNX gate")
    cal.add_argument("--json", type=Path, default=None, help="write threshold and table here")
    cal.set_defaults(func=_calibrate)


def _check_inputs(path: Path | None) -> Any:
    if path is None:
        return None
    from bluevla.models.features import load_hidden_states

    return load_hidden_states(path)


def _write_json(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")


def _print_gate(meta: dict[str, Any], out: Path) -> None:
    print(f"wrote {out} (sha256 {meta['sha256']}, threshold {meta['threshold']}, "
          f"ONNX vs torch max |diff| {meta['parity_max_abs_diff']:.2e}) and {out.with_suffix('.json')}")


def _import_blue(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.gate_import import import_blue

    meta = import_blue(args.checkpoint, args.out, threshold=args.threshold,
                       check_inputs=_check_inputs(args.check_inputs), expected_sha256=args.sha256)
    verified = meta["source"]["verified_by"]
    print(f"checkpoint sha256 {meta['source']['checkpoint_sha256']} "
          + (f"verified against {', '.join(verified)}" if verified else "(nothing beside it to verify against)"))
    _print_gate(meta, args.out)
    return 0


def _train(args: argparse.Namespace) -> int:
    import dataclasses

    from bluevla.models.toolkit.gate_export import export_gate
    from bluevla.models.toolkit.gate_train import (
        TrainConfig,
        format_metrics,
        load_features_with_labels,
        load_manifest_dataset,
        load_npz_dataset,
        report,
        train_gate,
    )
    from bluevla.models.toolkit.label_sensitivity import parse_label_overrides

    overrides = parse_label_overrides(args.label)
    if overrides and args.manifest is None:
        raise ValueError("--label: frame-labelling parameters apply to --manifest only")
    if args.manifest is not None:
        data = load_manifest_dataset(args.manifest, tau=args.tau, label_overrides=overrides)
        data_source = {"manifest": str(args.manifest), "label_overrides": overrides}
    elif args.features.is_dir():
        data = load_features_with_labels(args.features, args.labels)
        data_source = {"features": str(args.features), "labels": str(args.labels or args.features / "labels.json")}
    else:
        data, data_source = load_npz_dataset(args.features), {"features": str(args.features)}
    config = TrainConfig(hidden_dim=args.hidden_dim, dropout=args.dropout, lr=args.lr,
                         weight_decay=args.weight_decay, epochs=args.epochs, batch_size=args.batch_size,
                         pos_weight=args.pos_weight, val_fraction=args.val_fraction, seed=args.seed)
    cleaned = ", after redundancy cleaning" if args.manifest is not None or args.features.is_dir() else ""
    print(f"training on {len(data.label)} frames ({int(data.label.sum())} positive{cleaned}), "
          f"{len(set(data.route_id.tolist()))} routes, d={data.hidden.shape[1]}, "
          + (f"{args.val_fraction:g} of routes held out" if args.val_fraction else
             "no hold-out (the release's recipe: all data, last epoch)"), file=sys.stderr)
    result, threshold = train_gate(data, config, threshold=args.threshold, progress=not args.no_progress,
                                   choose_threshold=args.choose_threshold, target_ratio=args.target_ratio)
    source = {"type": "trained", **data_source, "config": dataclasses.asdict(config),
              "val_metrics": result.val_metrics, "train_metrics": result.train_metrics}
    check = result.val_hidden[:4096] if len(result.val_hidden) else data.hidden[:4096]
    meta = export_gate(result.module, args.out, threshold=threshold, source=source, check_inputs=check,
                       seed=args.seed)
    print(format_metrics("train", result.train_metrics))
    print(format_metrics("val  ", result.val_metrics))
    _print_gate(meta, args.out)
    if args.json is not None:
        _write_json(args.json, report(result, threshold, config, meta))
    return 0


def _sensitivity(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.gate_train import TrainConfig
    from bluevla.models.toolkit.label_sensitivity import markdown, parse_label_overrides, sensitivity
    from bluevla.models.toolkit.labels import LabelConfig

    variations = None
    for item in args.vary or []:
        key, sep, values = item.partition("=")
        key = key.strip().replace("-", "_")
        tried = tuple(parse_label_overrides([f"{key}={v.strip()}"])[key] for v in values.split(",") if v.strip())
        if not sep or not tried:
            raise ValueError(f"--vary {item!r}: expected KEY=V1,V2,…")
        variations = {**(variations or {}), key: tried}
    result = sensitivity(args.manifest, base=LabelConfig(tau=args.tau), variations=variations,
                         train_config=TrainConfig(epochs=args.epochs), threshold=args.threshold)
    table = markdown(result)
    print(table, end="")
    if args.json is not None:
        _write_json(args.json, result)
        args.json.with_suffix(".md").write_text(table)
    return 0


def _export(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.gate_import import export_state_dict

    meta = export_state_dict(args.weights, args.out, threshold=args.threshold, dropout=args.dropout,
                             check_inputs=_check_inputs(args.check_inputs))
    _print_gate(meta, args.out)
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from bluevla.models.toolkit.gate_calibrate import calibrate, format_table, load_scores

    scores = load_scores(args.features, score=args.score, gate=args.gate)
    result = calibrate(scores, args.target_ratio, score=args.score)
    print(format_table(result))
    print(f"{args.score}: threshold {result.threshold:.6g} gives activation ratio {result.achieved_ratio:.4f} "
          f"on {result.n_frames} frames (target {args.target_ratio})")
    if args.score == "gate_prob":
        print(f"(a serving calibration; BLUE's method serves the learned gate at θ = {DEFAULT_THRESHOLD})")
    if args.json is not None:
        _write_json(args.json, result.to_dict())
    return 0
