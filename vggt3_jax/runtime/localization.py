"""Visual localization: fitted fast weights are a queryable scene (VGG-T³ map / query).

`Model.map` (the runtime's "map" mode) runs the model on the mapping views and keeps every TTT
layer's fitted (W0, W1, W2) and the views' last-layer camera tokens: a Scene. `Model.query` ("query"
mode) runs new images with those weights frozen (no update), with the other-view camera/register
tokens, and the camera head attends over [mapping ; query] camera tokens, so query poses come out in
the mapping's frame (view 0 of the map is the world). This module holds the Scene data only.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from vggt3_jax.io.atomic import atomic_file
from vggt3_jax.ops.ttt import FastWeights
from vggt3_jax.parallel import gather

SCENE_FORMAT = 1


@dataclasses.dataclass
class Scene:
    """A fitted scene: per-layer fast weights [b, h, d, f] / [b, h, f, d] and mapping camera tokens."""

    fast_weights: list  # one FastWeights per global layer
    cam_tokens: jax.Array  # [b, s_map, 2C] last-layer camera tokens of the mapping views
    pose_enc: jax.Array  # [b, s_map, 9] the mapping views' poses
    config: dict  # ModelConfig.to_dict() of the model that made it
    image_size: tuple  # (H, W) of the mapping images
    ttt_steps: int

    @classmethod
    def from_run(cls, model, preds: dict, extras: dict) -> Scene:
        """The scene a `map` run fitted: its fast weights, camera tokens and poses, as host arrays (a
        sharded or multi-host map gives every process the whole scene; `query` needs no mesh)."""
        weights, cam, pose = gather((list(extras["fast_weights"]), extras["cam_tokens"], preds["pose_enc"]))
        return cls([FastWeights(*w) for w in weights], cam, pose, model.config.to_dict(),
                   tuple(preds["images"].shape[-2:]), extras["ttt_steps"])

    @property
    def num_views(self) -> int:
        return int(self.cam_tokens.shape[1])

    def save(self, path: str) -> str:
        """One .npz file (arrays + JSON metadata), written to a temporary name and renamed."""
        path = os.fspath(path)
        if not path.endswith(".npz"):
            path += ".npz"
        arrays = {"cam_tokens": np.asarray(self.cam_tokens), "pose_enc": np.asarray(self.pose_enc)}
        for i, w in enumerate(self.fast_weights):
            arrays.update({f"layer{i}_w{j}": np.asarray(t) for j, t in enumerate(w)})
        meta = dict(format=SCENE_FORMAT, config=self.config, image_size=list(self.image_size),
                    ttt_steps=self.ttt_steps, num_layers=len(self.fast_weights))
        with atomic_file(path, "wb") as f:
            np.savez(f, meta=np.asarray(json.dumps(meta)), **arrays)
        return path

    @classmethod
    def load(cls, path: str) -> Scene:
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"scene file {path!r} does not exist")
        try:
            z = np.load(path)
            meta = json.loads(str(z["meta"]))
        except Exception as e:
            raise ValueError(f"{path}: not a scene saved by vggt3_jax ({e})") from None
        if meta.get("format") != SCENE_FORMAT:
            raise ValueError(f"{path}: unsupported scene format {meta.get('format')!r}")
        weights = [FastWeights(*(jnp.asarray(z[f"layer{i}_w{j}"]) for j in range(3)))
                   for i in range(meta["num_layers"])]
        return cls(weights, jnp.asarray(z["cam_tokens"]), jnp.asarray(z["pose_enc"]), meta["config"],
                   tuple(meta["image_size"]), meta["ttt_steps"])


