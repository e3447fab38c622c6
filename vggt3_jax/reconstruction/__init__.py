"""Reconstructions: `reconstruct(model, images)`, the Reconstruction it returns, intrinsics, bundle adjustment."""

from vggt3_jax.reconstruction.build import load_inputs, reconstruct
from vggt3_jax.reconstruction.core import Reconstruction, check_finite

__all__ = ["Reconstruction", "check_finite", "load_inputs", "reconstruct"]
