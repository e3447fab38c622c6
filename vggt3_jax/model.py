"""The public model object: functional at the boundary (graphdef + state), jitted calls, loading."""

from __future__ import annotations

import functools
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from . import parallel
from .checkpoints import saved
from .checkpoints.convert import CheckpointMismatchError, check, convert, mapping
from .checkpoints.readers import hub_config, read_state_dict
from .config import DTYPES, ModelConfig, preset, resolve_config
from .nn.layers import KeyStream
from .ops.ttt import resolve_steps
from .nn.vggt import VGGT

AUTO_PRESETS = ("vggt_1b", "vggt3_1b", "tiny", "tiny_ttt")  # tried in order when a weights file comes without a config


def _nest(flat: dict) -> dict:
    out: dict = {}
    for path, v in flat.items():
        d = out
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = v
    return out


def _param_dtype(dtype: str):
    return jnp.float64 if dtype == "float64" else jnp.float32


def _check_dtype(dtype: str):
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    if dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError("dtype='float64' needs 64-bit JAX: jax.config.update('jax_enable_x64', True) "
                         "(or run inside `with jax.enable_x64(True):`)")


@functools.partial(jax.jit, static_argnames=("graphdef", "frames_chunk", "ttt_steps"))
def _forward(graphdef, state, images, frames_chunk: int, ttt_steps: int = 2, view_mask=None):
    return nnx.merge(graphdef, state)(images, frames_chunk=frames_chunk, ttt_steps=ttt_steps, view_mask=view_mask)


@functools.partial(jax.jit, static_argnames=("graphdef", "frames_chunk", "ttt_steps", "mesh"))
def _sharded_forward(graphdef, state, images, view_mask, frames_chunk: int, ttt_steps: int, mesh):
    with parallel.use_mesh(mesh):
        out = nnx.merge(graphdef, state)(images, frames_chunk=frames_chunk, ttt_steps=ttt_steps,
                                         view_mask=view_mask)
        return parallel.constrain_outputs(out)


class Model:
    """A VGGT / VGG-T³ network as (graphdef, state) plus its config; call it on images."""

    def __init__(self, module: VGGT):
        self.config: ModelConfig = module.config
        self.graphdef, self.state = nnx.split(module)

    @property
    def module(self) -> VGGT:
        """The NNX module (shares the state's arrays)."""
        return nnx.merge(self.graphdef, self.state)

    @property
    def precision(self) -> str:
        return "default" if self.config.dtype == "bfloat16" else "highest"

    def astype(self, dtype: str) -> "Model":
        """The same weights with another compute dtype (float32 | bfloat16 | float64)."""
        _check_dtype(dtype)
        return self.with_config(self.config.replace(dtype=dtype))

    def with_config(self, cfg: ModelConfig) -> "Model":
        """The same weights under a config with the same parameter tree (dtype, softmax variant)."""
        graphdef, abstract = nnx.split(nnx.eval_shape(lambda: VGGT(cfg)))
        if jax.tree.structure(abstract) != jax.tree.structure(self.state):
            raise ValueError(f"config {cfg.name!r} has a different parameter tree than this model")
        pdt = _param_dtype(cfg.dtype)
        state = jax.tree.map(lambda a: a.astype(pdt) if jnp.issubdtype(a.dtype, jnp.floating) else a, self.state)
        new = object.__new__(Model)
        new.config, new.graphdef, new.state = cfg, graphdef, state
        return new

    def __call__(self, images, *, ttt_steps: int | str = 2, frames_chunk: int = 8, view_mask=None,
                 mesh=None, stream_chunk: int | None = None) -> dict:
        """images [S,3,H,W] or [B,S,3,H,W], float in [0, 1], H and W multiples of the patch size.

        ttt_steps (TTT mixers only): inner steps, 1 | 2 (default, the official inference setting) |
        "auto" (2 + S//1000). frames_chunk: views per DPT-head chunk (memory only). view_mask [B,S]
        (1 real, 0 padding; view 0 must be real): padded views influence no real view; drop their outputs.
        mesh: a (data, views) mesh (`vggt3_jax.make_mesh`): views are sharded over devices, padded with
        masked views to a multiple of the views axis; outputs are sharded jax Arrays (see `gather`).
        stream_chunk: stream the views through the device(s) in minibatches of this many views per
        device (TTT models): device memory is set by the minibatch, not by S.
        Returns the official keys: pose_enc [B,S,9], pose_enc_list (4 × [B,S,9]), depth [B,S,H,W,1],
        depth_conf [B,S,H,W], world_points [B,S,H,W,3], world_points_conf [B,S,H,W], images.
        """
        images = validate_images(images, self.config.patch_size)
        steps = resolve_steps(ttt_steps, images.shape[1])
        if view_mask is not None:
            view_mask = jnp.asarray(view_mask, jnp.float32)
            if view_mask.shape != images.shape[:2]:
                raise ValueError(f"view_mask must be [B,S] = {tuple(images.shape[:2])}; got {view_mask.shape}")
        if stream_chunk is not None:
            from .streaming import stream_forward

            with jax.default_matmul_precision(self.precision):
                out = stream_forward(self, images, chunk=stream_chunk, ttt_steps=steps, view_mask=view_mask,
                                     frames_chunk=frames_chunk, mesh=mesh)
            out["images"] = images
            return out
        if mesh is not None:
            return self._sharded(images, view_mask, frames_chunk, steps, mesh)
        with jax.default_matmul_precision(self.precision):
            out = _forward(self.graphdef, self.state, images, frames_chunk, steps, view_mask)
        out["images"] = images
        return out

    def _sharded(self, images, view_mask, frames_chunk: int, steps: int, mesh) -> dict:
        b, s = images.shape[:2]
        if b % mesh.shape["data"]:
            raise ValueError(f"batch {b} does not split over the mesh's data axis ({mesh.shape['data']})")
        padded, mask = parallel.pad_views(images, view_mask, parallel.padded_views(s, mesh))
        spec = NamedSharding(mesh, P("data", "views"))
        if getattr(self, "_placed", (None,))[0] is not mesh:  # weights replicated once per mesh
            self._placed = (mesh, parallel.replicate(self.state, mesh))
        with jax.default_matmul_precision(self.precision):
            out = _sharded_forward(self.graphdef, self._placed[1], parallel.global_array(padded, spec),
                                   parallel.global_array(mask, spec), frames_chunk, steps, mesh)
        out = parallel.drop_padding(out, s)
        out["images"] = images
        return out

    def map(self, images, *, ttt_steps: int | str = 2, frames_chunk: int = 8, mesh=None,
            return_predictions: bool = False):
        """Fit the fast weights of every TTT layer on `images`: a Scene that `query` localizes against
        (with return_predictions, also the mapping views' predictions: (scene, preds))."""
        from .localization import map_scene

        out = map_scene(self, images, ttt_steps=ttt_steps, frames_chunk=frames_chunk, mesh=mesh,
                        return_internals=return_predictions)
        return out[:2] if return_predictions else out

    def query(self, scene, images, *, frames_chunk: int = 8) -> dict:
        """Poses (in the scene's frame), depth and points of new images with the scene's frozen fast weights."""
        from .localization import query_scene

        return query_scene(self, scene, images, frames_chunk=frames_chunk)

    def save(self, path: str, overwrite: bool = False) -> str:
        """Save parameters (orbax) and config; `load_model(path)` reads it back."""
        cfg = self.config.replace(dtype="float32" if self.config.dtype == "bfloat16" else self.config.dtype)
        return saved.save_params(path, nnx.to_pure_dict(self.state), cfg.to_dict(), overwrite)

    def num_params(self) -> int:
        return sum(int(np.prod(a.shape)) for a in jax.tree.leaves(self.state))


def validate_images(images, patch_size: int):
    arr = images if isinstance(images, jax.Array) else np.asarray(images)
    if arr.ndim == 4:
        arr = arr[None]
    if arr.ndim != 5 or arr.shape[2] != 3:
        raise ValueError(f"images must be [S,3,H,W] or [B,S,3,H,W] (RGB, channels first); got shape {images.shape}")
    h, w = arr.shape[-2:]
    if h % patch_size or w % patch_size:
        raise ValueError(f"image height and width must be multiples of {patch_size}; got {h}×{w}")
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        raise ValueError(f"images must be floating point in [0, 1]; got dtype {arr.dtype}")
    if isinstance(arr, np.ndarray) and arr.size and (arr.min() < -1e-3 or arr.max() > 1 + 1e-3):
        raise ValueError(f"images must be in [0, 1]; got values in [{arr.min():.3g}, {arr.max():.3g}]")
    return jnp.asarray(arr)


def build_model(config: Any = "tiny", dtype: str | None = None, seed: int = 0) -> Model:
    """A randomly initialised model (for training from scratch and tests)."""
    cfg = resolve_config(config)
    if dtype:
        cfg = cfg.replace(dtype=dtype)
    _check_dtype(cfg.dtype)
    return Model(VGGT(cfg, KeyStream(seed)))


def _abstract(cfg: ModelConfig) -> VGGT:
    return nnx.eval_shape(lambda: VGGT(cfg))


def detect_config(state_dict) -> ModelConfig:
    """The first preset whose parameter tree matches the checkpoint's keys and shapes exactly."""
    shapes = dict(state_dict.shapes)
    for name in AUTO_PRESETS:
        cfg = preset(name)
        if shapes.get("aggregator.camera_token", (None,))[-1] != cfg.aggregator.embed_dim:
            continue  # cheap pre-filter before building the abstract tree
        abstract = _abstract(cfg)
        nnx_shapes = {p: tuple(v.shape) for p, v in nnx.to_flat_state(nnx.state(abstract, nnx.Variable))}
        report = check(mapping(abstract), nnx_shapes, shapes)
        if not (report["missing"] or report["unmapped"] or report["misshaped"]):
            return cfg
    raise CheckpointMismatchError(f"{state_dict.source}: no preset ({', '.join(AUTO_PRESETS)}) matches this "
                                  "checkpoint; pass config= (a preset name, a ModelConfig or a JSON file)")


def load_model(path: str, config: Any = None, dtype: str = "float32", *, strict: bool = True,
               progress: bool = True) -> Model:
    """Load an official weights file (.safetensors / .pt), a Hugging Face folder, or a saved model.

    `config` may be a ModelConfig, a preset name, or a JSON file in the official constructor-argument
    format; by default it comes from the saved model / the folder's config.json / the checkpoint's shapes.
    """
    _check_dtype(dtype)
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"checkpoint {path!r} does not exist")
    if os.path.isdir(path) and saved.is_saved_model(path):
        cfg = resolve_config(config) if config is not None else ModelConfig.from_dict(saved.read_saved_config(path))
        cfg = cfg.replace(dtype=dtype)
        graphdef, abstract_state = nnx.split(_abstract(cfg))
        restored = saved.load_params(path, nnx.to_pure_dict(abstract_state))
        nnx.replace_by_pure_dict(abstract_state, restored)
        return Model(nnx.merge(graphdef, abstract_state))
    state_dict = read_state_dict(path)
    if config is None and os.path.isdir(path) and hub_config(path) is not None:
        config = hub_config(path)
    cfg = resolve_config(config) if config is not None else detect_config(state_dict)
    cfg = cfg.replace(dtype=dtype)
    abstract = _abstract(cfg)
    arrays, _ = convert(abstract, state_dict, strict=strict, dtype=_param_dtype(dtype), progress=progress)
    graphdef, state = nnx.split(abstract)
    if not strict:  # keep fresh initial values where the checkpoint has nothing
        _, state = nnx.split(VGGT(cfg))
    nnx.replace_by_pure_dict(state, _nest(arrays))
    return Model(nnx.merge(graphdef, state))
