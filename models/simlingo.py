"""SimLingo's released checkpoint → a bluevla `SimLingoBackbone`, with no pickle executed and strict accounting.

Inputs (docs/simlingo.md): `<run>/checkpoints/epoch=013.ckpt/pytorch_model.pt` (or `model.safetensors`), the Hydra
config `<run>/.hydra/config.yaml` (three levels above the weights file: LoRA r and α, the variant, the head
modes) and InternVL2-1B's base folder (config.json for the dimensions, the Qwen2 tokenizer files).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from tokenizers import Tokenizer

from bluevla.models.config import BackboneConfig, LanguageConfig, VisionConfig
from bluevla.models.simlingo_keys import map_state_dict
from bluevla.models.tokenizer import SPECIAL_TOKENS

WEIGHT_NAMES = ("pytorch_model.pt", "model.safetensors")
# datamodule.py adds these, in this order, to InternVL2-1B's tokenizer: their ids follow the base vocabulary.
SIMLINGO_TOKENS = ("<WAYPOINTS>", "<WAYPOINTS_DIFF>", "<ORG_WAYPOINTS_DIFF>", "<ORG_WAYPOINTS>", "<WAYPOINT_LAST>",
                   "<ROUTE>", "<ROUTE_DIFF>", "<TARGET_POINT>")
BASE_ENV = "BLUEVLA_SIMLINGO_BASE"  # where `--backbone <SimLingo folder>` finds InternVL2-1B's files


def find_weights(src: str | Path) -> Path:
    """The weights file from the file itself, its checkpoint folder, or the run folder (`checkpoints/*/`)."""
    src = Path(src)
    if src.is_file():
        return src
    for name in WEIGHT_NAMES:
        if (src / name).is_file():
            return src / name
    found = sorted(p for name in WEIGHT_NAMES for p in src.glob(f"checkpoints/*/{name}"))
    if len(found) == 1:
        return found[0]
    if found:
        raise ValueError(f"{src}: several checkpoints {[str(p.relative_to(src)) for p in found]}; name one")
    raise FileNotFoundError(f"{src}: no SimLingo weights ({' or '.join(WEIGHT_NAMES)}, also under checkpoints/*/)")


def is_simlingo(src: str | Path) -> bool:
    try:
        weights = find_weights(src)
    except (FileNotFoundError, ValueError):
        return False
    return (weights.parents[2] / ".hydra" / "config.yaml").is_file() if len(weights.parents) > 2 else False


def read_weights(path: Path) -> dict[str, torch.Tensor]:
    """name → tensor; torch files load with weights_only=True (tensors and containers only, no code run)."""
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # the unpickler refuses any non-tensor object: say so, do not retry unsafely
        raise ValueError(f"{path}: not loadable with weights_only=True ({exc})") from exc
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]  # Lightning-style wrapper
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a dict of tensors, got {type(obj).__name__}")
    state = {k.removeprefix("_forward_module."): v for k, v in obj.items()}  # DeepSpeed/Lightning wrapper prefix
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise ValueError(f"{path}: entries that are not tensors: {bad[:5]}")
    return state


def read_hydra(weights: Path) -> dict:
    """LoRA and head settings from `.hydra/config.yaml` three levels above the weights file."""
    import yaml

    path = weights.parents[2] / ".hydra" / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: SimLingo's Hydra config not found (expected three levels above {weights})")
    cfg = yaml.safe_load(path.read_text()) or {}
    try:
        model = cfg["model"]
        lm = model["language_model"]
        out = {"lora": bool(lm["lora"]), "lora_r": int(lm["lora_r"]), "lora_alpha": float(lm["lora_alpha"]),
               "variant": str(lm["variant"]), "speed_wps_mode": str(model.get("speed_wps_mode", "2d")),
               "predict_route_as_wps": bool(model.get("predict_route_as_wps", True))}
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: missing or bad model.language_model settings ({exc})") from exc
    if not out["lora"] or out["speed_wps_mode"] != "2d" or not out["predict_route_as_wps"]:
        raise ValueError(f"{path}: bluevla serves SimLingo with lora: true, speed_wps_mode: 2d, "
                         f"predict_route_as_wps: true; this config has {out}")
    return out


def read_base_config(base: Path) -> BackboneConfig:
    """Dimensions from InternVL2-1B's config.json (InternVLChatConfig: vision_config + llm_config)."""
    path = base / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: InternVL2-1B's config.json not found")
    raw = json.loads(path.read_text())
    try:
        v, t = raw["vision_config"], raw["llm_config"]
        checks = {"vision_config.norm_type": (v.get("norm_type", "rms_norm"), "layer_norm"),
                  "vision_config.qk_normalization": (v.get("qk_normalization", False), False),
                  "select_layer": (raw.get("select_layer", -1), -1), "ps_version": (raw.get("ps_version"), "v2"),
                  "llm_config.architectures": (t.get("architectures", ["Qwen2ForCausalLM"])[0], "Qwen2ForCausalLM")}
        for key, (got, want) in checks.items():
            if got != want:
                raise ValueError(f"{key} is {got!r}; bluevla supports {want!r}")
        image = raw.get("force_image_size") or v["image_size"]
        vision = VisionConfig(hidden_size=v["hidden_size"], num_layers=v["num_hidden_layers"],
                              num_heads=v["num_attention_heads"], intermediate_size=v["intermediate_size"],
                              image_size=image, patch_size=v["patch_size"], layer_norm_eps=v["layer_norm_eps"],
                              qkv_bias=bool(v.get("qkv_bias", False)), final_layernorm=False)
        language = LanguageConfig(hidden_size=t["hidden_size"], num_layers=t["num_hidden_layers"],
                                  num_heads=t["num_attention_heads"], num_kv_heads=t["num_key_value_heads"],
                                  intermediate_size=t["intermediate_size"], vocab_size=t["vocab_size"],
                                  rms_norm_eps=t["rms_norm_eps"], rope_theta=float(t.get("rope_theta", 1e6)),
                                  max_position_embeddings=t["max_position_embeddings"],
                                  tie_word_embeddings=bool(t.get("tie_word_embeddings", False)))
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: missing field {exc}") from exc
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    return BackboneConfig(name="simlingo", vision=vision, language=language,
                          downsample_ratio=float(raw.get("downsample_ratio", 0.5)), head_out_bias=False,
                          jpeg_quality=SIMLINGO_JPEG_QUALITY)


# SimLingo's CARLA agent (team_code/agent_simlingo.py, `tick`) passes every camera frame through
# cv2.imencode('.jpg') + cv2.imdecode before preprocessing: OpenCV's default quality 95, 4:2:0 chroma
SIMLINGO_JPEG_QUALITY = 95


def read_tokenizer(base: Path) -> Tokenizer:
    """InternVL2-1B's Qwen2 tokenizer (tokenizer.json, else vocab.json + merges.txt via transformers) plus the
    tokens SimLingo adds; EOS is <|im_end|>."""
    if (base / "tokenizer.json").is_file():
        tok = Tokenizer.from_file(str(base / "tokenizer.json"))
    elif (base / "vocab.json").is_file() and (base / "merges.txt").is_file():
        from transformers import AutoTokenizer

        tok = AutoTokenizer.from_pretrained(str(base), local_files_only=True).backend_tokenizer
    else:
        raise FileNotFoundError(f"{base}: no tokenizer.json (or vocab.json + merges.txt) for InternVL2-1B")
    tok.add_special_tokens(list(SIMLINGO_TOKENS))  # no-op for tokens already present
    missing = [t for t in SPECIAL_TOKENS if tok.token_to_id(t) is None]
    if missing:
        raise ValueError(f"{base}: the tokenizer lacks {missing}, which SimLingo's prompt uses")
    return tok


def find_base(weights: Path) -> Path:
    """InternVL2-1B's folder for an in-memory load: $BLUEVLA_SIMLINGO_BASE, else next to the run folder
    (SimLingo's code downloads it to `pretrained/InternVL2-1B`)."""
    run = weights.parents[2]
    tried = [Path(os.environ[BASE_ENV])] if os.environ.get(BASE_ENV) else []
    tried += [run / "InternVL2-1B", run / "pretrained" / "InternVL2-1B", run.parent / "pretrained" / "InternVL2-1B"]
    for cand in tried:
        if (cand / "config.json").is_file():
            return cand
    raise FileNotFoundError(f"InternVL2-1B's base folder not found (tried {[str(p) for p in tried]}); set "
                            f"{BASE_ENV} or convert with `bluevla convert simlingo SRC --base DIR --out DIR`")


def read_release(src: str | Path, base: str | Path | None = None) -> tuple[BackboneConfig, Tokenizer, dict]:
    """(config, tokenizer, bluevla state dict) from SimLingo's files; every source key used or a checked alias.
    The model is built by `bluevla.models.backbone.load_simlingo` (kept there: no import cycle)."""
    weights = find_weights(src)
    hydra = read_hydra(weights)
    base = Path(base) if base is not None else find_base(weights)
    cfg, tok = read_base_config(base), read_tokenizer(base)
    rows = max(cfg.language.vocab_size, tok.get_vocab_size())  # SimLingo's added tokens lie past the checkpoint's
    cfg = BackboneConfig.from_dict({**cfg.to_dict(), "language": {**cfg.to_dict()["language"], "vocab_size": rows}})
    mapped = map_state_dict(read_weights(weights), cfg, lora_r=hydra["lora_r"], lora_alpha=hydra["lora_alpha"],
                            vocab_rows=rows)
    return cfg, tok, mapped
