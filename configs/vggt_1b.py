"""VGGT-1B (facebook/VGGT-1B): the official `VGGT()` defaults."""

from vggt3_jax.config import ModelConfig


def config() -> ModelConfig:
    return ModelConfig(name="vggt_1b")
