"""vggt3-jax: VGGT and VGG-T³ in JAX / Flax NNX.

    model = vggt3_jax.load_model("model.safetensors")      # or a HF folder / a saved model
    preds = model(images)                                   # [S,3,H,W] in [0, 1]
    extrinsic, intrinsic = vggt3_jax.pose_encoding_to_extri_intri(preds["pose_enc"], images.shape[-2:])

The public names below load on first use, so `python infer.py` can install its Ctrl-C handling
(vggt3_jax.cli.entry) before JAX itself is imported.
"""

import importlib

_EXPORTS = {
    "load_model": ".checkpoints.load",
    "ModelConfig": ".config", "list_presets": ".config", "preset": ".config", "resolve_config": ".config",
    "linearize": ".checkpoints.linearization", "trainable_mask": ".checkpoints.linearization",
    "Scene": ".runtime.localization",
    "Model": ".model", "build_model": ".model",
    "closed_form_inverse_se3": ".ops.geometry", "extri_intri_to_pose_encoding": ".ops.geometry",
    "pose_encoding_to_extri_intri": ".ops.geometry", "unproject_depth_map_to_point_map": ".ops.geometry",
    "with_geometry": ".ops.geometry",
    "INFER_TTT_STEPS": ".config.options", "TRAIN_TTT_STEPS": ".config.options", "RunOptions": ".config.options",
    "ExecOptions": ".config.options",
    "gather": ".parallel", "make_mesh": ".parallel",
    "Reconstruction": ".reconstruction", "reconstruct": ".reconstruction",
    "load_images": ".data.preprocess",
    "load_exported": ".runtime.exported", "save_exported": ".runtime.export",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    else:  # a submodule, e.g. vggt3_jax.parallel
        try:
            value = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
