"""The one runtime: every way the network runs — predict, map, query, sharded, streamed, training.

    prepare   validate images and mask, pad the views to the mesh (and the stream minibatch) with
              masked views, one error for a batch that does not split over the mesh's data axis
    place     weights once per mesh or device (cached on the Model), inputs with explicit transfers
    forward   the traceable network for a mode; the jitted `_apply` and the training loss both call it
    run       prepare -> place -> one jitted apply (or the same network streamed over host
              minibatches, vggt3_jax.runtime.streaming) -> padding dropped

The precision policy is the config's (`ModelConfig.matmul_precision`), applied inside `forward`, so
inference and training trace the same matmuls.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from vggt3_jax import parallel
from vggt3_jax.config.options import FRAMES_CHUNK, INFER_TTT_STEPS, RunOptions, resolve_steps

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
    cfg, agg = module.config, module.aggregator
    last, hw = cfg.aggregator.depth - 1, inp.images.shape[-2:]
    with jax.default_matmul_precision(cfg.matmul_precision):
        if mode == "query":
            layers, _ = agg(inp.images, opts, inp.view_mask, inp.fast_weights, first_view=False)
            q_cam = layers[last][:, :, 0]
            cam = jnp.concatenate([inp.map_cam_tokens.astype(q_cam.dtype), q_cam], axis=1)
            s_map = inp.map_cam_tokens.shape[1]
            mask = jnp.concatenate([jnp.ones(cam.shape[:1] + (s_map,), inp.view_mask.dtype), inp.view_mask], 1)
            preds = module.heads(layers, hw, opts, cam_tokens=cam, view_mask=mask)
            preds["pose_enc"] = preds["pose_enc"][:, s_map:]
            preds["pose_enc_list"] = [p[:, s_map:] for p in preds["pose_enc_list"]]
            extras = {"cam_tokens": cam}
        else:
            layers, weights = agg(inp.images, opts, inp.view_mask)
            preds = module.heads(layers, hw, opts, view_mask=inp.view_mask)
            extras = {"fast_weights": weights, "cam_tokens": layers[last][:, :, 0]} if mode == "map" else {}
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


def validate_images(images, patch_size: int):
    """[S,3,H,W] or [B,S,3,H,W] float images in [0, 1] -> 5-D (host numpy or the caller's jax Array;
    a 5-D jax.ShapeDtypeStruct is checked by shape and dtype only; on-disk images, a `store.DiskArray`
    [S,3,H,W] as `load_images_to` writes, become a `store.PaddedViews` read only when streamed)."""
    from vggt3_jax.io.store import DiskArray, PaddedViews

    if isinstance(images, DiskArray):
        images = PaddedViews(images, len(images))
    arr = images if isinstance(images, (jax.Array, jax.ShapeDtypeStruct, PaddedViews)) else np.asarray(images)
    if arr.ndim == 4:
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


def prepare(model, mode: str, images, *, view_mask=None, mesh=None, stream_chunk=None, ttt_steps=INFER_TTT_STEPS,
            frames_chunk: int = FRAMES_CHUNK, scene=None, internals: bool = False, query_points=None) -> Prepared:
    """Validated, padded inputs and the run options of one call."""
    cfg = model.config
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode != "predict" and cfg.mixer.kind != "ttt":
        raise ValueError(f"localization needs a TTT model (mixer 'ttt') to {mode}; this model's global mixer is "
                         f"{cfg.mixer.kind!r}")
    if stream_chunk is not None and cfg.mixer.kind != "ttt":
        raise ValueError(f"stream_chunk needs a TTT model: a {cfg.mixer.kind!r} global mixer attends over all "
                         "views at once and cannot stream; run it in memory or sharded (mesh=)")
    if stream_chunk is not None and (isinstance(stream_chunk, bool) or not isinstance(stream_chunk, int)
                                     or stream_chunk < 1):
        raise ValueError(f"stream_chunk must be a positive number of views or 'auto', got {stream_chunk!r}")
    images = validate_images(images, cfg.patch_size)
    b, s = images.shape[:2]
    mask = _mask(view_mask, (b, s))
    data, views = parallel.mesh_multiples(mesh)
    if b % data:
        raise ValueError(f"batch {b} does not split over the mesh's data axis ({data})")
    padded, mask = parallel.pad_views(images, mask, parallel.round_up(s, views * (stream_chunk or 1)))
    opts = RunOptions(ttt_steps=resolve_steps(ttt_steps, s), frames_chunk=frames_chunk, internals=internals,
                      layout=parallel.Layout() if mesh is not None else None)
    inp = Inputs(padded, mask)
    if query_points is not None:
        inp = dataclasses.replace(inp, query_points=_track_inputs(model, mode, stream_chunk, query_points, images))
    if mode == "query":
        inp = _query_inputs(model, scene, inp)
    return Prepared(inp, images, opts)


def _track_inputs(model, mode: str, stream_chunk, query_points, images):
    if model.config.track_head is None:
        raise ValueError(f"model {model.config.name!r} has no track head (VGG-T³ checkpoints have none; "
                         "VGGT-1B's has one): query_points need a model with a track head")
    if mode != "predict" or stream_chunk is not None:
        raise ValueError("query_points (tracks) are predicted in memory or on a mesh: the tracker attends over "
                         "all views' feature maps at once, so it cannot stream, map or query")
    return validate_query_points(query_points, images.shape[0], images.shape[-2:])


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


def mesh_scope(mesh):
    return jax.set_mesh(mesh) if mesh is not None else contextlib.nullcontext()


def run(model, mode: str, images, *, mesh=None, stream_chunk=None, stats: dict | None = None, sink=None, **kw):
    """One call of the network -> (predictions with padding dropped and `images`, extras).

    stream_chunk: views per device per streamed step, or "auto" (`budget.choose_chunk`: the largest that
    fits the device's free memory, or in memory when all fits; `memory_budget=` bytes overrides the free
    memory). stats (streaming): receives `peak_device_bytes`, the largest compiled memory analysis of any
    step run, and `stream_chunk`, the minibatch used. sink (`sink.OutputSink`, one scene): the dense
    per-view outputs are written to it (as they are produced when streaming) and returned as its
    DiskArrays; pose_enc stays in memory. host_offload (streaming): where the tokens wait between
    passes, "auto" | "pinned_host" | "numpy" (`streaming.offload_kind`).
    """
    memory_budget, host_offload = kw.pop("memory_budget", None), kw.pop("host_offload", "auto")
    if stream_chunk == "auto" and kw.get("query_points") is not None:
        _track_inputs(model, mode, stream_chunk, kw["query_points"], validate_images(images, model.config.patch_size))
    if stream_chunk == "auto":
        from vggt3_jax.runtime.budget import choose_chunk

        stream_chunk = choose_chunk(model, mode, validate_images(images, model.config.patch_size), mesh=mesh,
                                    budget=memory_budget, **kw)
    if stats is not None:
        stats["stream_chunk"] = stream_chunk
    prep = prepare(model, mode, images, mesh=mesh, stream_chunk=stream_chunk, **kw)
    if stream_chunk is not None:
        from vggt3_jax.runtime.streaming import stream

        preds, extras = stream(model, mode, prep.inputs, stream_chunk, prep.opts, mesh, stats, sink, host_offload)
    else:
        inp = prep.inputs
        if hasattr(inp.images, "disk"):  # on-disk images, run in memory: read them whole
            inp = dataclasses.replace(inp, images=np.asarray(inp.images))
        with mesh_scope(mesh):
            preds, extras = _apply(model.graphdef, model.placed_state(mesh), place(inp, mesh), mode, prep.opts)
    s = prep.num_views
    preds = parallel.drop_padding(preds, s)
    if sink is not None:
        sink.put_all({k: v for k, v in parallel.gather(preds).items() if k != "pose_enc"})
        preds = {k: v for k, v in preds.items() if k in ("pose_enc", "pose_enc_list")} | sink.arrays()
    if "layers" in extras:
        extras["layers"] = {i: t[:, :s] for i, t in extras["layers"].items()}
    if "cam_tokens" in extras:  # query: [mapping; query] tokens, the query part padded
        s_map = 0 if prep.inputs.map_cam_tokens is None else prep.inputs.map_cam_tokens.shape[1]
        extras["cam_tokens"] = extras["cam_tokens"][:, :s_map + s]
    if mode == "map":
        extras["ttt_steps"] = prep.opts.ttt_steps
    preds["images"] = prep.images
    return preds, extras


def lower(model, mode: str, images, *, mesh=None, **kw):
    """The jitted apply of one in-memory call, lowered: `.compile()` gives XLA's cost and memory
    analysis and the HLO (benchmarks, the collectives test, budget). `images` may be a 5-D
    jax.ShapeDtypeStruct: then nothing is transferred (any N can be lowered)."""
    prep = prepare(model, mode, images, mesh=mesh, **kw)
    if isinstance(prep.inputs.images, jax.ShapeDtypeStruct):
        inputs = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), prep.inputs)
        if mesh is not None:
            views, rep = NamedSharding(mesh, P("data", "views")), NamedSharding(mesh, P())
            shard = lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh)  # noqa: E731
            inputs = Inputs(shard(inputs.images, views), shard(inputs.view_mask, views),
                            jax.tree.map(lambda a: shard(a, rep), inputs.fast_weights),
                            None if inputs.map_cam_tokens is None else shard(inputs.map_cam_tokens, rep),
                            None if inputs.query_points is None else shard(inputs.query_points, rep))
    else:
        inputs = place(prep.inputs, mesh)
    with mesh_scope(mesh):
        return _apply.lower(model.graphdef, model.placed_state(mesh), inputs, mode, prep.opts)
