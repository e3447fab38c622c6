"""vggt3-jax: VGGT and VGG-T³ in JAX / Flax NNX.

    model = vggt3_jax.load_model("model.safetensors")      # or a HF folder / a saved model
    preds = model(images)                                   # [S,3,H,W] in [0, 1]
    extrinsic, intrinsic = vggt3_jax.pose_encoding_to_extri_intri(preds["pose_enc"], images.shape[-2:])
"""

from .config import ModelConfig, list_presets, preset, resolve_config
from .localization import Scene
from .parallel import gather, make_mesh
from .reconstruction import Reconstruction, reconstruct
from .model import Model, build_model, load_model
from .ops.geometry import (closed_form_inverse_se3, extri_intri_to_pose_encoding, pose_encoding_to_extri_intri,
                           unproject_depth_map_to_point_map)

__all__ = [
    "ModelConfig", "Model", "Scene", "build_model", "load_model", "linearize", "make_mesh", "gather",
    "reconstruct", "Reconstruction", "preset", "list_presets", "resolve_config",
    "pose_encoding_to_extri_intri", "extri_intri_to_pose_encoding", "unproject_depth_map_to_point_map",
    "closed_form_inverse_se3", "with_geometry",
]


def linearize(source, config=None, *, seed: int = 0, dtype: str = "float32") -> Model:
    """A VGG-T³ Model initialised from a VGGT Model or checkpoint (see vggt3_jax.linearize)."""
    from .linearize import linearize as _linearize

    return _linearize(source, config, seed=seed, dtype=dtype)


def with_geometry(preds: dict) -> dict:
    """`preds` plus extrinsic, intrinsic and world_points_from_depth, computed as the official utilities do."""
    hw = preds["depth"].shape[-3:-1] if "depth" in preds else preds["images"].shape[-2:]
    extrinsic, intrinsic = pose_encoding_to_extri_intri(preds["pose_enc"], hw)
    out = dict(preds, extrinsic=extrinsic, intrinsic=intrinsic)
    if "depth" in preds:
        out["world_points_from_depth"] = unproject_depth_map_to_point_map(preds["depth"], extrinsic, intrinsic)
    return out
