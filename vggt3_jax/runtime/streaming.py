"""The same network scheduled over host minibatches of views: VGG-T³ for N views beyond device memory.

Only scheduling lives here. The layer loop is the aggregator's own (`nn.aggregator.aggregate`); this
module supplies its stages (`_Streamed`) as passes of jitted module steps over the minibatches, and
schedules the heads (`VGGT.camera` over all views' camera tokens, its passes through host memory
from VIEWS_PER_STEP views: `runtime.camera_steps`; `VGGT.dense` per minibatch) into the caller's sink.
Per layer the tokens of all views wait in host memory between passes: pinned host memory where the
backend has it (`jax.device_put` to the `pinned_host` memory kind: the copy is asynchronous and each
device's shard stays on its own host, so processes never gather the tokens), else host numpy copies,
or files in the sink's scratch folder. The TTT fit is `FastWeightAttention.fit` with a gradient
function that sums the minibatches' gradients (the fit is a sum over tokens); the apply is one more
pass. The last minibatch is padded with masked views (the runtime pads to a multiple of the
minibatch), so every pass reuses one compiled shape. On a mesh, each device streams its own share of
every minibatch.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from vggt3_jax import parallel
from vggt3_jax.config.options import HOST_OFFLOAD, RunOptions
from vggt3_jax.io.journal import fault
from vggt3_jax.io.store import Spill, is_lazy
from vggt3_jax.nn import camera_head
from vggt3_jax.nn.aggregator import (
    aggregate,
    camera_tokens,
    frame_step,
    global_grad,
    global_step,
    layer_output,
    mix_args,
)
from vggt3_jax.nn.ttt_attention import FastWeightAttention
from vggt3_jax.ops import ttt
from vggt3_jax.ops.rope import patch_positions
from vggt3_jax.runtime.camera_steps import HostViews
from vggt3_jax.runtime.core import ViewSource, compiled_bytes, mesh_scope


@functools.partial(jax.jit, static_argnames=("fn", "graphdef", "static", "precision"))
def _step(fn, graphdef, state, args, static, precision):
    """fn(module, *args, *static) for one module's split state, jitted once per shape."""
    with jax.default_matmul_precision(precision):
        return fn(nnx.merge(graphdef, state), *args, *static)


def _embed(agg, images, first_view, layout):
    return agg.embed(images, first_view, layout)[0]


def _grad(block, tokens, pos, mask, w, grid, opts):
    return global_grad(block, tokens, pos, mix_args(mask, None, grid, opts), w)


def _mix(block, tokens, pos, mask, w, grid, opts):
    return global_step(block, tokens, pos, mix_args(mask, w, grid, opts))[0]


def _update(attn, w, g, ref):
    return ttt.muon_update(w, g, ref, **attn.update_kw())


def _camera(module, cam, mask, map_cam):
    return module.camera(cam, mask, map_cam)


def _camera_head(dev, module, cam, mask, map_cam):
    """The camera head over every view: one step, or from VIEWS_PER_STEP views (with the mapping views
    of a localization) its passes streamed through host memory (`HostViews`)."""
    map_cam = None if map_cam is None else np.asarray(map_cam)
    if cam.shape[1] + (0 if map_cam is None else map_cam.shape[1]) >= camera_head.VIEWS_PER_STEP:
        return module.camera(cam, mask, map_cam, views=HostViews(dev, module.camera_head))
    out, cam_all = dev.run(_camera, module, dev.replicated(cam), dev.replicated(mask),
                           None if map_cam is None else dev.replicated(map_cam))
    return dev.down(out), dev.down(cam_all)


@jax.jit  # jitted, not eager: an eager slice transfers its indices to the device
def _camera_tokens(frame_out, global_out):
    return camera_tokens(frame_out, global_out)


def _dense(module, pairs, hw, opts):
    return module.dense({i: layer_output(*p) for i, p in pairs.items()}, hw, opts)


def offload_kind(mesh, scratch: str | None = None, requested: str = "auto") -> str:
    """Where the tokens wait: "pinned_host" where every device has that memory and no scratch folder
    takes them, else "numpy" (forced either way by `requested`)."""
    if requested not in HOST_OFFLOAD:
        raise ValueError(f"host_offload must be one of {HOST_OFFLOAD}, got {requested!r}")
    devices = jax.local_devices() if mesh is None else mesh.local_devices
    pinned = scratch is None and all("pinned_host" in {m.kind for m in d.addressable_memories()} for d in devices)
    if requested == "pinned_host" and not pinned:
        raise ValueError("host_offload='pinned_host': this backend has no pinned host memory"
                         + (" (or the output sink spills the tokens to a scratch folder)" if scratch else ""))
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


def stream(model, mode: str, inp, chunk: int, opts: RunOptions, mesh=None, stats: dict | None = None,
           sink=None, host_offload: str = "auto", progress: bool = False):
    """(predictions, extras) of `forward(mode)` with views streamed `chunk` per device at a time.

    inp: the runtime's padded host inputs (views a multiple of chunk × the mesh's views axis; images
    anything with `shape`, `dtype` and view slices `images[:, a:e]`). The camera outputs are returned
    as host numpy arrays; the dense per-view outputs go to `sink.put(key, first_view, block)` as
    each minibatch leaves the device. stats (a dict) receives `peak_device_bytes` and `host_offload`.
    sink.scratch: a folder for the tokens kept between layers (host memory then holds a few minibatches
    whatever the number of views), or None: they wait in host memory, pinned host memory where every
    device has it, numpy copies otherwise (host_offload forces either). progress: a bar over the layers
    (each one pass per minibatch, and the TTT fit's) and one over the dense heads' minibatches.
    """
    cfg = model.config
    module = nnx.merge(model.graphdef, model.placed_state(mesh))
    scratch = sink.scratch
    offload = offload_kind(mesh, scratch, host_offload)
    dev = _Device(mesh, cfg.matmul_precision, stats is not None, offload)
    journal = _journal(getattr(sink, "journal", None) if scratch else None, chunk)
    stages = _Streamed(dev, Spill(scratch), inp, chunk, mesh, opts, first_view=mode != "query", journal=journal)
    progress = progress and jax.process_index() == 0  # one process draws the bars
    bar = tqdm(total=cfg.aggregator.depth, desc=f"streaming {len(stages.spans)} minibatches", unit="layer",
               disable=not progress, leave=False)
    with mesh_scope(mesh), bar:
        kept, weights, cam = aggregate(module.aggregator, stages.with_bar(bar), inp.fast_weights)
        stages.record()
        preds, extras = _heads(dev, stages, module, kept, cam, inp, sink, progress)
    if mode == "map":
        extras["fast_weights"] = weights
    if mode == "predict":
        extras.pop("cam_tokens", None)
    if opts.internals:
        host = lambda h: dev.host(stages.value(h))  # noqa: E731
        extras["layers"] = {i: np.concatenate([np.concatenate([host(f), host(g)], -1) for f, g in v], axis=1)
                            for i, v in kept.items()}
    if stats is not None:
        stats["peak_device_bytes"], stats["host_offload"] = dev.peak_bytes, offload
    return preds, extras


def _journal(journal, chunk: int):
    """A resumable run's record (None: not resumable), its minibatch size fixed by its first run."""
    if journal is not None and journal.get("chunk", chunk) != chunk:
        raise ValueError(f"the interrupted run being continued streamed {journal.get('chunk')} views at a time; "
                         f"pass --stream-chunk {journal.get('chunk')} (or restart it)")
    if journal is not None and journal.get("chunk") is None:
        journal.record("chunk", chunk)
    return journal


class _Streamed:
    """`aggregate`'s stages over host minibatches: a token value is the list of every minibatch's
    tokens (host handles), each stage one pass of jitted module steps over the minibatches.

    With a journal (a resumable out-of-core run), each pass is recorded once its spilled tokens (and
    the layers kept, and the fitted fast weights) are on disk; a rerun replays the layer loop and skips
    the recorded passes, reading the last one's tokens back (the two spill slots alternate, so the
    last recorded pass's slot is intact while the next pass writes the other)."""

    def __init__(self, dev, host, inp, chunk, mesh, opts, first_view, journal=None):
        self.dev, self.host, self.opts, self.first_view = dev, host, opts, first_view
        images = inp.images  # a ViewSource is read a span at a time; arrays come to the host once
        self.images = images if isinstance(images, ViewSource) else parallel.gather(images)
        self.mask = parallel.gather(inp.view_mask)
        b, total, _, self.hh, self.ww = self.images.shape
        per_step = chunk * parallel.mesh_multiples(mesh)[1]
        self.spans = [(j, j + per_step) for j in range(0, total, per_step)]
        self.passes, self.bar, self.layer = 0, None, 0
        self.journal, self.pending = journal, []
        self.done = journal.get("passes", 0) if journal is not None else 0

    def with_bar(self, bar):
        """These stages, `bar` advanced once per layer (after its global block)."""
        self.bar = bar
        return self

    def record(self):
        """The passes run since the last record, recorded once their files are on disk."""
        if self.journal is not None and self.passes > self.done:
            self.journal.record("passes", self.passes, files=self.pending)
            self.done, self.pending = self.passes, []

    def _skips(self) -> bool:
        """Whether the next pass was recorded by an interrupted run (its outputs are on disk)."""
        return self.passes < self.done

    def value(self, h):
        return self.host.get(h) if isinstance(h, str) else h

    def up(self, h):
        return self.dev.up(h if isinstance(h, jax.Array) else self.host.get(h))

    def _put(self, name, x):
        h = self.host.put(name, x)
        if self.journal is not None:
            self.pending.append(Spill.path(h))
        return h

    def _pass(self, outs):
        """One pass's outputs kept; spilled, passes alternate between two slots: a pass never overwrites
        its own input, and a kept layer is copied out before the slot comes round again."""
        self.passes += 1
        names = [f"tokens{self.passes % 2}_{j}" for j in range(len(self.spans))]
        if self.passes <= self.done:
            return [self.host.ref(n) for n in names]
        kept = []
        for name, o in zip(names, outs):
            kept.append(self._put(name, self.dev.keep(o)))
            fault("spill")
        return kept

    def embed(self, agg):
        p = agg.patch_size
        self.grid = (self.spans[0][1], self.hh // p, self.ww // p, agg.patch_start_idx)
        self.pos = jax.device_put(np.asarray(patch_positions(*self.grid[1:])))
        return self._pass(self.dev.run(_embed, agg, self.dev.up(_span(self.images, a, e)),
                                       static=(self.first_view and a == 0, self.opts.layout)) for a, e in self.spans)

    def frame(self, block, tokens):
        self.record()
        return self._pass(self.dev.run(frame_step, block, self.up(t), self.pos, static=(self.opts,)) for t in tokens)

    def mix(self, block, tokens, frozen):
        self.record()
        self.layer += 1
        w = frozen
        if w is None and isinstance(block.attn, FastWeightAttention):  # the TTT fit: G summed over minibatches
            w = self._weights(block, tokens)
        outs = self._pass(self.dev.run(_mix, block, self.up(t), self.pos, self.dev.up(self.mask[:, a:e]), w,
                                       static=(self.grid, self.opts)) for t, (a, e) in zip(tokens, self.spans))
        if self.bar is not None:
            self.bar.update()
        return outs, w

    def _weights(self, block, tokens):
        """The layer's fitted fast weights: fitted here (and saved when resumable), or the saved ones."""
        path = None if self.journal is None else os.path.join(self.host.folder, f"fast_weights{self.layer}.npz")
        if self._skips() and path is not None:
            tree = jax.tree.structure(block.attn.initial_weights(self.mask.shape[0], jnp.float32))
            with np.load(path) as z:
                return jax.tree.unflatten(tree, [self.dev.replicated(z[f"w{i}"]) for i in range(tree.num_leaves)])
        w = block.attn.fit(lambda w: self._grad(block, tokens, w), self.mask.shape[0],
                           jnp.promote_types(self.value(tokens[0]).dtype, jnp.float32), self.opts.ttt_steps,
                           update=lambda w, g, ref: self.dev.run(_update, block.attn, w, g, ref))
        if path is not None:
            np.savez(path, **{f"w{i}": self.dev.host(x) for i, x in enumerate(jax.tree.leaves(w))})
            self.pending.append(path)
        return w

    def _grad(self, block, tokens, w):
        g = None
        for t, (a, e) in zip(tokens, self.spans):
            part = self.dev.run(_grad, block, self.up(t), self.pos, self.dev.up(self.mask[:, a:e]), w,
                                static=(self.grid, self.opts))
            g = part if g is None else jax.tree.map(jnp.add, g, part)
        return g

    def keep(self, frame_out, global_out):
        """A kept layer: its frame and global halves, each minibatch in its own files when spilled."""
        i = self.passes
        names = [(f"layer{i}_{j}_frame", f"layer{i}_{j}_global") for j in range(len(self.spans))]
        if self.passes <= self.done:  # kept by the interrupted run
            return [(self.host.ref(a), self.host.ref(b)) for a, b in names]
        return [(self._put(a, self.value(f)), self._put(b, self.value(g)))
                for (a, b), f, g in zip(names, frame_out, global_out)]

    def camera_tokens(self, frame_out, global_out):  # [b, s, 2C] of every view: small, kept on the host
        return np.concatenate([self.dev.down(_camera_tokens(self.up(f), self.up(g)))
                               for f, g in zip(frame_out, global_out)], axis=1)


def _span(images, a, e):
    return images.span(a, e) if isinstance(images, ViewSource) else images[:, a:e]


def _heads(dev, stages, module, kept, cam, inp, sink, progress: bool = False):
    """The heads as `VGGT.heads` runs them, scheduled: the camera head over every view's camera
    token (`_camera_head`), the dense heads a minibatch at a time into the sink."""
    preds, extras = {}, {}
    if module.config.camera_head:
        preds, extras["cam_tokens"] = _camera_head(dev, module, cam, stages.mask, inp.map_cam_tokens)
    journal = stages.journal
    done = 0 if journal is None else journal.get("heads", 0)
    spans = tqdm(stages.spans, desc="dense heads", unit="minibatch", disable=not progress, leave=False,
                 initial=done)
    for j, (a, _) in enumerate(stages.spans):
        if j < done:  # written by the interrupted run
            continue
        pairs = {i: (stages.up(v[j][0]), stages.up(v[j][1])) for i, v in kept.items()}
        d = dev.down(dev.run(_dense, module, pairs, static=((stages.hh, stages.ww), stages.opts)))
        for k, v in d.items():
            sink.put(k, a, v)
        spans.update()
        if journal is not None:
            fault("dense")
            journal.record("heads", j + 1, files=[v.path for v in sink.arrays().values() if is_lazy(v)])
    spans.close()
    return preds, extras
