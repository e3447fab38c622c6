"""Input data: image/video loading and the official preprocessing."""

from vggt3_jax.data.images import InputError, decode_image, list_inputs, read_image, read_video
from vggt3_jax.data.preprocess import intrinsics_to_original, load_images, stack

__all__ = ["InputError", "decode_image", "list_inputs", "read_image", "read_video", "load_images", "stack",
           "intrinsics_to_original"]
