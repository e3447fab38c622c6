"""VGGT's TrackHead: a feature-only DPT at half resolution, then the iterative tracker."""

from __future__ import annotations

from flax import nnx

from vggt3_jax.config import TrackHeadConfig
from vggt3_jax.nn.dpt import DPTHead
from vggt3_jax.nn.layers import Precision
from vggt3_jax.nn.tracker import BaseTrackerPredictor


class TrackHead(nnx.Module):
    def __init__(self, cfg: TrackHeadConfig, prec: Precision, rngs: nnx.Rngs):
        self.cfg = cfg
        self.feature_extractor = DPTHead(cfg.feature_extractor, prec, rngs)
        self.tracker = BaseTrackerPredictor(cfg, prec, rngs)

    def __call__(self, layers: dict, hw, patch_start_idx: int, query_bn2, frames_chunk: int, view_mask=None):
        """Query points [b, n, 2] (pixels of view 0) -> the official keys track [b, s, n, 2] (last
        iteration), track_list (every iteration), vis and conf [b, s, n]; and track_feature_maps."""
        fmaps = self.feature_extractor(layers, hw, patch_start_idx, frames_chunk)
        track_list, vis, conf = self.tracker(query_bn2.astype(fmaps.dtype), fmaps, self.cfg.iters, view_mask)
        out = {"track": track_list[-1], "track_list": track_list, "vis": vis, "track_feature_maps": fmaps}
        if conf is not None:
            out["conf"] = conf
        return out
