"""The one runtime: every way the network runs — predict, map, query, sharded, streamed, training.

    check     the call's mode and ExecOptions against the model, once
    prepare   validate images and mask, pad the views to the mesh (and the stream minibatch) with
              masked views, one error for a batch that does not split over the mesh's data axis
    place     weights once per mesh or device (cached on the Model), inputs with explicit transfers
    forward   the traceable network for a mode; the jitted `_apply` and the training loss both call it
    run       (runtime/run.py) check -> prepare -> one jitted apply, or the same stages streamed over
              host minibatches (runtime/streaming.py) -> outputs to the caller's sink

The precision policy is the config's (`ModelConfig.matmul_precision`), applied inside `forward`, so
inference and training trace the same matmuls.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from typing import Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from vggt3_jax import parallel
from vggt3_jax.config.options import ExecOptions, RunOptions, resolve_steps
from vggt3_jax.nn.aggregator import InMemory, aggregate
from vggt3_jax.ops import target

MODES = ("predict", "map", "query")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Inputs:
    """What a forward reads: images [b, s, 3, H, W] in [0, 1], view_mask [b, s] (1 real, 0 padding),
    for queries the scene's per-layer fast weights and mapping camera tokens [b, s_map, 2C], and for
    tracks the query points [b, n, 2] (pixels of view 0)."""

    images: jax.Array
    view_mask: jax.Array
    fast_weights: object = None
    map_cam_tokens: object = None
    query_points: object = None


def forward(module, mode: str, inp: Inputs, opts: RunOptions):
    """The network for `mode` -> (predictions, extras). Traceable (jit, grad, shard_map callers).

    extras: map -> fast_weights (per layer) and cam_tokens (last layer, [b, s, 2C]); query ->
    cam_tokens ([mapping; query]); with opts.internals also `layers` (the kept aggregator layers).
    """
    hw = inp.images.shape[-2:]
    with jax.default_matmul_precision(module.config.matmul_precision), target.targeting(opts.platforms):
        stages = InMemory(inp.images, opts, inp.view_mask, first_view=mode != "query")
        layers, weights, cam = aggregate(module.aggregator, stages, inp.fast_weights)
        preds, cam = module.heads(layers, cam, hw, opts, inp.view_mask, inp.map_cam_tokens)
        extras = {"cam_tokens": cam} if mode != "predict" else {}
        if mode == "map":
            extras["fast_weights"] = weights
        if inp.query_points is not None:
            preds.update(module.track(layers, hw, inp.query_points, opts, inp.view_mask))
            fmaps = preds.pop("track_feature_maps")
            if opts.internals:
                extras["track_feature_maps"] = fmaps
    if opts.internals:
        extras["layers"] = layers
    return preds, extras


@functools.partial(jax.jit, static_argnames=("graphdef", "mode", "opts"))
def _apply(graphdef, state, inp: Inputs, mode: str, opts: RunOptions):
    preds, extras = forward(nnx.merge(graphdef, state), mode, inp, opts)
    if opts.layout is not None:  # per-view outputs stay sharded over (batch, views)
        preds = jax.tree.map(lambda a: opts.layout.constrain(a, "batch", "views"), preds)
    return preds, extras


@runtime_checkable
class ViewSource(Protocol):
    """Images that are read a span of views at a time (out-of-core inputs): [b, s, 3, H, W] by shape
    and dtype, `span(a, e)` reads views [a, e) as an array, `padded(total)` is the same source with
    zero (masked) views appended up to `total`. The runtime streams them, or reads them whole to run
    in memory; where they live is the source's business."""

    shape: tuple
    dtype: object

    def span(self, start: int, stop: int) -> np.ndarray: ...

    def padded(self, total: int) -> ViewSource: ...


def validate_images(images, patch_size: int):
    """[S,3,H,W] or [B,S,3,H,W] float images in [0, 1] -> 5-D (host numpy, the caller's jax Array, or a
    5-D `ViewSource`; a 5-D jax.ShapeDtypeStruct is checked by shape and dtype only)."""
    lazy = isinstance(images, (jax.Array, jax.ShapeDtypeStruct, ViewSource))
    arr = images if lazy else np.asarray(images)
    if arr.ndim == 4 and not isinstance(arr, ViewSource):
        arr = arr[None]
    if arr.ndim != 5 or arr.shape[2] != 3:
        raise ValueError(f"images must be [S,3,H,W] or [B,S,3,H,W] (RGB, channels first); got shape {images.shape}")
    h, w = arr.shape[-2:]
    if h % patch_size or w % patch_size:
        raise ValueError(f"image height and width must be multiples of {patch_size}; got {h}×{w}")
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        raise ValueError(f"images must be floating point in [0, 1]; got dtype {arr.dtype}")
    if isinstance(arr, np.ndarray) and arr.size and not (arr.min() >= -1e-3 and arr.max() <= 1 + 1e-3):
        raise ValueError(f"images must be finite and in [0, 1]; got values in [{arr.min():.3g}, {arr.max():.3g}]")
    return arr


def _mask(view_mask, shape):
    if view_mask is None:
        return np.ones(shape, np.float32)
    m = view_mask if isinstance(view_mask, jax.Array) else np.asarray(view_mask, np.float32)
    if m.shape != shape:
        raise ValueError(f"view_mask must be [B,S] = {shape}; got {m.shape}")
    return m.astype(jnp.float32)


@dataclasses.dataclass
class Prepared:
    inputs: Inputs  # padded, not yet placed
    images: object  # the validated images as given, [b, s, 3, H, W]
    opts: RunOptions

    @property
    def num_views(self) -> int:  # real views: outputs are cut back to these
        return self.images.shape[1]


def validate_query_points(query_points, batch: int, hw: tuple[int, int]):
    """[N, 2] or [B, N, 2] pixel (x, y) points of view 0 -> [batch, N, 2] host array (float64 kept
    under 64-bit JAX, else float32)."""
    q = np.asarray(query_points)
    if q.ndim == 2:
        q = np.broadcast_to(q[None], (batch, *q.shape))
    if q.ndim != 3 or q.shape[-1] != 2 or q.shape[0] != batch or q.shape[1] < 1:
        raise ValueError(f"query_points must be [N, 2] or [B={batch}, N, 2] pixel (x, y) coordinates in view 0; "
                         f"got shape {np.shape(query_points)}")
    if not np.issubdtype(q.dtype, np.number) or not np.isfinite(q).all():
        raise ValueError("query_points must be finite numbers (pixel x, y in view 0)")
    h, w = hw
    if (q < -0.5).any() or (q[..., 0] > w - 0.5).any() or (q[..., 1] > h - 0.5).any():
        raise ValueError(f"query_points must lie in the {w}×{h} model image (x in [0, {w - 1}], y in [0, {h - 1}])")
    keep64 = q.dtype == np.float64 and jax.config.jax_enable_x64
    return q.astype(np.float64 if keep64 else np.float32)


def check_call(model, mode: str, opts: ExecOptions, query_points=None) -> None:
    """Every rule that ties a call's mode and options to the model, checked once before anything runs."""
    cfg = model.config
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode != "predict" and not cfg.is_ttt:
        raise ValueError(f"localization needs a TTT model (mixer 'ttt') to {mode}; this model's global mixer is "
                         f"{cfg.mixer.kind!r}")
    opts.check_model(cfg.is_ttt, cfg.name, cfg.mixer.kind)
    if query_points is not None and cfg.track_head is None:
        raise ValueError(f"model {cfg.name!r} has no track head (VGG-T³ checkpoints have none; "
                         "VGGT-1B's has one): query_points need a model with a track head")
    if query_points is not None and (mode != "predict" or opts.stream_chunk is not None):
        raise ValueError("query_points (tracks) are predicted in memory or on a mesh: the tracker attends over "
                         "all views' feature maps at once, so it cannot stream, map or query")


def prepare(model, mode: str, images, opts: ExecOptions, *, stream_chunk=None, view_mask=None, scene=None,
            internals: bool = False, query_points=None) -> Prepared:
    """Validated (`images` as `validate_images` returns them), padded inputs and the traced options of
    one call; stream_chunk: the resolved minibatch (an int) or None (in memory)."""
    b, s = images.shape[:2]
    mask = _mask(view_mask, (b, s))
    data, views = parallel.mesh_multiples(opts.mesh)
    if b % data:
        raise ValueError(f"batch {b} does not split over the mesh's data axis ({data})")
    total = parallel.round_up(s, views * (stream_chunk or 1))
    if isinstance(images, ViewSource):
        padded, mask = images.padded(total), parallel.pad_mask(mask, total)
    else:
        padded, mask = parallel.pad_views(images, mask, total)
    run_opts = RunOptions(ttt_steps=resolve_steps(opts.ttt_steps, s), frames_chunk=opts.frames_chunk,
                          internals=internals, layout=parallel.Layout() if opts.mesh is not None else None)
    inp = Inputs(padded, mask)
    if query_points is not None:
        inp = dataclasses.replace(inp, query_points=validate_query_points(query_points, b, images.shape[-2:]))
    if mode == "query":
        inp = _query_inputs(model, scene, inp)
    return Prepared(inp, images, run_opts)


def _query_inputs(model, scene, inp: Inputs) -> Inputs:
    if len(scene.fast_weights) != model.config.aggregator.depth:
        raise ValueError(f"scene has {len(scene.fast_weights)} layers of fast weights; the model has "
                         f"{model.config.aggregator.depth} global layers")
    if scene.cam_tokens.shape[0] != inp.images.shape[0]:
        raise ValueError(f"scene batch {scene.cam_tokens.shape[0]} != query batch {inp.images.shape[0]}")
    return dataclasses.replace(inp, fast_weights=list(scene.fast_weights), map_cam_tokens=scene.cam_tokens)


def place(inp: Inputs, mesh) -> Inputs:
    """Inputs on the device (or sharded over the mesh's (data, views); scene parts replicated), explicitly."""
    if mesh is None:
        return jax.device_put(inp)
    views = NamedSharding(mesh, P("data", "views"))
    rep = NamedSharding(mesh, P())
    put = parallel.global_array  # one explicit transfer; per-process shards on multi-host meshes
    maybe = lambda a: None if a is None else put(a, rep)  # noqa: E731
    return Inputs(put(inp.images, views), put(inp.view_mask, views),
                  jax.tree.map(lambda a: put(a, rep), inp.fast_weights), maybe(inp.map_cam_tokens),
                  maybe(inp.query_points))


def _abstract(inp: Inputs, mesh) -> Inputs:
    """The inputs as shapes (sharded like `place` would put them): lowering without transfers."""
    spec = lambda a, sh=None: jax.ShapeDtypeStruct(np.shape(a), a.dtype, sharding=sh)  # noqa: E731
    if mesh is None:
        return jax.tree.map(spec, inp)
    views, rep = NamedSharding(mesh, P("data", "views")), NamedSharding(mesh, P())
    maybe = lambda a: None if a is None else spec(a, rep)  # noqa: E731
    return Inputs(spec(inp.images, views), spec(inp.view_mask, views), jax.tree.map(lambda a: spec(a, rep),
                  inp.fast_weights), maybe(inp.map_cam_tokens), maybe(inp.query_points))


def mesh_scope(mesh):
    return jax.set_mesh(mesh) if mesh is not None else contextlib.nullcontext()


def apply_in_memory(model, mode: str, prep: Prepared, mesh):
    """One jitted call of the whole network on placed inputs (a ViewSource is read whole first)."""
    inp = prep.inputs
    if isinstance(inp.images, ViewSource):
        inp = dataclasses.replace(inp, images=inp.images.span(0, inp.images.shape[1]))
    with mesh_scope(mesh):
        return _apply(model.graphdef, model.placed_state(mesh), place(inp, mesh), mode, prep.opts)


def lower(model, mode: str, images, options: ExecOptions | None = None, **kw):
    """The jitted apply of one in-memory call, lowered: `.compile()` gives XLA's cost and memory
    analysis and the HLO (benchmarks, the collectives test, budget). `images` may be a 5-D
    jax.ShapeDtypeStruct: then nothing is transferred (any N can be lowered). kw: the call's
    view_mask / scene / query_points / internals, or execution options."""
    call = {k: kw.pop(k) for k in ("view_mask", "scene", "query_points", "internals") if k in kw}
    opts = ExecOptions.build(options, **kw)
    check_call(model, mode, opts, call.get("query_points"))
    prep = prepare(model, mode, validate_images(images, model.config.patch_size), opts, **call)
    abstract = isinstance(prep.inputs.images, jax.ShapeDtypeStruct)
    inputs = _abstract(prep.inputs, opts.mesh) if abstract else place(prep.inputs, opts.mesh)
    with mesh_scope(opts.mesh):
        return _apply.lower(model.graphdef, model.placed_state(opts.mesh), inputs, mode, prep.opts)


def compiled_bytes(compiled) -> int:
    """Device bytes of one compiled program: arguments + outputs + temporaries − aliased."""
    m = compiled.memory_analysis()
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes)
