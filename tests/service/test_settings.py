"""Settings: defaults < BLUEVLA_* environment < CLI flags, and bad values name the flag."""

from __future__ import annotations

import argparse

import pytest
from pydantic import ValidationError

from bluevla.service import serve_cli
from bluevla.service.settings import Settings, settings_from_args


def _parse(argv):
    parser = argparse.ArgumentParser()
    serve_cli.register(parser.add_subparsers())
    return parser.parse_args(["serve", *argv])


def test_flags_override_environment_which_overrides_defaults(monkeypatch, tmp_path):
    monkeypatch.setenv("BLUEVLA_QUEUE_SIZE", "5")
    monkeypatch.setenv("BLUEVLA_PORT", "9100")
    monkeypatch.setenv("BLUEVLA_RECORD", str(tmp_path))
    s = settings_from_args(_parse(["--port", "9200", "--gate-kind", "speed", "--threshold", "0.3"]))
    assert (s.port, s.queue_size, s.record, s.gate_kind, s.threshold) == (9200, 5, tmp_path, "speed", 0.3)
    assert (s.host, s.backbone, s.max_body_bytes) == ("127.0.0.1", "drive", 8 * 1024 * 1024)
    with pytest.raises(ValidationError):
        s.port = 1  # frozen: one settings object per process


def test_bad_values_are_one_line_errors_naming_the_flag(monkeypatch):
    monkeypatch.setenv("BLUEVLA_QUEUE_SIZE", "lots")
    with pytest.raises(ValueError, match="--queue-size / BLUEVLA_QUEUE_SIZE"):
        serve_cli.serve(_parse([]))
    monkeypatch.delenv("BLUEVLA_QUEUE_SIZE")
    with pytest.raises(ValueError, match="--threshold"):
        serve_cli.serve(_parse(["--threshold", "1.5"]))
    with pytest.raises(FileNotFoundError, match="--gate"):
        serve_cli.serve(_parse(["--gate", "/nonexistent/gate.onnx"]))
    assert Settings().queue_size == 8


def test_threshold_units_follow_the_gate_kind():
    assert Settings(gate_kind="speed", threshold=6.5).threshold == 6.5  # m/s for the speed gate
    with pytest.raises(ValueError, match="--threshold / BLUEVLA_THRESHOLD: must be in"):
        serve_cli.serve(_parse(["--gate-kind", "random", "--threshold", "2"]))


def test_memory_limits_come_from_flags_and_environment(monkeypatch):
    monkeypatch.setenv("BLUEVLA_MAX_IMAGE_PIXELS", "1000000")
    assert settings_from_args(_parse([])).max_image_pixels == 1_000_000
    s = settings_from_args(_parse(["--max-image-pixels", "2000000", "--max-body-bytes", "65536"]))
    assert (s.max_image_pixels, s.max_body_bytes) == (2_000_000, 65536)
    monkeypatch.delenv("BLUEVLA_MAX_IMAGE_PIXELS")
    assert Settings().max_image_pixels == 16_000_000
    config = serve_cli.uvicorn_config(object(), s)  # the WebSocket message limit is the body limit, not 4x
    assert (config.ws_max_size, config.ws_max_queue) == (65536, 1)


def test_slow_client_bounds_come_from_flags_and_environment(monkeypatch):
    assert (Settings().max_connections, Settings().header_timeout_s, Settings().body_timeout_s,
            Settings().keep_alive_timeout_s) == (100, 10.0, 30.0, 5.0)
    monkeypatch.setenv("BLUEVLA_HEADER_TIMEOUT_S", "2.5")
    monkeypatch.setenv("BLUEVLA_MAX_CONNECTIONS", "7")
    s = settings_from_args(_parse(["--max-connections", "9", "--body-timeout-s", "4", "--keep-alive-timeout-s",
                                   "0.5"]))
    assert (s.max_connections, s.header_timeout_s, s.body_timeout_s, s.keep_alive_timeout_s) == (9, 2.5, 4.0, 0.5)
    config = serve_cli.uvicorn_config(object(), s)
    assert config.timeout_keep_alive == 0.5 and config.http.__name__.startswith("Guarded")
    monkeypatch.setenv("BLUEVLA_HEADER_TIMEOUT_S", "0")
    with pytest.raises(ValueError, match="--header-timeout-s / BLUEVLA_HEADER_TIMEOUT_S"):
        serve_cli.serve(_parse([]))
