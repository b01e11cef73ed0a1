"""The demo's model (detr3d/configs/demo.json, its only definition), made smaller for tests."""

from __future__ import annotations

import dataclasses
from typing import Any

from detr3d.config import ModelConfig, load_config


def demo_model(**overrides: Any) -> ModelConfig:
    """The demo config's `ModelConfig` with ``overrides`` (validated as any config)."""
    return dataclasses.replace(load_config("demo").model, **overrides)
