"""VGGT-1B (facebook/VGGT-1B): the official `VGGT()` defaults, track head included."""

from vggt3_jax.config import ModelConfig, TrackHeadConfig


def config() -> ModelConfig:
    return ModelConfig(name="vggt_1b", track_head=TrackHeadConfig())
