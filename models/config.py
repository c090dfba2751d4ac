"""Backbone configuration: SimLingo's shape (InternVL2-1B = InternViT → pixel shuffle → projector → Qwen2).

A `BackboneConfig` fully determines a backbone's architecture; with a seed it determines its weights too.
Presets are built here, never downloaded. Numbers are SimLingo's / InternVL2-1B's (docs/design.md).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from bluevla.clients.protocol import check_camera_view


@dataclass(frozen=True)
class VisionConfig:
    hidden_size: int  # InternViT width (1024 for InternViT-300M)
    num_layers: int
    num_heads: int
    intermediate_size: int  # MLP width
    image_size: int = 448  # tile side, pixels
    patch_size: int = 14  # → (448/14)² = 1024 patches per tile
    layer_norm_eps: float = 1e-6
    qkv_bias: bool = False  # InternViT-300M's fused qkv has a bias (SimLingo's checkpoint): True there
    final_layernorm: bool = True  # InternViT's remote code has no LayerNorm after the last layer: False there


@dataclass(frozen=True)
class LanguageConfig:
    hidden_size: int  # d: the gate's input size (896 for Qwen2-0.5B)
    num_layers: int
    num_heads: int
    num_kv_heads: int
    intermediate_size: int  # FFN width
    vocab_size: int  # embedding rows; ≥ the tokenizer's vocabulary
    head_dim: int | None = None  # per attention head; None: hidden_size // num_heads (Qwen2's default)
    rms_norm_eps: float = 1e-6
    rope_theta: float = 1_000_000.0
    max_position_embeddings: int = 32768
    tie_word_embeddings: bool = True  # LM head = token embedding (Qwen2-0.5B); a checkpoint may untie them


@dataclass(frozen=True)
class BackboneConfig:
    name: str
    vision: VisionConfig
    language: LanguageConfig
    downsample_ratio: float = 0.5  # pixel shuffle: 1024 patches → 256 tokens per tile, 4× channels
    camera_size: tuple[int, int] = (512, 1024)  # (H, W) of the camera frame the backbone expects (/v1/info)
    tile_grid: tuple[int, int] = (2, 1)  # (cols, rows) of tiles for `camera_size`; other aspects: see preprocess
    # the simulator view the weights were trained on, so `bluevla sim` sends it (/v1/info; clients/sim/camera.py):
    # world (highway-env's world-aligned render) | world_trails (the same with each car's last 2 s drawn) |
    # world_route (the same with the route ahead painted on the road) | ego_forward (turns with the car)
    camera_view: str = "world"
    crop_bottom_fraction: float = 4.8 / 16  # rows cut from the bottom of the camera image
    # JPEG round-trip at this quality for camera frames that do not arrive as JPEG (SimLingo's agent does it with
    # OpenCV's default 95, "because the training data was saved as jpg"); None: the pixels as they come
    jpeg_quality: int | None = None
    num_path_queries: int = 20  # path points ~1 m apart
    num_speed_queries: int = 10  # positions at 0.25 s steps
    target_point_hidden: tuple[int, int] = (256, 512)  # MLP 2→256→ReLU→512→ReLU→d
    max_new_tokens: int = 100  # language mode budget
    head_out_bias: bool = True  # SimLingo's route and speed heads end in Linear(…, 2, bias=False): False there
    tokenizer: str = "general"  # the corpus its BPE merges are learnt on: general | drive (models/tokenizer.py)
    # The 30 action queries carry the ego's speed: an MLP of it (speed_mlp) is added to each, so the speed heads read
    # it as a number as well as from the prompt's text. SimLingo states it only as text ("Current speed: 14.3 m/s"),
    # which a small model trained with noise on that text learns to ignore altogether (docs/drive_model.md, "Where the
    # exit crashes, and the ego's speed as a number, tried"); False: SimLingo's shape.
    query_speed: bool = False
    seed: int = 0  # weights are a function of (config, seed)

    def __post_init__(self) -> None:
        check_camera_view(self.camera_view)

    @property
    def tokens_per_tile(self) -> int:
        side = self.vision.image_size // self.vision.patch_size
        return int(side * self.downsample_ratio) ** 2

    @property
    def num_queries(self) -> int:
        return self.num_path_queries + self.num_speed_queries

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BackboneConfig:
        data = dict(data)
        try:
            vision = VisionConfig(**data.pop("vision"))
            language = LanguageConfig(**data.pop("language"))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"backbone config: {exc}") from exc
        for key in ("camera_size", "tile_grid", "target_point_hidden"):
            if key in data:
                data[key] = tuple(data[key])
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"backbone config: unknown fields {unknown}")
        return cls(vision=vision, language=language, **data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


# InternViT-300M + Qwen2-0.5B: SimLingo's full dimensions (random weights: for compute measurements).
SIMLINGO_1B = BackboneConfig(
    name="simlingo-1b",
    vision=VisionConfig(hidden_size=1024, num_layers=24, num_heads=16, intermediate_size=4096),
    language=LanguageConfig(
        hidden_size=896, num_layers=24, num_heads=14, num_kv_heads=2, intermediate_size=4864, vocab_size=151_655
    ),
)

# The embedded default: real shapes where they matter (448² tiles, 256 tokens/tile, d = 896 so that
# gates for SimLingo's hidden state plug in), small everywhere else so it runs fast on 2 CPU cores.
TINY = BackboneConfig(
    name="tiny",
    vision=VisionConfig(hidden_size=192, num_layers=2, num_heads=3, intermediate_size=768),
    language=LanguageConfig(
        hidden_size=896, num_layers=2, num_heads=14, num_kv_heads=2, intermediate_size=1024, vocab_size=1024
    ),
)

# The trained default (`bluevla train-backbone`; weights ship in models/weights/drive/): SimLingo's shape sized to
# train from scratch on 2 CPU cores. Smaller than SimLingo where the budget needs it, and said so here:
# - camera 192×384 (H×W) top-down highway-env render, no bottom crop (there is no bonnet in a top-down view);
# - 2×1 tiles of 192 px, patch 16 → 12² patches → pixel shuffle 0.5 → 36 tokens per tile, 72 image tokens;
# - InternViT-style tower of 2 layers × 192 wide; Qwen2 of 2 layers, hidden 896 (BLUE's gate input), 4 query and
#   2 KV heads of 64 (Qwen2-0.5B: 14 and 2 of 64), FFN 512: a training step costs a third of tiny's LLM;
# - the tokenizer's merges learnt on the expert's commentary (tokenizer.DRIVE_CORPUS), so a comment is ~15 tokens;
# - the world-aligned camera view: the ego_forward one (`train-backbone reproduce --camera-view ego_forward`) was
#   tried and drove worse (docs/drive_model.md#what-the-camera-shows);
# - the tower's depth: 4 layers (`train-backbone train --vision-layers 4`) fit the held-out frames better and drove
#   worse (docs/drive_model.md#a-deeper-vision-tower-tried-2026-12-25-evening).
DRIVE = BackboneConfig(
    name="drive",
    vision=VisionConfig(hidden_size=192, num_layers=2, num_heads=3, intermediate_size=768, image_size=192,
                        patch_size=16),
    language=LanguageConfig(
        hidden_size=896, num_layers=2, num_heads=4, num_kv_heads=2, intermediate_size=512, vocab_size=512,
        head_dim=64, max_position_embeddings=2048,
    ),
    camera_size=(192, 384),
    crop_bottom_fraction=0.0,
    tokenizer="drive",
)

PRESETS: dict[str, BackboneConfig] = {c.name: c for c in (TINY, SIMLINGO_1B, DRIVE)}


def preset(name: str, *, seed: int = 0) -> BackboneConfig:
    """The named preset with the given weight seed."""
    if name not in PRESETS:
        raise ValueError(f"unknown backbone preset {name!r}; known: {sorted(PRESETS)} or a directory")
    return dataclasses.replace(PRESETS[name], seed=seed)


__all__ = ["BackboneConfig", "VisionConfig", "LanguageConfig", "PRESETS", "preset", "TINY", "SIMLINGO_1B", "DRIVE"]
