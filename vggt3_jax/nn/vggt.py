"""The VGGT / VGG-T³ network: aggregator + camera head + DPT depth and point heads."""

from __future__ import annotations

from flax import nnx

from .. import parallel
from ..config import ModelConfig
from .aggregator import Aggregator
from .camera_head import CameraHead
from .dpt import DPTHead
from .layers import KeyStream, Precision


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

    def heads(self, layers: dict, hw: tuple[int, int], frames_chunk: int = 8, cam_tokens=None,
              view_mask=None) -> dict:
        """Predictions from the kept aggregator layers; `cam_tokens` overrides the camera head's input."""
        cfg, out = self.config, {}
        pdt = self.aggregator.camera_token[...].dtype
        layers = {i: t.astype(pdt) for i, t in layers.items()}
        psi = self.aggregator.patch_start_idx
        if cfg.camera_head:
            cam = layers[cfg.aggregator.depth - 1][:, :, 0] if cam_tokens is None else cam_tokens
            pose_list = self.camera_head(cam, view_mask=view_mask)
            out["pose_enc"], out["pose_enc_list"] = pose_list[-1], pose_list
        if cfg.depth_head:
            out["depth"], out["depth_conf"] = _dpt(self.depth_head, layers, hw, psi, frames_chunk)
        if cfg.point_head:
            out["world_points"], out["world_points_conf"] = _dpt(self.point_head, layers, hw, psi, frames_chunk)
        return out

    def __call__(self, images_bs3hw, frames_chunk: int = 8, **opts) -> dict:
        """opts: ttt_steps, view_mask, grad_reduce (see Aggregator)."""
        layers, _ = self.aggregator(images_bs3hw, **opts)
        return self.heads(layers, images_bs3hw.shape[-2:], frames_chunk, view_mask=opts.get("view_mask"))


def _dpt(head: DPTHead, layers: dict, hw, psi: int, frames_chunk: int):
    """A DPT head; under a mesh each device runs it on its own views (frames are independent)."""
    if parallel.current() is None:
        return head(layers, hw, psi, frames_chunk)
    idx = head.cfg.intermediate_layer_idx
    tok = ("batch", "views", None, None)

    def fn(h, *ls):
        return h(dict(zip(idx, ls)), hw, psi, frames_chunk)

    return parallel.shard_module_call(head, fn, tuple(layers[i] for i in idx), (tok,) * len(idx),
                                      (("batch", "views", None, None, None), tok))
