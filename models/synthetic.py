"""Synthetic camera frames for the default gate's calibration, warm-up and benchmarks.

The one synthesiser is `bluevla.clients.synthetic` (numpy only, so the load test can use it without the models
layer); this module keeps the name `bluevla.models.synthetic.synthetic_frames(n, seed)` for the models' callers.
Frames default to SimLingo's 512×1024 front camera.
"""

from __future__ import annotations

from bluevla.clients.synthetic import SyntheticFrame, synthetic_frames

__all__ = ["SyntheticFrame", "synthetic_frames"]
