"""The tiny VGGT with the tiny track head of the vggt_track_tiny fixture (tests of tracks and BA)."""

from vggt3_jax.config import ModelConfig, TrackHeadConfig, preset


def config() -> ModelConfig:
    # official TrackHead(dim_in=128, features=32, corr_levels=4, corr_radius=3, hidden_size=64), tracker depth 2
    head = TrackHeadConfig(dim_in=128, features=32, corr_levels=4, corr_radius=3, hidden_size=64, depth=2,
                           out_channels=(16, 32, 64, 64), intermediate_layer_idx=(0, 1, 2, 3))
    return preset("tiny").replace(name="tiny_track", track_head=head)
