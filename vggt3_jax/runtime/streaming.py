"""The same network run over host minibatches of views: VGG-T³ for N views beyond device memory.

Per layer, views pass through the device(s) in minibatches while the tokens of all views wait in
host memory: pinned host memory where the backend has it (`jax.device_put` to the `pinned_host`
memory kind: the copy is asynchronous and each device's shard stays on its own host, so several
processes never gather the tokens), else host numpy copies. Every step is a module's own method
(`Aggregator.embed`, `frame_step`, `global_grad`, `global_step`, `VGGT.camera`, `VGGT.dense`) jitted
on that module's split state. The TTT fit is `FastWeightAttention.fit` with a gradient function
that sums the minibatches' gradients (the fit is a sum over tokens), followed by one update; the
apply is one more pass. Only the layers the heads read are kept, and every output leaves the device
as it is produced. The last minibatch is padded with masked views (the runtime pads to a multiple of
the minibatch), so every pass reuses one compiled shape. On a mesh, each device streams its own
share of every minibatch.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from vggt3_jax import parallel
from vggt3_jax.config.options import MixArgs, RunOptions
from vggt3_jax.io.store import PaddedViews, Spill
from vggt3_jax.nn.aggregator import frame_step, global_grad, global_step
from vggt3_jax.ops import ttt
from vggt3_jax.ops.rope import patch_positions
from vggt3_jax.runtime import mesh_scope


@functools.partial(jax.jit, static_argnames=("fn", "graphdef", "static", "precision"))
def _step(fn, graphdef, state, args, static, precision):
    """fn(module, *args, *static) for one module's split state, jitted once per shape."""
    with jax.default_matmul_precision(precision):
        return fn(nnx.merge(graphdef, state), *args, *static)


def _embed(agg, images, first_view, layout):
    return agg.embed(images, first_view, layout)[0]


def _mix(mask_bs, w, grid, opts, p):
    return MixArgs(token_mask=jnp.repeat(mask_bs, p, axis=1), fast_weights=w, grid=grid, opts=opts)


def _grad(block, tokens, pos, mask, w, grid, opts):
    return global_grad(block, tokens, pos, _mix(mask, None, grid, opts, tokens.shape[2]), w)


def _apply(block, tokens, pos, mask, w, grid, opts):
    return global_step(block, tokens, pos, _mix(mask, w, grid, opts, tokens.shape[2]))[0]


def _update(attn, w, g, ref):
    return ttt.muon_update(w, g, ref, **attn.update_kw())


def _camera(module, cam, mask):
    return module.camera(cam, mask)


@jax.jit  # jitted, not eager: an eager slice transfers its indices to the device
def _camera_tokens(frame_out, global_out):
    return jnp.concatenate([frame_out[:, :, 0], global_out[:, :, 0]], axis=-1)


def _dense(module, pairs, hw, opts):  # the heads read [frame; global] of each kept layer
    return module.dense({i: jnp.concatenate(p, axis=-1) for i, p in pairs.items()}, hw, opts)


def offload_kind(mesh, sink=None, requested: str = "auto") -> str:
    """Where the tokens wait: "pinned_host" where every device has that memory and no sink spills them
    to disk, else "numpy" (forced either way by `requested`)."""
    if requested not in ("auto", "pinned_host", "numpy"):
        raise ValueError(f"host_offload must be 'auto', 'pinned_host' or 'numpy', got {requested!r}")
    devices = jax.local_devices() if mesh is None else mesh.local_devices
    pinned = sink is None and all("pinned_host" in {m.kind for m in d.addressable_memories()} for d in devices)
    if requested == "pinned_host" and not pinned:
        raise ValueError("host_offload='pinned_host': this backend has no pinned host memory"
                         + (" (or an output sink spills the tokens to disk)" if sink is not None else ""))
    return "pinned_host" if (pinned and requested != "numpy") else "numpy"


class _Device:
    """Minibatch transfers (explicit, multi-host safe) and jitted module steps, with the peak device
    memory XLA assigns to any step run (compiled memory analysis) recorded in `peak_bytes`."""

    def __init__(self, mesh, precision: str, measure: bool, offload: str = "numpy"):
        self.mesh, self.precision, self.measure, self.peak_bytes = mesh, precision, measure, 0
        self.offload = offload
        self.sharding = None if mesh is None else NamedSharding(mesh, P("data", "views"))
        self._compiled = {}

    def up(self, x):
        if isinstance(x, jax.Array):  # kept in pinned host memory: back to device memory, same shards
            return jax.device_put(x, x.sharding.with_memory_kind("device"))
        return jax.device_put(x) if self.sharding is None else parallel.global_array(x, self.sharding)

    def down(self, x):
        return parallel.gather(x)

    def host(self, h) -> np.ndarray:
        """A kept result as numpy (every process gets it whole)."""
        return parallel.gather(self.up(h)) if isinstance(h, jax.Array) else np.asarray(h)

    def keep(self, x):
        """A device result the next passes need: to pinned host memory, or a host numpy copy."""
        if self.offload == "pinned_host":
            return jax.device_put(x, x.sharding.with_memory_kind("pinned_host"))
        return self.down(x)

    def run(self, fn, module, *args, static=()):
        gd, st = nnx.split(module)
        if not self.measure:
            return _step(fn, gd, st, args, static, self.precision)
        key = (fn, gd, static, str(jax.tree.map(lambda a: (a.shape, a.dtype, getattr(a, "sharding", None)),
                                                (st, args))))
        if key not in self._compiled:
            self._compiled[key] = _step.lower(fn, gd, st, args, static, self.precision).compile()
            self.peak_bytes = max(self.peak_bytes, compiled_bytes(self._compiled[key]))
        return self._compiled[key](st, args)

    def replicated(self, x):
        if self.mesh is None:
            return jax.device_put(x)
        return parallel.global_array(x, NamedSharding(self.mesh, P()))


def compiled_bytes(compiled) -> int:
    """Device bytes of one compiled program: arguments + outputs + temporaries − aliased."""
    m = compiled.memory_analysis()
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes)


def stream(model, mode: str, inp, chunk: int, opts: RunOptions, mesh=None, stats: dict | None = None,
           sink=None, host_offload: str = "auto"):
    """(predictions, extras) of `forward(mode)` with views streamed `chunk` per device at a time.

    inp: the runtime's padded host inputs (views a multiple of chunk × the mesh's views axis; images
    may be on disk, a `store.PaddedViews`). Outputs are host numpy arrays. stats (a dict) receives
    `peak_device_bytes`. sink (a `sink.OutputSink`): the dense outputs go to it as each minibatch
    leaves the device (they are not returned), and the tokens kept between layers to its scratch
    folder, so host memory holds a few minibatches whatever the number of views. host_offload: where
    the tokens wait ("auto": `offload_kind`; stats receives `host_offload`, the one used).
    """
    cfg = model.config
    module = nnx.merge(model.graphdef, model.placed_state(mesh))
    agg = module.aggregator
    offload = offload_kind(mesh, sink, host_offload)
    dev = _Device(mesh, cfg.matmul_precision, stats is not None, offload)
    host = Spill(None if sink is None else sink.scratch)
    mask = parallel.gather(inp.view_mask)
    images = inp.images if isinstance(inp.images, PaddedViews) else parallel.gather(inp.images)
    b, total, _, hh, ww = images.shape
    per_step = chunk * parallel.mesh_multiples(mesh)[1]
    spans = [(j, j + per_step) for j in range(0, total, per_step)]
    grid = (per_step, hh // cfg.patch_size, ww // cfg.patch_size, agg.patch_start_idx)
    pos = jax.device_put(np.asarray(patch_positions(*grid[1:])))
    first = mode != "query"
    up = lambda h: dev.up(h if isinstance(h, jax.Array) else host.get(h))  # noqa: E731
    with mesh_scope(mesh):
        tokens = [host.put(f"tokens{j}", dev.keep(dev.run(_embed, agg, dev.up(images[:, a:e]),
                                                          static=(first and a == 0, opts.layout))))
                  for j, (a, e) in enumerate(spans)]
        kept, weights, cam = {}, [], []
        for i in range(cfg.aggregator.depth):
            fblk, gblk = agg.frame_blocks[i], agg.global_blocks[i]
            tokens = [host.put(f"tokens{j}", dev.keep(dev.run(frame_step, fblk, up(t), pos, static=(opts,))))
                      for j, t in enumerate(tokens)]
            w = inp.fast_weights[i] if mode == "query" else _fit(dev, gblk, tokens, up, mask, spans, pos, grid, opts)
            weights.append(w)
            if i in agg.kept_layers:
                kept[i] = []
            for j, (t, (a, e)) in enumerate(zip(tokens, spans)):
                x = up(t)
                out = dev.run(_apply, gblk, x, pos, dev.up(mask[:, a:e]), w, static=(grid, opts))
                out_h = dev.keep(out)
                if i in kept:  # the heads read [frame; global] of the kept layers (own files when spilled)
                    kept[i].append((host.put(f"layer{i}_{j}_frame", t), host.put(f"layer{i}_{j}_global", out_h)))
                if i == cfg.aggregator.depth - 1:  # the camera head's [frame; global] camera tokens, small
                    cam.append(dev.down(_camera_tokens(x, out)))
                tokens[j] = host.put(f"tokens{j}", out_h)
        preds, extras = _heads(dev, module, mode, kept, cam, up, mask, spans, (hh, ww), opts, inp, sink)
    if mode == "map":
        extras["fast_weights"] = weights
    if opts.internals:
        extras["layers"] = {i: np.concatenate([np.concatenate([dev.host(f), dev.host(g)], -1) for f, g in v], axis=1)
                            for i, v in kept.items()}
    if stats is not None:
        stats["peak_device_bytes"], stats["host_offload"] = dev.peak_bytes, offload
    return preds, extras


def _fit(dev, blk, tokens, up, mask, spans, pos, grid, opts):
    """FastWeightAttention.fit with G summed over the host minibatches (one pass per inner step)."""
    b = tokens[0].shape[0]
    attn = blk.attn

    def grad_fn(w):
        g = None
        for t, (a, e) in zip(tokens, spans):
            part = dev.run(_grad, blk, up(t), pos, dev.up(mask[:, a:e]), w, static=(grid, opts))
            g = part if g is None else jax.tree.map(jnp.add, g, part)
        return g

    def update(w, g, ref):
        return dev.run(_update, attn, w, g, ref)

    dtype = jnp.promote_types(tokens[0].dtype, jnp.float32)  # tokens: arrays or DiskArrays, both have a dtype
    return attn.fit(grad_fn, b, dtype, opts.ttt_steps, update=update)


def _heads(dev, module, mode, kept, cam_parts, up, mask, spans, hw, opts, inp, sink):
    cfg = module.config
    preds, extras = {}, {}
    if cfg.camera_head:
        cam = np.concatenate(cam_parts, axis=1)
        cam_mask = mask
        if mode == "query":
            map_cam = np.asarray(inp.map_cam_tokens).astype(cam.dtype)
            cam = np.concatenate([map_cam, cam], axis=1)
            cam_mask = np.concatenate([np.ones(map_cam.shape[:2], mask.dtype), mask], axis=1)
        # the camera head attends over all views' camera tokens: one [b, N, 2C] step
        out = dev.down(dev.run(_camera, module, dev.replicated(cam), dev.replicated(cam_mask)))
        s_map = cam.shape[1] - mask.shape[1]
        preds["pose_enc"] = out["pose_enc"][:, s_map:]
        preds["pose_enc_list"] = [p[:, s_map:] for p in out["pose_enc_list"]]
        if mode != "predict":
            extras["cam_tokens"] = cam
    dense = []
    for j, (a, _) in enumerate(spans):
        d = dev.down(dev.run(_dense, module, {i: (up(kept[i][j][0]), up(kept[i][j][1])) for i in kept},
                             static=(hw, opts)))
        if sink is None:
            dense.append(d)
        else:  # straight to disk: nothing of it stays in memory
            for k, v in d.items():
                sink.put(k, a, v)
    for k in (dense[0] if dense else {}):
        preds[k] = np.concatenate([d[k] for d in dense], axis=1)
    return preds, extras
