"""Save / load converted parameters with orbax, so a 5 GB conversion happens once.

Layout of a saved model folder:
    vggt3_jax.json   {"format": "vggt3-jax", "version": 1, "config": ModelConfig.to_dict()}
    params/          orbax (OCDBT) checkpoint of the NNX parameter tree
Both are written under a temporary name and renamed into place, so an interrupted save leaves no
half-written model.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import orbax.checkpoint as ocp

from vggt3_jax.io.atomic import replaced_dir, write_json

MARKER = "vggt3_jax.json"
FORMAT_VERSION = 1


def is_saved_model(path: str) -> bool:
    return os.path.isfile(os.path.join(path, MARKER))


def save_params(path: str, params, config_dict: dict, overwrite: bool = False) -> str:
    """Write `params` (a pytree of arrays) and the config to folder `path` atomically."""
    path = os.path.abspath(os.fspath(path))
    with replaced_dir(path, overwrite) as tmp:
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(os.path.join(tmp, "params"), params)
            ckptr.wait_until_finished()
        write_json(os.path.join(tmp, MARKER), {"format": "vggt3-jax", "version": FORMAT_VERSION, "config": config_dict})
    return path


def read_saved_config(path: str) -> dict:
    with open(os.path.join(path, MARKER)) as f:
        meta = json.load(f)
    if meta.get("format") != "vggt3-jax" or meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported saved-model format {meta.get('format')!r} v{meta.get('version')}")
    return meta["config"]


def load_params(path: str, abstract_params):
    """Restore onto `abstract_params` (ShapeDtypeStructs, optionally with target shardings)."""
    target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=getattr(a, "sharding", None)),
                          abstract_params)
    with ocp.StandardCheckpointer() as ckptr:
        return ckptr.restore(os.path.join(os.path.abspath(path), "params"), target)


def to_numpy_tree(tree):
    return jax.tree.map(np.asarray, tree)
