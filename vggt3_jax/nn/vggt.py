"""The VGGT / VGG-T³ network: aggregator + camera head + DPT depth and point heads."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import nnx

from vggt3_jax import parallel
from vggt3_jax.config import ModelConfig
from vggt3_jax.config.options import RunOptions
from vggt3_jax.nn.aggregator import Aggregator, InMemory, aggregate
from vggt3_jax.nn.camera_head import CameraHead
from vggt3_jax.nn.dpt import DPTHead
from vggt3_jax.nn.layers import KeyStream, Precision
from vggt3_jax.nn.track_head import TrackHead


class VGGT(nnx.Module):
    def __init__(self, cfg: ModelConfig, rngs: nnx.Rngs | KeyStream | None = None):
        rngs = rngs or KeyStream(0)
        prec = Precision.from_name(cfg.dtype)
        self.config = cfg
        self.aggregator = Aggregator(cfg, prec, rngs)
        heads = prec.heads  # the official model runs all heads outside autocast
        if cfg.camera_head:
            self.camera_head = CameraHead(cfg.camera_head, heads, rngs)
        if cfg.depth_head:
            self.depth_head = DPTHead(cfg.depth_head, heads, rngs)
        if cfg.point_head:
            self.point_head = DPTHead(cfg.point_head, heads, rngs)
        if cfg.track_head:
            self.track_head = TrackHead(cfg.track_head, heads, rngs)

    def heads(self, layers: dict, cam_tokens, hw: tuple[int, int], opts: RunOptions, view_mask=None,
              map_cam_tokens=None) -> tuple[dict, object]:
        """Predictions from the kept aggregator layers and the last layer's camera tokens (both from
        `aggregate`) -> (predictions, the camera head's input tokens; see `camera`)."""
        out, cam = self.camera(cam_tokens, view_mask, map_cam_tokens) if self.config.camera_head else ({}, None)
        out.update(self.dense(layers, hw, opts))
        return out, cam

    def camera(self, cam_tokens_bsc, view_mask=None, map_cam_tokens=None, views=None) -> tuple[dict, object]:
        """The camera head over all views' last-layer camera tokens [b, s, 2C] -> (pose_enc and
        pose_enc_list of these views, the tokens the head attended over).

        map_cam_tokens [b, s_map, 2C] (localization queries): a scene's mapping views' tokens go first,
        as real views, so the queries' poses come out in the scene's frame; only the queries' poses
        are returned, and the tokens returned are [mapping; query]. views: the head's passes scheduled
        by the caller (`CameraHead.by_steps`); host (numpy) tokens then stay on the host."""
        xp = np if isinstance(cam_tokens_bsc, np.ndarray) else jnp
        s_map = 0
        if map_cam_tokens is not None:
            s_map = map_cam_tokens.shape[1]
            cam_tokens_bsc = xp.concatenate([map_cam_tokens.astype(cam_tokens_bsc.dtype), cam_tokens_bsc], axis=1)
            if view_mask is not None:
                view_mask = xp.concatenate([xp.ones(view_mask.shape[:1] + (s_map,), view_mask.dtype), view_mask], 1)
        pose_list = self.camera_head(cam_tokens_bsc.astype(self.param_dtype, copy=False), view_mask=view_mask,
                                     views=views)
        pose_list = [p[:, s_map:] for p in pose_list]
        return {"pose_enc": pose_list[-1], "pose_enc_list": pose_list}, cam_tokens_bsc

    def dense(self, layers: dict, hw: tuple[int, int], opts: RunOptions) -> dict:
        """The DPT depth and point heads; frames are independent, so on a mesh each device runs its own."""
        layers = {i: t.astype(self.param_dtype) for i, t in layers.items()}
        out = {}
        for name, keys in (("depth_head", ("depth", "depth_conf")),
                           ("point_head", ("world_points", "world_points_conf"))):
            if getattr(self.config, name):
                out.update(zip(keys, _dpt(getattr(self, name), layers, hw, self.aggregator.patch_start_idx, opts)))
        return out

    def track(self, layers: dict, hw: tuple[int, int], query_bn2, opts: RunOptions, view_mask=None) -> dict:
        """The track head: every view's tracks of query points in view 0 (see TrackHead)."""
        if not self.config.track_head:
            raise ValueError(f"model {self.config.name!r} has no track head (VGG-T³ checkpoints have none; "
                             "VGGT-1B's has one): tracks need a model with track_head")
        layers = {i: t.astype(self.param_dtype) for i, t in layers.items()}
        return self.track_head(layers, hw, self.aggregator.patch_start_idx, query_bn2, opts.frames_chunk, view_mask)

    @property
    def param_dtype(self):
        return self.aggregator.camera_token[...].dtype

    def __call__(self, images_bs3hw, opts: RunOptions, view_mask=None) -> dict:
        layers, _, cam = aggregate(self.aggregator, InMemory(images_bs3hw, opts, view_mask))
        return self.heads(layers, cam, images_bs3hw.shape[-2:], opts, view_mask)[0]


def _dpt(head: DPTHead, layers: dict, hw, psi: int, opts: RunOptions):
    if opts.layout is None:
        return head(layers, hw, psi, opts.frames_chunk)
    idx = head.cfg.intermediate_layer_idx

    def fn(*ls):
        return head(dict(zip(idx, ls)), hw, psi, opts.frames_chunk)

    tok = parallel.TOKENS
    return opts.layout.per_device(fn, tuple(layers[i] for i in idx), (tok,) * len(idx),
                                  (("batch", "views", None, None, None), ("batch", "views")))
