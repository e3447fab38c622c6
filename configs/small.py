"""A small VGGT (embed 256, 8 alternating blocks, 8 heads, 224 px) for scaling benchmarks on a CPU:
big enough that matmuls dominate, small enough for 2 cores. `small_ttt` is its VGG-T³ counterpart."""

from vggt3_jax.config import AggregatorConfig, CameraHeadConfig, DinoConfig, DPTHeadConfig, MixerConfig, ModelConfig


def config(mixer: str = "softmax") -> ModelConfig:
    ttt = mixer == "ttt"
    dpt = dict(dim_in=512, features=64, out_channels=(32, 64, 128, 128), intermediate_layer_idx=(1, 3, 5, 7),
               pos_embed_float32=not ttt)
    return ModelConfig(
        name="small" if mixer == "softmax" else f"small_{mixer}",
        dino=DinoConfig(img_size=224, embed_dim=256, depth=4, num_heads=8, has_mask_token=not ttt),
        aggregator=AggregatorConfig(embed_dim=256, depth=8, num_heads=8),
        camera_head=CameraHeadConfig(dim_in=512, trunk_depth=2, num_heads=8),
        depth_head=DPTHeadConfig(output_dim=2, activation="exp", **dpt),
        point_head=DPTHeadConfig(output_dim=4, activation="inv_log", **dpt),
        mixer=MixerConfig(kind=mixer),
    )
