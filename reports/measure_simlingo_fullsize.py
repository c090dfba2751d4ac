"""A full-size SimLingo conversion on this machine: random weights in SimLingo's release layout at InternVL2-1B's
dimensions (InternViT-300M, 24 layers + Qwen2-0.5B, 24 layers with LoRA r 32), written by this script
(tests/support/simlingo_release.py states the key names), then `bluevla convert simlingo`, then frames through
the converted backbone in both modes, and the released BLUE gate on its hidden state when given.

    python reports/measure_simlingo_fullsize.py --out reports/simlingo_fullsize.json \\
        [--blue-gate ../shared/data/blue_release/blue_simlingo_gate.pt]

About 4 GB on disk under --work (removed afterwards unless --keep) and ~12 GB of memory at the peak.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "support"))  # the release writer

from simlingo_release import full_size, write_release  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="the JSON report")
    p.add_argument("--work", default="runs/simlingo_fullsize", help="where the release and its conversion go")
    p.add_argument("--blue-gate", help="BLUE's released gate checkpoint (.pt): imported and run on the hidden state")
    p.add_argument("--max-new-tokens", type=int, default=8, help="language frame budget [8]")
    p.add_argument("--keep", action="store_true", help="keep the written files")
    args = p.parse_args(argv)

    import torch

    from bluevla.models.gate import load_onnx_gate
    from bluevla.models.policy import Policy
    from bluevla.models.types import Frame
    from bluevla.service.cli import main as bluevla

    work = Path(args.work)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    size = full_size()
    report: dict = {"dimensions": size, "timings_s": {}}
    try:
        t = time.perf_counter()
        run, base, state = write_release(work, scale=0.02, **size)
        unique = {v.data_ptr(): v for v in state.values()}  # the tied embedding counted once
        report["source_parameters"] = int(sum(v.numel() for v in unique.values()))
        del state
        report["timings_s"]["write_release"] = time.perf_counter() - t
        report["checkpoint_bytes"] = (run / "checkpoints" / "epoch=013.ckpt" / "pytorch_model.pt").stat().st_size

        t = time.perf_counter()
        code = bluevla(["convert", "simlingo", str(run), "--base", str(base), "--out", str(work / "converted")])
        report["timings_s"]["convert"] = time.perf_counter() - t
        if code != 0:
            raise SystemExit(f"bluevla convert simlingo exited {code}")

        from bluevla.models.backbone import load_backbone

        t = time.perf_counter()
        model = load_backbone(work / "converted")
        report["timings_s"]["load_converted"] = time.perf_counter() - t
        report["parameters"] = int(sum(p.numel() for p in model.parameters()))
        if args.blue_gate:
            from bluevla.models.toolkit.gate_import import import_blue

            import_blue(Path(args.blue_gate), work / "blue.onnx")
            gate = load_onnx_gate(work / "blue.onnx")
        else:
            from bluevla.models.gate_baselines import make_baseline_gate

            gate = make_baseline_gate("never")
        policy = Policy(model, gate, max_new_tokens=args.max_new_tokens)
        image = np.random.default_rng(1).integers(0, 256, (512, 1024, 3), dtype=np.uint8)
        tp = np.array([[5.0, 0.0], [12.0, 0.5]], dtype=np.float32)
        frames = {}
        with torch.inference_mode():
            for mode in ("direct", "direct", "language", "gate"):  # the first direct frame warms up
                t = time.perf_counter()
                d = policy.infer(Frame(image, 6.0, tp, mode=mode))
                frames[mode] = {"wall_ms": (time.perf_counter() - t) * 1e3, "timings_ms": d.timings.as_dict(),
                                "branch": d.branch, "gate_prob": d.gate_prob, "tokens": d.generated_tokens,
                                "finite": bool(np.isfinite(d.route).all() and np.isfinite(d.hidden).all()),
                                "hidden_size": int(d.hidden.shape[0])}
        report["frames"] = frames
        report["gate"] = gate.info().kind
        report["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: report[k] for k in ("timings_s", "parameters", "peak_rss_gb")}, indent=2))
    print({m: round(f["wall_ms"]) for m, f in report["frames"].items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
