"""Lazy readers of official state dicts: `.safetensors`, `.pt`/`.pth`/`.bin`, Hugging Face folders."""

from __future__ import annotations

import os
import pickle

import numpy as np

from vggt3_jax.checkpoints.torch_zip import is_torch_zip, read_torch_zip
from vggt3_jax.config.official import read_json_object

WEIGHT_NAMES = ("model.safetensors", "model.pt", "pytorch_model.bin", "model.pth")
TORCH_HINT = "pip install 'vggt3-jax[torch]' (or: pip install torch)"


class StateDict:
    """key -> (shape, loader); arrays are read one at a time so a 5 GB file needs no 5 GB copy."""

    def __init__(self, source: str, shapes: dict[str, tuple], loader):
        self.source, self.shapes, self._loader = source, shapes, loader

    def keys(self):
        return self.shapes.keys()

    def __contains__(self, key):
        return key in self.shapes

    def __len__(self):
        return len(self.shapes)

    def get(self, key: str) -> np.ndarray:
        return self._loader(key)


def _read_safetensors(path: str) -> StateDict:
    from safetensors import safe_open

    try:
        f = safe_open(path, framework="np")
    except Exception as e:  # safetensors raises its own error types for bad headers
        raise ValueError(f"{path}: not a readable safetensors file ({e})") from None
    shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}

    def tensor(key: str) -> np.ndarray:
        try:
            return f.get_tensor(key)
        except Exception as e:  # e.g. a dtype numpy has no type for (F8_E4M3): safetensors' own errors
            raise ValueError(f"{path}: tensor {key!r} cannot be read ({e})") from None

    return StateDict(path, shapes, tensor)


def _read_torch(path: str) -> StateDict:
    if is_torch_zip(path):
        refs = read_torch_zip(path)
        return StateDict(path, {k: r.shape for k, r in refs.items()}, lambda k: refs[k].numpy())
    kind = torch_file_kind(path)
    if kind != "legacy":
        raise ValueError(f"{path}: not a readable PyTorch checkpoint ({kind}); expected a torch.save file "
                         "(a zip archive, or the legacy pickle format)")
    try:  # legacy (pre-1.6) pickle format: only torch itself can read it
        import torch
    except ImportError:
        raise ImportError(f"{path} is a legacy (non-zip) PyTorch checkpoint; reading it needs torch: "
                          f"{TORCH_HINT}") from None
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a cut or damaged pickle: torch raises RuntimeError, EOFError, UnpicklingError, ...
        raise ValueError(f"{path}: not a readable legacy PyTorch checkpoint ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from None
    sd = sd.get("state_dict", sd) if isinstance(sd, dict) else sd
    if not isinstance(sd, dict) or not all(isinstance(k, str) and hasattr(v, "shape") for k, v in sd.items()):
        raise ValueError(f"{path}: expected a dict of tensors (a state dict)")
    return StateDict(path, {k: tuple(v.shape) for k, v in sd.items()}, lambda k: sd[k].float().numpy()
                     if sd[k].dtype == torch.bfloat16 else sd[k].numpy())


_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # the first object of a legacy torch.save file (torch/serialization.py)


def torch_file_kind(path: str) -> str:
    """'legacy' for a pre-1.6 torch.save pickle (it opens with a pickled magic number), else what the
    first bytes say the file is."""
    with open(path, "rb") as f:
        head = f.read(15)
    if head.startswith(b"PK"):
        return "a damaged or truncated zip archive"
    if head.startswith(b"\x80\x02\x8a\x0a") and head[14:15] == b"." and pickle.loads(head) == _LEGACY_MAGIC:
        return "legacy"
    return "a pickle, but not torch.save's legacy format" if head.startswith(b"\x80") else \
        "neither a zip archive nor a pickle"


def weights_in_folder(folder: str) -> str:
    for name in WEIGHT_NAMES:
        if os.path.isfile(os.path.join(folder, name)):
            return os.path.join(folder, name)
    raise FileNotFoundError(f"{folder}: no weights file found (expected one of {', '.join(WEIGHT_NAMES)})")


def read_state_dict(path: str) -> StateDict:
    """An official state dict from a weights file or a Hugging Face folder."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = weights_in_folder(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path!r} does not exist")
    if path.endswith(".safetensors"):
        return _read_safetensors(path)
    if path.endswith((".pt", ".pth", ".bin", ".ckpt")):
        return _read_torch(path)
    raise ValueError(f"{path}: unknown checkpoint format (expected .safetensors, .pt/.pth/.bin, a Hugging Face "
                     "folder or a folder saved by vggt3_jax)")


def hub_config(folder: str) -> dict | None:
    """The folder's config.json (Hugging Face layout), if any: a JSON object, else a ValueError naming it."""
    p = os.path.join(folder, "config.json")
    return read_json_object(p) if os.path.isfile(p) else None
