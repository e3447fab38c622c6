"""Single-device streaming of VGG-T³ for N views beyond device memory (optionally per device of a mesh).

Per layer, views pass through the device in minibatches of `chunk` views while the tokens of all
views wait in host memory. The TTT layer needs its fast-weight gradient over *all* tokens, which is a
sum, so each inner step is one pass over the minibatches accumulating G, followed by one update; the
apply is one more pass. Only the layers the heads read are kept (on the host). Peak device memory is
set by the minibatch, not by N. The last minibatch is padded with masked views (zero rates: they add
exactly nothing), so every pass reuses one compiled shape.

Softmax mixers cannot stream: every query needs every key at once.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from . import parallel
from .ops import ttt
from .ops.rope import patch_positions

_TOKENS = ("batch", "views", None, None)



@functools.partial(jax.jit, static_argnames=("gd", "first_view", "mesh"))
def _embed(gd, st, images, first_view: bool, mesh):
    with parallel.maybe_mesh(mesh):
        return nnx.merge(gd, st).embed(images, first_view)[0]


@functools.partial(jax.jit, static_argnames=("gd", "mesh"))
def _frame(gd, st, tokens, pos, mesh):
    with parallel.maybe_mesh(mesh):
        b, s, p, c = tokens.shape
        blk = nnx.merge(gd, st)
        out = blk(tokens.reshape(b * s, p, c), jnp.broadcast_to(pos, (b * s, p, 2))).reshape(b, s, p, c)
        return parallel.constrain(out, *_TOKENS)


def _project(blk, tokens, pos, grid):
    b, s, p, c = tokens.shape
    x = tokens.reshape(b, s * p, c)
    pos = jnp.broadcast_to(jnp.tile(pos, (s, 1)), (b, s * p, 2))
    return x, blk.attn.project(blk.norm1(x), pos, grid)


@functools.partial(jax.jit, static_argnames=("gd", "grid", "mesh"))
def _grad(gd, st, tokens, pos, mask, w, grid, mesh):
    """The fast-weight gradient of one minibatch (summed over its tokens and, under a mesh, devices)."""

    def local(blk, tok, m, *fw):
        _, (q, k, v, rates) = _project(blk, tok, pos, (tok.shape[1], *grid))
        tm = jnp.repeat(m, tok.shape[2], axis=1)[..., None]
        g = ttt.inner_grad(ttt.FastWeights(*fw), k, v, ttt.Rates(*(r * tm for r in rates)))
        return tuple(parallel.psum_views(g)) if mesh is not None else tuple(g)

    blk = nnx.merge(gd, st)
    if mesh is None:
        return ttt.FastWeights(*local(blk, tokens, mask, *w))
    with parallel.maybe_mesh(mesh):
        wn = ("batch", None, None, None)
        return ttt.FastWeights(*parallel.shard_module_call(blk, local, (tokens, mask, *w),
                                                          (_TOKENS, ("batch", "views"), wn, wn, wn), (wn,) * 3))


@functools.partial(jax.jit, static_argnames=("gd", "grid", "mesh"))
def _apply(gd, st, tokens, pos, w, grid, mesh):
    with parallel.maybe_mesh(mesh):
        blk = nnx.merge(gd, st)
        b, s, p, c = tokens.shape
        x, (q, _, _, _) = _project(blk, tokens, pos, (s, *grid))
        out = blk.finish(x, blk.attn.output(w, q)).reshape(b, s, p, c)
        return parallel.constrain(out, *_TOKENS)


@functools.partial(jax.jit, static_argnames=("norm_kw",))
def _update(w, g, ref, norm_kw):
    return ttt.muon_update(w, g, ref, **dict(norm_kw))


@functools.partial(jax.jit, static_argnames=("gd", "hw", "frames_chunk", "mesh"))
def _dpt_heads(gd, st, layers, hw, frames_chunk: int, mesh):
    with parallel.maybe_mesh(mesh):
        model = nnx.merge(gd, st)
        out = {}
        from .nn.vggt import _dpt

        psi = model.aggregator.patch_start_idx
        if model.config.depth_head:
            out["depth"], out["depth_conf"] = _dpt(model.depth_head, layers, hw, psi, frames_chunk)
        if model.config.point_head:
            out["world_points"], out["world_points_conf"] = _dpt(model.point_head, layers, hw, psi, frames_chunk)
        return out


@functools.partial(jax.jit, static_argnames=("gd",))
def _camera(gd, st, cam_tokens, view_mask):
    model = nnx.merge(gd, st)
    pose_list = model.camera_head(cam_tokens, view_mask=view_mask)
    return {"pose_enc": pose_list[-1], "pose_enc_list": pose_list}


class _Host:
    """Minibatches of a [b, N, ...] array kept on the host; each goes to the device when needed."""

    def __init__(self, sharding):
        self.sharding = sharding

    def up(self, x):
        return jnp.asarray(x) if self.sharding is None else parallel.global_array(x, self.sharding)

    def down(self, x):
        return np.asarray(x) if self.sharding is None else parallel.gather(x)


def stream_forward(model, images, *, chunk: int, ttt_steps: int, view_mask=None, frames_chunk: int = 8,
                   mesh=None) -> dict:
    """The forward of `model` (a TTT model) with views streamed in minibatches of `chunk` views
    (per device of `mesh`, if given). Equals the in-memory forward."""
    cfg = model.config
    if cfg.mixer.kind != "ttt":
        raise ValueError(f"stream_chunk needs a TTT model: a {cfg.mixer.kind!r} global mixer attends over all "
                         "views at once and cannot stream; run it in memory or sharded (mesh=)")
    if chunk < 1:
        raise ValueError(f"stream_chunk must be a positive number of views, got {chunk}")
    module = model.module
    agg = module.aggregator
    b, s, _, hh, ww = images.shape
    per_step = chunk * (mesh.shape["views"] if mesh is not None else 1)
    total = -(-s // per_step) * per_step
    padded, mask = parallel.pad_views(jnp.asarray(images), view_mask, total)
    padded, mask = np.asarray(padded), np.asarray(mask)
    host = _Host(None if mesh is None else NamedSharding(mesh, P("data", "views")))
    grid = (hh // cfg.patch_size, ww // cfg.patch_size, agg.patch_start_idx)
    pos = jnp.asarray(patch_positions(*grid))
    spans = [(j, j + per_step) for j in range(0, total, per_step)]
    gd, st = nnx.split(agg)
    tokens = [host.down(_embed(gd, st, host.up(padded[:, a:e]), a == 0, mesh)) for a, e in spans]
    kept = {}
    for i in range(cfg.aggregator.depth):
        fgd, fst = nnx.split(agg.frame_blocks[i])
        tokens = [host.down(_frame(fgd, fst, host.up(t), pos, mesh)) for t in tokens]
        frame_out = tokens if i in agg.kept_layers else None
        tokens = _global_layer(agg.global_blocks[i], tokens, mask, spans, pos, grid, ttt_steps, host, mesh)
        if frame_out is not None:
            kept[i] = [np.concatenate([f, t], axis=-1) for f, t in zip(frame_out, tokens)]
    return _heads(module, kept, mask, spans, (hh, ww), frames_chunk, host, mesh, s)


def _global_layer(blk, tokens, mask, spans, pos, grid, steps, host, mesh):
    gd, st = nnx.split(blk)
    b = tokens[0].shape[0]
    w = blk.attn.initial_weights(b, jnp.promote_types(tokens[0].dtype, jnp.float32))
    ref = ttt.FastWeights(*(ttt.col_norms(t) for t in w))
    norm_kw = tuple(sorted(blk.attn.update_kw().items()))
    for _ in range(steps):
        g = None
        for t, (a, e) in zip(tokens, spans):
            part = _grad(gd, st, host.up(t), pos, host.up(mask[:, a:e]), w, grid, mesh)
            g = part if g is None else jax.tree.map(jnp.add, g, part)
        w = _update(w, g, ref, norm_kw)
    return [host.down(_apply(gd, st, host.up(t), pos, w, grid, mesh)) for t in tokens]


def _heads(module, kept, mask, spans, hw, frames_chunk, host, mesh, s):
    cfg = module.config
    gd, st = nnx.split(module)
    out = {}
    if cfg.camera_head:
        last = np.concatenate([c[:, :, 0] for c in kept[cfg.aggregator.depth - 1]], axis=1)
        out.update(_camera(gd, st, jnp.asarray(last), jnp.asarray(mask)))
    dense = [_dpt_heads(gd, st, {i: host.up(kept[i][j]) for i in kept}, hw, frames_chunk, mesh)
             for j in range(len(spans))]
    for k in dense[0]:
        out[k] = jnp.asarray(np.concatenate([host.down(d[k]) for d in dense], axis=1))
    out = parallel.drop_padding(out, s)
    return out



def _bytes(compiled) -> int:
    m = compiled.memory_analysis()
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes)


def device_bytes(model, images_shape, *, chunk: int, frames_chunk: int = 8) -> int:
    """XLA's peak device memory of the largest streamed step (one minibatch of `chunk` views), in bytes.

    Weights, the minibatch's inputs/outputs and temporaries; independent of the total view count.
    """
    cfg, module = model.config, model.module
    agg = module.aggregator
    b, _, _, hh, ww = images_shape
    grid = (hh // cfg.patch_size, ww // cfg.patch_size, agg.patch_start_idx)
    p, c = grid[2] + grid[0] * grid[1], cfg.aggregator.embed_dim
    dt = jnp.float32
    sds = jax.ShapeDtypeStruct
    tok, pos = sds((b, chunk, p, c), dt), sds((p, 2), jnp.int32)
    blk = agg.global_blocks[0]
    w = jax.eval_shape(lambda: blk.attn.initial_weights(b, dt))
    gd, st = nnx.split(agg)
    fgd, fst = nnx.split(agg.frame_blocks[0])
    bgd, bst = nnx.split(blk)
    mgd, mst = nnx.split(module)
    layers = {i: sds((b, chunk, p, 2 * c), dt) for i in agg.kept_layers}
    steps = [
        _embed.lower(gd, st, sds((b, chunk, 3, hh, ww), dt), True, None),
        _frame.lower(fgd, fst, tok, pos, None),
        _grad.lower(bgd, bst, tok, pos, sds((b, chunk), dt), w, grid, None),
        _apply.lower(bgd, bst, tok, pos, w, grid, None),
        _dpt_heads.lower(mgd, mst, layers, (hh, ww), frames_chunk, None),
    ]
    return max(_bytes(s.compile()) for s in steps)
