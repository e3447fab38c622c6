"""The VGGT / VGG-T³ network: aggregator + camera head + DPT depth and point heads."""

from __future__ import annotations

from flax import nnx

from vggt3_jax import parallel
from vggt3_jax.config import ModelConfig
from vggt3_jax.config.options import RunOptions
from vggt3_jax.nn.aggregator import Aggregator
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

    def heads(self, layers: dict, hw: tuple[int, int], opts: RunOptions, cam_tokens=None, view_mask=None) -> dict:
        """Predictions from the kept aggregator layers; `cam_tokens` overrides the camera head's input."""
        cfg = self.config
        out = {}
        if cfg.camera_head:
            cam = layers[cfg.aggregator.depth - 1][:, :, 0] if cam_tokens is None else cam_tokens
            out.update(self.camera(cam, view_mask))
        out.update(self.dense(layers, hw, opts))
        return out

    def camera(self, cam_tokens_bsc, view_mask=None) -> dict:
        """The camera head over all views' last-layer camera tokens [b, s, 2C]."""
        pose_list = self.camera_head(cam_tokens_bsc.astype(self.param_dtype), view_mask=view_mask)
        return {"pose_enc": pose_list[-1], "pose_enc_list": pose_list}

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
        layers, _ = self.aggregator(images_bs3hw, opts, view_mask)
        return self.heads(layers, images_bs3hw.shape[-2:], opts, view_mask=view_mask)


def _dpt(head: DPTHead, layers: dict, hw, psi: int, opts: RunOptions):
    if opts.layout is None:
        return head(layers, hw, psi, opts.frames_chunk)
    idx = head.cfg.intermediate_layer_idx

    def fn(*ls):
        return head(dict(zip(idx, ls)), hw, psi, opts.frames_chunk)

    tok = parallel.TOKENS
    return opts.layout.per_device(fn, tuple(layers[i] for i in idx), (tok,) * len(idx),
                                  (("batch", "views", None, None, None), ("batch", "views")))
