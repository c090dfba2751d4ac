"""`bluevla convert simlingo SRC --base DIR --out DIR`: SimLingo's release → bluevla's backbone folder.

SRC: SimLingo's run folder, its `checkpoints/epoch=…ckpt` folder or the `pytorch_model.pt` itself (the Hydra
config is read three levels above the weights file). Parser only here; torch is imported by the handler.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    convert = subparsers.add_parser("convert", help="convert a released checkpoint into bluevla's backbone folder")
    sub = convert.add_subparsers(dest="convert_command", metavar="FORMAT", required=True)
    sim = sub.add_parser("simlingo", help="SimLingo (InternVL2-1B + LoRA + driving adaptors) → backbone folder")
    sim.add_argument("src", type=Path, help="SimLingo run folder, checkpoint folder or pytorch_model.pt")
    sim.add_argument("--base", type=Path, required=True,
                     help="InternVL2-1B's folder (config.json and the tokenizer files)")
    sim.add_argument("--out", type=Path, required=True, help="bluevla backbone folder to write (must not exist)")
    sim.set_defaults(func=_convert_simlingo)


def _convert_simlingo(args: argparse.Namespace) -> int:
    from bluevla.models.backbone import load_backbone_dir, load_simlingo, save_backbone
    from bluevla.models.simlingo import find_weights

    if args.out.exists():
        raise ValueError(f"--out: {args.out} exists; choose a new folder")
    weights = find_weights(args.src)
    model = load_simlingo(args.src, base=args.base)
    save_backbone(model, args.out)
    load_backbone_dir(args.out)  # the written folder reads back under bluevla's own strict loader
    n = sum(p.numel() for p in model.parameters())
    print(f"converted {weights} ({n / 1e6:.1f} M parameters, d = {model.hidden_size}) → {args.out}", file=sys.stderr)
    return 0
