"""The public model object: functional at the boundary (graphdef + state on the device), every call
through the one runtime (`vggt3_jax.runtime`)."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vggt3_jax import parallel, runtime
from vggt3_jax.checkpoints import saved
from vggt3_jax.config import DTYPES, ModelConfig, resolve_config
from vggt3_jax.config.options import FRAMES_CHUNK, INFER_TTT_STEPS, ExecOptions
from vggt3_jax.nn.layers import KeyStream
from vggt3_jax.nn.vggt import VGGT
from vggt3_jax.runtime.export import export_program
from vggt3_jax.runtime.localization import Scene


def check_dtype(dtype: str):
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    if dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError("dtype='float64' needs 64-bit JAX: jax.config.update('jax_enable_x64', True) "
                         "(or run inside `with jax.enable_x64(True):`)")


def param_dtype(dtype: str):
    return jnp.float64 if dtype == "float64" else jnp.float32


class Model:
    """A VGGT / VGG-T³ network as (graphdef, state) plus its config; call it on images.

    The state lives on the default device from construction on; a mesh gets its own replicated copy
    the first time it is used (cached), so no call re-uploads weights.
    """

    def __init__(self, module: VGGT):
        self.config: ModelConfig = module.config
        self.graphdef, state = nnx.split(module)
        self.state = jax.device_put(state)
        self._placed: dict = {}

    @property
    def module(self) -> VGGT:
        """The NNX module (shares the state's arrays)."""
        return nnx.merge(self.graphdef, self.state)

    def placed_state(self, mesh=None):
        """The weights on the default device (mesh None) or replicated over `mesh`, placed once."""
        if mesh is None:
            return self.state
        if mesh not in self._placed:
            self._placed[mesh] = parallel.replicate(self.state, mesh)
        return self._placed[mesh]

    def astype(self, dtype: str) -> Model:
        """The same weights with another compute dtype (float32 | bfloat16 | float64)."""
        check_dtype(dtype)
        return self.with_config(self.config.replace(dtype=dtype))

    def with_config(self, cfg: ModelConfig) -> Model:
        """The same weights under a config with the same parameter tree (dtype, softmax variant)."""
        graphdef, abstract = nnx.split(nnx.eval_shape(lambda: VGGT(cfg)))
        if jax.tree.structure(abstract) != jax.tree.structure(self.state):
            raise ValueError(f"config {cfg.name!r} has a different parameter tree than this model")
        pdt = param_dtype(cfg.dtype)
        state = jax.tree.map(lambda a: a.astype(pdt) if jnp.issubdtype(a.dtype, jnp.floating) else a, self.state)
        return Model(nnx.merge(graphdef, state))

    def __call__(self, images, options: ExecOptions | None = None, *, view_mask=None, query_points=None,
                 **exec_kw) -> dict:
        """images [S,3,H,W] or [B,S,3,H,W], float in [0, 1], H and W multiples of the patch size.

        options / exec_kw: how to run (`vggt3_jax.ExecOptions`; keywords override its fields):
        ttt_steps (TTT mixers only): inner steps, 1 | 2 (the official inference setting) | "auto"
        (2 + S//1000). frames_chunk: views per DPT-head chunk (memory only). mesh: a (data, views) mesh
        (`vggt3_jax.make_mesh`): views are sharded over devices, padded with masked views to a multiple
        of the views axis; outputs are sharded jax Arrays (see `gather`). stream_chunk: stream the
        views through the device(s) in minibatches of this many views per device (TTT models): device
        memory is set by the minibatch, not by S; outputs are numpy. "auto" picks the largest minibatch
        that fits the device's free memory (in memory if all fits). host_offload, memory_budget: see
        ExecOptions.
        view_mask [B,S] (1 real, 0 padding; view 0 must be real): padded views influence no real view;
        drop their outputs. query_points [N,2] or [B,N,2] (models with a track head): pixel (x, y)
        points in view 0 to track through every view.
        Returns the official keys: pose_enc [B,S,9], pose_enc_list (4 × [B,S,9]), depth [B,S,H,W,1],
        depth_conf [B,S,H,W], world_points [B,S,H,W,3], world_points_conf [B,S,H,W], images; with
        query_points also track [B,S,N,2] (pixels), track_list (each iteration), vis and conf [B,S,N].
        """
        preds, _ = runtime.run(self, "predict", images, options, view_mask=view_mask, query_points=query_points,
                               **exec_kw)
        return preds

    def map(self, images, options: ExecOptions | None = None, *, return_predictions: bool = False, **exec_kw):
        """Fit the fast weights of every TTT layer on `images`: a Scene that `query` localizes against
        (with return_predictions, also the mapping views' predictions: (scene, preds)). Options as
        for a call."""
        preds, extras = runtime.run(self, "map", images, options, **exec_kw)
        scene = Scene.from_run(self, preds, extras)
        return (scene, preds) if return_predictions else scene

    def query(self, scene, images, options: ExecOptions | None = None, **exec_kw) -> dict:
        """Poses (in the scene's frame), depth and points of new images with the scene's frozen fast
        weights (nothing is fitted: options.ttt_steps plays no part)."""
        preds, _ = runtime.run(self, "query", images, options, scene=scene, **exec_kw)
        return preds

    def export(self, shape, platforms=("cpu",), mesh=None, mode: str = "predict", *, map_views: int | None = None,
               ttt_steps=INFER_TTT_STEPS, frames_chunk: int = FRAMES_CHUNK) -> jax.export.Exported:
        """This network lowered with `jax.export` for `platforms` ("cpu", "cuda", "tpu", "rocm"; several at
        once): a `jax.export.Exported` whose arguments are (weights, inputs), the weights never baked in.
        shape: (S, H, W) or (B, S, H, W). mesh: shard over a (data, views) mesh. mode: predict | map |
        query (map_views: the mapped scene's view count). Nothing runs: see runtime/export.py."""
        return export_program(self.graphdef, self.state, self.config, shape, platforms=platforms, mesh=mesh,
                              mode=mode, map_views=map_views, ttt_steps=ttt_steps, frames_chunk=frames_chunk)

    def save(self, path: str, overwrite: bool = False) -> str:
        """Save parameters (orbax) and config; `load_model(path)` reads it back."""
        cfg = self.config.replace(dtype="float32" if self.config.dtype == "bfloat16" else self.config.dtype)
        return saved.save_params(path, nnx.to_pure_dict(self.state), cfg.to_dict(), overwrite)

    def num_params(self) -> int:
        return sum(int(np.prod(a.shape)) for a in jax.tree.leaves(self.state))


def build_model(config: Any = "tiny", dtype: str | None = None, seed: int = 0) -> Model:
    """A randomly initialised model (for training from scratch and tests)."""
    cfg = resolve_config(config)
    if dtype:
        cfg = cfg.replace(dtype=dtype)
    check_dtype(cfg.dtype)
    return Model(init_module(cfg, seed))


def init_module(cfg: ModelConfig, seed: int = 0, sharding=None) -> VGGT:
    """`VGGT(cfg, KeyStream(seed))` with the same values, its parameters made by one compiled program
    (op by op, every initialiser compiles on its own and is too quick to enter the persistent
    compilation cache: 33 s for the tiny model on a busy 2-core CPU, every run). The module is built
    abstractly for its structure, then once more inside `jax.jit`. sharding: where the parameters are
    made (e.g. replicated on a mesh); default: the default device."""
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: VGGT(cfg, KeyStream(seed))))
    size = sum(a.size for a in jax.tree.leaves(abstract))
    return nnx.merge(graphdef, _init_program(cfg, seed, sharding, _init_compiler_options(size, sharding))())


@functools.lru_cache(maxsize=8)
def _init_program(cfg: ModelConfig, seed: int, sharding, options: tuple):
    shardings = {} if sharding is None else {"out_shardings": sharding}
    lowered = jax.jit(_make_state, static_argnums=(0, 1), **shardings).lower(cfg, seed)
    return lowered.compile(compiler_options=dict(options))


def _init_compiler_options(size: int, sharding) -> tuple:
    """LLVM at level 0 for a small model on CPU: the ~130 random initialisers of the tiny model compile in
    24 s instead of 54 s and run in 0.2 s; a large one (VGGT-1B's 1.2 G numbers) keeps XLA's default."""
    platform = jax.default_backend() if sharding is None else next(iter(sharding.device_set)).platform
    return (("xla_backend_optimization_level", 0),) if platform == "cpu" and size < 50_000_000 else ()


def _make_state(cfg: ModelConfig, seed: int):
    return nnx.state(VGGT(cfg, KeyStream(seed)))
