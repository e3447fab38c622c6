"""Map an official PyTorch state dict onto the NNX parameter tree by path, with shape checks.

Module paths mirror the official tree, so a PyTorch key is the NNX path joined by dots with the
leaf renamed by module kind (Linear/Conv kernel <-> weight, LayerNorm scale <-> weight) and the
layout transposed (Linear W.T; Conv OIHW -> HWIO; stride-k ConvTranspose IOHW -> HWIO).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from flax import nnx

from vggt3_jax.nn.layers import ConvTranspose

SKIPPED_PREFIXES: tuple[str, ...] = ()  # every official key maps (the track head included)
# The official ShortConv registers one conv under two names (`self.conf = self.conv.to(...)`), so its
# state dict lists the tensor twice; load_state_dict keeps the later key, `conf`, and so do we.
ALIAS_SUFFIXES = ((".short_conv_qkv.2.conf.weight", ".short_conv_qkv.2.conv.weight"),)


def aliases_of(keys) -> dict:
    """{alias key: canonical key} for the checkpoint keys that duplicate another key."""
    out = {}
    for k in keys:
        for alias, canonical in ALIAS_SUFFIXES:
            if k.endswith(alias):
                out[k] = k[: -len(alias)] + canonical
    return out


@dataclasses.dataclass(frozen=True)
class Entry:
    path: tuple  # NNX state path
    key: str  # PyTorch state-dict key
    transform: str  # "linear" | "conv" | "convT" | "copy"


_TRANSFORMS = {
    "linear": lambda w: w.T,
    "conv": lambda w: w.transpose(2, 3, 1, 0),
    "convT": lambda w: w.transpose(2, 3, 0, 1),
    "copy": lambda w: w,
}


def torch_shape(entry: Entry, nnx_shape: tuple) -> tuple:
    """The PyTorch shape that maps onto `nnx_shape` under `entry.transform`."""
    s = tuple(nnx_shape)
    if entry.transform == "linear":
        return s[::-1]
    if entry.transform == "conv":
        return (s[3], s[2], s[0], s[1])
    if entry.transform == "convT":
        return (s[2], s[3], s[0], s[1])
    return s


class CheckpointMismatchError(ValueError):
    pass


def mapping(module: nnx.Module) -> list[Entry]:
    """One Entry per NNX Param / buffer of `module` (abstract modules work: only paths and types are used)."""
    kinds = {path: type(m) for path, m in nnx.iter_modules(module)}
    entries = []
    for path, _ in nnx.to_flat_state(nnx.state(module, nnx.Variable)):
        owner, leaf = kinds.get(path[:-1]), path[-1]
        transform, name = "copy", leaf
        if owner is nnx.Linear and leaf == "kernel":
            transform, name = "linear", "weight"
        elif owner is nnx.Conv and leaf == "kernel":
            transform, name = "conv", "weight"
        elif owner is ConvTranspose and leaf == "kernel":
            transform, name = "convT", "weight"
        elif owner is nnx.LayerNorm and leaf == "scale":
            name = "weight"
        key = ".".join(str(p) for p in (*path[:-1], name))
        entries.append(Entry(tuple(path), key, transform))
    return entries


def _format_problems(source, missing, unmapped, misshaped) -> str:
    lines = [f"checkpoint {source} does not match the model:"]
    if missing:
        lines.append(f"  missing ({len(missing)}): " + ", ".join(missing[:40]) + (" ..." if len(missing) > 40 else ""))
    if unmapped:
        lines.append(f"  unmapped ({len(unmapped)}): " + ", ".join(unmapped[:40]) +
                     (" ..." if len(unmapped) > 40 else ""))
    for key, got, want in misshaped[:40]:
        lines.append(f"  mis-shaped: {key}: checkpoint {got}, model expects {want}")
    return "\n".join(lines)


def check(entries: list[Entry], nnx_shapes: dict, ckpt_shapes: dict, source: str = "<state dict>") -> dict:
    """Shape-check a mapping; returns {"skipped": [...], "unmapped": [...], "missing": [...], "misshaped": [...]}.

    Alias keys (ALIAS_SUFFIXES) count as mapped when the key they duplicate is.
    """
    aliases = aliases_of(ckpt_shapes)
    for alias, canonical in aliases.items():  # the alias stands in for a canonical key it duplicates
        ckpt_shapes = {canonical: ckpt_shapes[alias], **ckpt_shapes}
    used = {e.key for e in entries}
    missing = [e.key for e in entries if e.key not in ckpt_shapes]
    misshaped = [(e.key, tuple(ckpt_shapes[e.key]), torch_shape(e, nnx_shapes[e.path])) for e in entries
                 if e.key in ckpt_shapes and tuple(ckpt_shapes[e.key]) != torch_shape(e, nnx_shapes[e.path])]
    skipped = [k for k in ckpt_shapes if k.startswith(SKIPPED_PREFIXES)]
    unmapped = [k for k in ckpt_shapes if k not in used and not k.startswith(SKIPPED_PREFIXES)
                and aliases.get(k) not in used]
    return {"skipped": skipped, "unmapped": unmapped, "missing": missing, "misshaped": misshaped}


def convert(module_abstract: nnx.Module, state_dict, *, strict: bool = True, dtype=np.float32,
            progress: bool = True):
    """Official state dict -> (pure nested dict of numpy arrays for `module_abstract`, report)."""
    from tqdm import tqdm

    entries = mapping(module_abstract)
    flat = dict(nnx.to_flat_state(nnx.state(module_abstract, nnx.Variable)))
    nnx_shapes = {p: tuple(v.shape) for p, v in flat.items()}
    report = check(entries, nnx_shapes, dict(state_dict.shapes), state_dict.source)
    read_from = {canonical: alias for alias, canonical in aliases_of(state_dict.keys()).items()}
    if report["misshaped"] or (strict and (report["missing"] or report["unmapped"])):
        raise CheckpointMismatchError(_format_problems(state_dict.source, report["missing"], report["unmapped"],
                                                       report["misshaped"]))
    arrays = {}
    for e in tqdm(entries, desc="converting", unit="tensor", disable=not progress, leave=False):
        key = read_from.get(e.key, e.key)
        if key in state_dict:
            arrays[e.path] = np.asarray(_TRANSFORMS[e.transform](state_dict.get(key)), dtype=dtype)
    return arrays, report
