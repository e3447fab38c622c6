"""VGG-T³-1B (nvidia/vgg-ttt): VGGT-1B with FastWeightAttention (16 heads of 64→256→64) in all 24 global blocks."""

import dataclasses

from vggt3_jax.config import DinoConfig, MixerConfig, ModelConfig


def config() -> ModelConfig:
    base = ModelConfig()
    return ModelConfig(
        name="vggt3_1b",
        dino=DinoConfig(has_mask_token=False),  # the VGG-T³ aggregator deletes DINO's unused mask_token
        depth_head=dataclasses.replace(base.depth_head, pos_embed_float32=False),
        point_head=dataclasses.replace(base.point_head, pos_embed_float32=False),
        mixer=MixerConfig(kind="ttt"),
    )
