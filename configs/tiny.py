"""The tiny VGGT of the test fixtures (embed 64, 4 blocks, DINO depth 2, 70 px): for tests and demos."""

from vggt3_jax.config import AggregatorConfig, CameraHeadConfig, DinoConfig, DPTHeadConfig, MixerConfig, ModelConfig


def config(mixer: str = "softmax") -> ModelConfig:
    ttt = mixer == "ttt"
    # the VGG-T³ code keeps the DPT uv embedding in the token dtype; VGGT rounds it to float32
    dpt = dict(dim_in=128, features=32, out_channels=(16, 32, 64, 64), intermediate_layer_idx=(0, 1, 2, 3),
               pos_embed_float32=not ttt)
    return ModelConfig(
        name="tiny_ttt" if ttt else ("tiny" if mixer == "softmax" else f"tiny_{mixer}"),
        dino=DinoConfig(img_size=70, embed_dim=64, depth=2, num_heads=4, has_mask_token=not ttt),
        aggregator=AggregatorConfig(embed_dim=64, depth=4, num_heads=4),
        camera_head=CameraHeadConfig(dim_in=128, trunk_depth=2, num_heads=4),
        depth_head=DPTHeadConfig(output_dim=2, activation="exp", **dpt),
        point_head=DPTHeadConfig(output_dim=4, activation="inv_log", **dpt),
        mixer=MixerConfig(kind=mixer),
    )
