"""One frozen settings object per server process: defaults < `BLUEVLA_*` environment variables < CLI flags."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """What `bluevla serve` runs with. Every field is also the env var BLUEVLA_<FIELD> and the flag --<field>."""

    model_config = SettingsConfigDict(env_prefix="BLUEVLA_", frozen=True, extra="forbid")

    # the policy (passed to models.load_policy)
    backbone: str = "drive"  # preset (drive: trained, shipped; tiny | simlingo-1b: random) or a backbone directory
    gate: str | None = None  # gate .onnx file; None: the backbone's default gate
    # mlp/random: language iff p >= threshold; kinematic kinds: the feature threshold, in the feature's units
    threshold: float | None = None
    gate_kind: str = "mlp"  # mlp | random | speed | acceleration | steering | always | never
    seed: int = 0  # seed for presets built from a config (tiny) and for the random gate
    device: str = "auto"  # torch device for the backbone: auto (CUDA when present) | cpu | cuda | cuda:N
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = "auto"  # auto: bfloat16 on CUDA, float32 on CPU

    # the HTTP server
    host: str = "127.0.0.1"  # loopback unless told otherwise
    port: int = Field(8000, ge=0, le=65535)  # 0: pick a free port
    queue_size: int = Field(8, ge=1)  # frames that may wait for the worker; more get 429 at once
    # frames in flight in the worker's iteration-level scheduler (language frames decoded together); 1: one
    # frame from start to finish at a time
    max_batch: int = Field(8, ge=1)
    max_body_bytes: int = Field(8 * 1024 * 1024, ge=1024)  # request body (413) / WebSocket message (1009) limit
    # width × height of an image, from an encoded image's header before any decoding (a 191 KiB PNG can hold
    # 8192² pixels, 200 MB decoded) or from an array's shape; more → 413 naming image
    max_image_pixels: int = Field(16_000_000, ge=1)
    retry_after_s: int = Field(1, ge=0)  # Retry-After seconds sent with 429 and 503
    # a frame that cannot start within this many ms of arriving is refused (503 deadline_exceeded); None: no
    # server-wide bound, only the clients' own deadlines (X-Deadline-Ms, deadline_ms)
    max_queue_delay_ms: float | None = Field(None, gt=0)
    drain_timeout_s: float = Field(30.0, ge=0)  # on SIGTERM: time for queued and running frames to finish
    # slow and surplus clients (service/connections.py): each bound closes what a client holds open
    max_connections: int = Field(100, ge=1)  # open HTTP + WebSocket connections; the next gets 503 and a close
    header_timeout_s: float = Field(10.0, gt=0)  # request line + headers, from connect or the first byte (408)
    body_timeout_s: float = Field(30.0, gt=0)  # the whole body, from the end of the headers (408 naming body)
    keep_alive_timeout_s: float = Field(5.0, gt=0)  # an idle keep-alive connection is closed after this
    log_level: str = "info"

    # access (service/security.py)
    api_key: SecretStr | None = None  # when set, /v1/* needs "Authorization: Bearer KEY" or "Api-Key KEY"
    protect_metrics: bool = False  # /metrics needs the key too (it stays open by default, for Prometheus)
    allowed_origins: list[str] = []  # WebSocket handshakes carrying another Origin are refused (403)

    # metrics windows
    fps_window_s: float = Field(10.0, gt=0)  # bluevla_fps counts frames finished in the last this many seconds
    ratio_window_frames: int = Field(200, ge=1)  # bluevla_language_activation_ratio over the last N frames

    # feature recording (bluevla.models.features.FeatureRecorder)
    record: Path | None = None  # directory for recorded gate features; None: off
    record_mode: Literal["all", "opt-in"] = "all"  # all frames, or only frames whose observation says record: true


    @model_validator(mode="after")
    def _threshold_fits_the_gate_kind(self) -> Settings:
        """A probability for mlp/random gates; kinematic gates take it in their feature's units (m/s, m/s², …)."""
        t = self.threshold
        if t is not None and self.gate_kind in ("mlp", "random") and not 0.0 <= t <= 1.0:
            raise ValueError(f"threshold: must be in [0, 1] for gate kind {self.gate_kind!r}, got {t}")
        return self


def settings_from_args(args: Any) -> Settings:
    """CLI namespace → Settings; flags left at None fall through to the environment and the defaults."""
    names = Settings.model_fields.keys()
    given = {name: getattr(args, name) for name in names if getattr(args, name, None) is not None}
    return Settings(**given)
