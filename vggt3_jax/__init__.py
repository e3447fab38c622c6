"""vggt3-jax: VGGT and VGG-T³ in JAX / Flax NNX.

    model = vggt3_jax.load_model("model.safetensors")      # or a HF folder / a saved model
    preds = model(images)                                   # [S,3,H,W] in [0, 1]
    extrinsic, intrinsic = vggt3_jax.pose_encoding_to_extri_intri(preds["pose_enc"], images.shape[-2:])
"""

from .checkpoints.load import load_model
from .config import ModelConfig, list_presets, preset, resolve_config
from .linearization import linearize, trainable_mask
from .localization import Scene
from .model import Model, build_model
from .ops.geometry import (
                           closed_form_inverse_se3,
                           extri_intri_to_pose_encoding,
                           pose_encoding_to_extri_intri,
                           unproject_depth_map_to_point_map,
                           with_geometry,
)
from .options import INFER_TTT_STEPS, TRAIN_TTT_STEPS, RunOptions
from .parallel import gather, make_mesh
from .reconstruction import Reconstruction, reconstruct

__all__ = [
    "ModelConfig", "Model", "Scene", "RunOptions", "build_model", "load_model", "linearize", "trainable_mask",
    "make_mesh", "gather", "reconstruct", "Reconstruction", "preset", "list_presets", "resolve_config",
    "pose_encoding_to_extri_intri", "extri_intri_to_pose_encoding", "unproject_depth_map_to_point_map",
    "closed_form_inverse_se3", "with_geometry", "INFER_TTT_STEPS", "TRAIN_TTT_STEPS",
]
