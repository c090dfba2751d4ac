"""The frozen VLA backbone of SimLingo's shape, from transformers' native InternVL and Qwen2 classes.

`SimLingoBackbone` = InternVLForConditionalGeneration (InternViT → pixel shuffle 0.5 → LayerNorm/Linear/GELU/Linear
projector → Qwen2 with LM head) + SimLingo's adaptors: the target-point MLP, 30 action queries and two heads.
Built from a `BackboneConfig` and a seed (bit-identical on one machine), or loaded from a directory.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_model, save_model
from tokenizers import Tokenizer
from torch import nn
from transformers import InternVLConfig, InternVLForConditionalGeneration, InternVLVisionConfig, Qwen2Config

from bluevla.models.config import PRESETS, BackboneConfig, preset
from bluevla.models.tokenizer import DRIVE_CORPUS, EOS, IMG_CONTEXT, TARGET_POINT, build_tokenizer, load_tokenizer

CONFIG_FILE, WEIGHTS_FILE, TOKENIZER_FILE = "bluevla_backbone.json", "model.safetensors", "tokenizer.json"
WEIGHTS_ROOT = Path(__file__).parent / "weights"  # trained presets shipped in the package: weights/<name>/
TOKENIZER_CORPORA = {"general": None, "drive": DRIVE_CORPUS}


def _hf_config(cfg: BackboneConfig, image_token_id: int) -> InternVLConfig:
    v, t = cfg.vision, cfg.language
    vision = InternVLVisionConfig(
        hidden_size=v.hidden_size,
        num_hidden_layers=v.num_layers,
        num_attention_heads=v.num_heads,
        intermediate_size=v.intermediate_size,
        image_size=[v.image_size, v.image_size],
        patch_size=[v.patch_size, v.patch_size],
        layer_norm_eps=v.layer_norm_eps,
        attention_bias=v.qkv_bias,
        use_mean_pooling=not v.final_layernorm,  # transformers: mean pooling ⇒ no final LayerNorm
    )
    text = Qwen2Config(
        hidden_size=t.hidden_size,
        num_hidden_layers=t.num_layers,
        num_attention_heads=t.num_heads,
        num_key_value_heads=t.num_kv_heads,
        intermediate_size=t.intermediate_size,
        vocab_size=t.vocab_size,
        rms_norm_eps=t.rms_norm_eps,
        rope_parameters={"rope_type": "default", "rope_theta": t.rope_theta},
        max_position_embeddings=t.max_position_embeddings,
        tie_word_embeddings=t.tie_word_embeddings,  # True as Qwen2-0.5B
        **({"head_dim": t.head_dim} if t.head_dim is not None else {}),
    )
    return InternVLConfig(
        vision_config=vision,
        text_config=text,
        image_token_id=image_token_id,
        image_seq_length=cfg.tokens_per_tile,
        downsample_ratio=cfg.downsample_ratio,
        projector_hidden_act="gelu",
        vision_feature_layer=-1,
        vision_feature_select_strategy="default",  # drop the CLS token
        tie_word_embeddings=t.tie_word_embeddings,
    )


SPEED_MLP_HIDDEN = 64  # query_speed's MLP: 1 → 64 → ReLU → d
SPEED_SCALE_M_S = 10.0  # its input is the speed over this


class SimLingoBackbone(nn.Module):
    """All weights of one backbone. Stages (vision, prefill, decoding) are methods over plain tensors."""

    def __init__(self, cfg: BackboneConfig, tokenizer: Tokenizer):
        super().__init__()
        self.cfg, self.tokenizer = cfg, tokenizer
        if tokenizer.get_vocab_size() > cfg.language.vocab_size:
            raise ValueError(
                f"tokenizer has {tokenizer.get_vocab_size()} tokens but the model only {cfg.language.vocab_size}"
            )
        self.image_token_id = tokenizer.token_to_id(IMG_CONTEXT)
        self.target_token_id = tokenizer.token_to_id(TARGET_POINT)
        self.eos_token_id = tokenizer.token_to_id(EOS)
        self.source_dir: Path | None = None  # the directory it was loaded from (load_backbone_dir), if any
        self.vlm = InternVLForConditionalGeneration(_hf_config(cfg, self.image_token_id))
        d = cfg.language.hidden_size
        h1, h2 = cfg.target_point_hidden
        self.target_point_mlp = nn.Sequential(
            nn.Linear(2, h1), nn.ReLU(), nn.Linear(h1, h2), nn.ReLU(), nn.Linear(h2, d))
        self.action_queries = nn.Parameter(torch.randn(cfg.num_queries, d) * 0.02)  # (30, d): 20 path, 10 speed
        out_bias = cfg.head_out_bias
        self.path_head = nn.Sequential(
            nn.Linear(d, 512), nn.SiLU(), nn.Linear(512, 256), nn.SiLU(), nn.Linear(256, 2, bias=out_bias))
        self.speed_head = nn.Sequential(nn.Linear(d, 256), nn.SiLU(), nn.Linear(256, 2, bias=out_bias))
        if cfg.query_speed:
            self.speed_mlp = nn.Sequential(nn.Linear(1, SPEED_MLP_HIDDEN), nn.ReLU(), nn.Linear(SPEED_MLP_HIDDEN, d))
            nn.init.zeros_(self.speed_mlp[2].weight)  # adds nothing until trained: grown weights act as before
            nn.init.zeros_(self.speed_mlp[2].bias)
        self.eval().requires_grad_(False)

    def query_embeddings(self, speed: torch.Tensor | None = None) -> torch.Tensor:
        """(30, d) the action queries of a frame: the learnt ones, plus (`query_speed`) the MLP of its speed (m/s)."""
        if not self.cfg.query_speed:
            return self.action_queries
        if speed is None:
            raise ValueError(f"{self.cfg.name}: its config has query_speed, so the action queries need the speed")
        return self.action_queries + self.speed_mlp((speed / SPEED_SCALE_M_S).reshape(1, 1).to(self.dtype))

    @property
    def device(self) -> torch.device:
        return self.action_queries.device

    @property
    def dtype(self) -> torch.dtype:
        return self.action_queries.dtype

    def embed_token(self, token_id: int) -> torch.Tensor:
        """(1, d) embedding of one generated token."""
        return self.embed_tokens(torch.tensor([token_id], device=self.device))

    @property
    def hidden_size(self) -> int:
        return self.cfg.language.hidden_size

    @property
    def language_model(self) -> nn.Module:
        return self.vlm.model.language_model  # Qwen2Model: output is post-norm

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        return self.language_model.embed_tokens(ids)

    def image_features(self, pixels: torch.Tensor) -> torch.Tensor:
        """(n_tiles, 3, S, S) → (n_tiles · 256, d) projected image tokens."""
        out = self.vlm.model.get_image_features(
            pixel_values=pixels, vision_feature_layer=-1, vision_feature_select_strategy="default"
        )
        return out.pooler_output.reshape(-1, self.hidden_size)

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """(…, d) → (…, n_tokenizer): LM-head logits restricted to ids the tokenizer can decode."""
        return self.vlm.lm_head(hidden)[..., : self.tokenizer.get_vocab_size()]

    def action_from_queries(self, query_hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(30, d) query outputs → route (20, 2), speed_wps (10, 2): per-step offsets, cumulatively summed."""
        n_path = self.cfg.num_path_queries
        route = self.path_head(query_hidden[:n_path]).cumsum(dim=0)
        speed_wps = self.speed_head(query_hidden[n_path:]).cumsum(dim=0)
        return route, speed_wps


def build_backbone(cfg: BackboneConfig) -> SimLingoBackbone:
    """Random weights, a function of (cfg, cfg.seed) only."""
    if cfg.tokenizer not in TOKENIZER_CORPORA:
        raise ValueError(f"backbone config: tokenizer must be one of {sorted(TOKENIZER_CORPORA)}, "
                         f"got {cfg.tokenizer!r}")
    torch.manual_seed(cfg.seed)
    return SimLingoBackbone(cfg, build_tokenizer(corpus=TOKENIZER_CORPORA[cfg.tokenizer]))


def save_backbone(model: SimLingoBackbone, directory: str | Path) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / CONFIG_FILE).write_text(model.cfg.to_json() + "\n")
    model.tokenizer.save(str(directory / TOKENIZER_FILE))
    save_model(model, str(directory / WEIGHTS_FILE))
    return directory


def load_backbone_dir(directory: str | Path) -> SimLingoBackbone:
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"backbone directory not found: {directory}")
    for name in (CONFIG_FILE, WEIGHTS_FILE, TOKENIZER_FILE):
        if not (directory / name).is_file():
            raise FileNotFoundError(f"{directory / name}: missing (a backbone directory holds {CONFIG_FILE}, "
                                    f"{WEIGHTS_FILE} and {TOKENIZER_FILE})")
    try:
        cfg = BackboneConfig.from_dict(json.loads((directory / CONFIG_FILE).read_text()))
    except (json.JSONDecodeError, ValueError) as exc:
        raise ValueError(f"{directory / CONFIG_FILE}: {exc}") from exc
    # Built on the CPU, not the meta device: RoPE's inverse frequencies are buffers outside the state dict.
    model = SimLingoBackbone(cfg, load_tokenizer(directory / TOKENIZER_FILE))
    try:
        missing, unexpected = load_model(model, str(directory / WEIGHTS_FILE), strict=False)
    except Exception as exc:  # safetensors raises several types for a bad file
        raise ValueError(f"{directory / WEIGHTS_FILE}: cannot load weights ({exc})") from exc
    if missing or unexpected:
        raise ValueError(f"{directory / WEIGHTS_FILE}: weights do not match {CONFIG_FILE} "
                         f"(missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]})")
    model.vlm.tie_weights()
    model.source_dir = directory  # where it came from: a default gate shipped beside the weights is found here
    return model.eval().requires_grad_(False)


def with_query_speed(model: SimLingoBackbone) -> SimLingoBackbone:
    """A copy of `model` grown by `query_speed`'s MLP (its output layer zero: the same actions and text until it is
    trained), for going on from weights trained without it."""
    import dataclasses

    if model.cfg.query_speed:
        return model
    grown = SimLingoBackbone(dataclasses.replace(model.cfg, query_speed=True), model.tokenizer)
    missing, unexpected = grown.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(not k.startswith("speed_mlp.") for k in missing):
        raise ValueError(f"with_query_speed: state dicts differ beyond speed_mlp ({missing[:3]}, {unexpected[:3]})")
    grown.vlm.tie_weights()
    grown.source_dir = model.source_dir
    return grown.to(model.dtype).eval().requires_grad_(False)


def load_simlingo(src: str | Path, base: str | Path | None = None) -> SimLingoBackbone:
    """SimLingo's release converted in memory (models/simlingo.py), fp32; every parameter filled, shapes exact."""
    from bluevla.models.simlingo import read_release
    from bluevla.models.simlingo_keys import check_against

    cfg, tok, mapped = read_release(src, base)
    model = SimLingoBackbone(cfg, tok)
    check_against(model.state_dict(), mapped)
    model.load_state_dict(mapped, strict=True)
    if cfg.language.tie_word_embeddings:
        model.vlm.tie_weights()
    return model.eval().requires_grad_(False)


def shipped_weights(name: str) -> Path | None:
    """The package's trained weights for preset `name` (models/weights/<name>/), or None when none ship."""
    directory = WEIGHTS_ROOT / name
    return directory if (directory / WEIGHTS_FILE).is_file() else None


def load_backbone(spec: str | Path, *, seed: int = 0) -> SimLingoBackbone:
    """A preset name, a directory written by `save_backbone`, or SimLingo's release (its run folder, checkpoint
    folder or `pytorch_model.pt`: converted in memory, see models/simlingo.py). A preset whose trained weights ship
    in the package (`drive`) loads them; the others (`tiny`, `simlingo-1b`) are built with random weights from
    `seed`."""
    path = Path(spec)
    if path.exists() and not (path / CONFIG_FILE).is_file():
        from bluevla.models.simlingo import is_simlingo

        if is_simlingo(path):
            return load_simlingo(path)
    if path.is_dir():
        return load_backbone_dir(path)
    if str(spec) in PRESETS:
        shipped = shipped_weights(str(spec))
        return load_backbone_dir(shipped) if shipped is not None else build_backbone(preset(str(spec), seed=seed))
    raise ValueError(f"backbone: {spec!r} is neither a preset ({', '.join(PRESETS)}) nor a directory")
