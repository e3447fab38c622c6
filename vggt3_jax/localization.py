"""Visual localization: fitted fast weights are a queryable scene (VGG-T³ map / query).

`map` runs the model on the mapping views and keeps every TTT layer's fitted (W0, W1, W2) and the
views' last-layer camera tokens. `query` runs new images with those weights frozen (no update), with
the other-view camera/register tokens, and the camera head attends over [mapping ; query] camera
tokens, so query poses come out in the mapping's frame (view 0 of the map is the world).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from . import parallel
from .ops.ttt import FastWeights, resolve_steps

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
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-scene-", suffix=".npz", dir=folder)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, meta=np.asarray(json.dumps(meta)), **arrays)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path: str) -> "Scene":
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



@functools.partial(jax.jit, static_argnames=("graphdef", "frames_chunk", "ttt_steps", "mesh"))
def _map(graphdef, state, images, view_mask, frames_chunk: int, ttt_steps: int, mesh=None):
    with parallel.maybe_mesh(mesh):
        model = nnx.merge(graphdef, state)
        layers, weights = model.aggregator(images, ttt_steps=ttt_steps, return_weights=True, view_mask=view_mask)
        preds = model.heads(layers, images.shape[-2:], frames_chunk, view_mask=view_mask)
        return preds, weights, layers[model.config.aggregator.depth - 1][:, :, 0], layers


@functools.partial(jax.jit, static_argnames=("graphdef", "frames_chunk"))
def _query(graphdef, state, fast_weights, map_cam_tokens, images, frames_chunk: int):
    model = nnx.merge(graphdef, state)
    layers, _ = model.aggregator(images, first_view=False, fast_weights=fast_weights)
    query_cam = layers[model.config.aggregator.depth - 1][:, :, 0]
    cam = jnp.concatenate([map_cam_tokens.astype(query_cam.dtype), query_cam], axis=1)
    preds = model.heads(layers, images.shape[-2:], frames_chunk, cam_tokens=cam)
    s_map = map_cam_tokens.shape[1]
    preds["pose_enc"] = preds["pose_enc"][:, s_map:]
    preds["pose_enc_list"] = [p[:, s_map:] for p in preds["pose_enc_list"]]
    return preds, layers, cam


def _require_ttt(model):
    if model.config.mixer.kind != "ttt":
        raise ValueError(f"localization needs a TTT model (mixer 'ttt'); this model's global mixer is "
                         f"{model.config.mixer.kind!r}")


def map_scene(model, images, *, ttt_steps=2, frames_chunk=8, mesh=None, return_internals: bool = False):
    """Fit on `images`; with `mesh`, the mapping views are sharded (padded with masked views) over devices."""
    from .model import validate_images

    _require_ttt(model)
    images = validate_images(images, model.config.patch_size)
    s = images.shape[1]
    steps = resolve_steps(ttt_steps, s)
    padded, mask = parallel.pad_views(images, None, parallel.padded_views(s, mesh))
    state = model.state
    if mesh is not None:
        spec = NamedSharding(mesh, P("data", "views"))
        padded, mask = parallel.global_array(padded, spec), parallel.global_array(mask, spec)
        state = parallel.replicate(state, mesh)
    with jax.default_matmul_precision(model.precision):
        preds, weights, cam, layers = _map(model.graphdef, state, padded, mask, frames_chunk, steps, mesh)
    preds = parallel.drop_padding(preds, s)
    scene = Scene(list(weights), cam[:, :s], preds["pose_enc"], model.config.to_dict(), tuple(images.shape[-2:]),
                  steps)
    return (scene, preds, {i: t[:, :s] for i, t in layers.items()}) if return_internals else scene


def query_scene(model, scene: Scene, images, *, frames_chunk=8, return_internals: bool = False):
    from .model import validate_images

    _require_ttt(model)
    images = validate_images(images, model.config.patch_size)
    if len(scene.fast_weights) != model.config.aggregator.depth:
        raise ValueError(f"scene has {len(scene.fast_weights)} layers of fast weights; the model has "
                         f"{model.config.aggregator.depth} global layers")
    if scene.cam_tokens.shape[0] != images.shape[0]:
        raise ValueError(f"scene batch {scene.cam_tokens.shape[0]} != query batch {images.shape[0]}")
    with jax.default_matmul_precision(model.precision):
        preds, layers, cam = _query(model.graphdef, model.state, scene.fast_weights, scene.cam_tokens, images,
                                    frames_chunk)
    preds["images"] = images
    return (preds, layers, cam) if return_internals else preds
