"""The camera head over all N views of a streamed run, its passes streamed through host memory.

The head attends across every view, so the aggregator's minibatches do not bound it. `CameraHead.by_steps`
writes it as passes of per-view steps; `HostViews` runs each pass as one jitted step per VIEWS_PER_STEP
views whose inputs and outputs wait in host memory (numpy), so the device holds one step's views and,
while a trunk block attends, the keys and values of all views (2 × [N, 2C]: 10 MB at 10,000 views of the
tiny model, where the whole head in one program held 80 MiB). Every step has one shape whatever N but
the attending one, which compiles once per N.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vggt3_jax.nn import camera_head


class HostViews:
    """`CameraHead.by_steps`' passes on `dev` (`runtime.streaming._Device`: its jitted module steps and
    transfers): a pass's inputs are host arrays cut into steps of `step` views (the last zero-padded,
    as `InMemory`'s), each step's outputs written into the pass's host outputs (`into`: in place of its
    input, which no later step of the pass reads) before the next starts. The keys and values go
    straight into device buffers of all views (padded to whole steps, the padding masked out)."""

    def __init__(self, dev, head, step: int | None = None):
        self.dev, self.head, self.step = dev, head, step or camera_head.VIEWS_PER_STEP

    def _steps(self, fn, blocked, whole, static):
        """(first view, that step's outputs on the device) for each step of views."""
        blocked = [np.asarray(x) for x in blocked]
        for a in range(0, blocked[0].shape[1], self.step):
            args = [self.dev.replicated(_padded(x[:, a:a + self.step], self.step)) for x in blocked]
            yield a, self.dev.run(fn, self.head, *args, *whole, static=static)

    def map(self, fn, blocked, whole=(), static=(), into=None):
        n, out = blocked[0].shape[1], into
        for a, got in self._steps(fn, blocked, whole, static):
            got = self.dev.down(got)
            if out is None:
                out = jax.tree.map(lambda o: np.empty((o.shape[0], n, *o.shape[2:]), o.dtype), got)
            e = min(a + self.step, n)
            jax.tree.map(lambda o, g: o.__setitem__((slice(None), slice(a, e)), g[:, :e - a]), out, got)
        return out

    def map_whole(self, fn, blocked, static=()):
        """A pass whose outputs every step of the next pass takes whole: written on the device, step
        by step, into buffers of all views (the previous buffer donated to each write)."""
        n, out = -(-blocked[0].shape[1] // self.step) * self.step, None
        for a, got in self._steps(fn, blocked, (), static):
            if out is None:
                out = jax.tree.map(lambda g: _zeros((g.shape[0], n, *g.shape[2:]), g.dtype, g.sharding), got)
            out = jax.tree.map(lambda o, g: _write(o, g, a), out, got)
        return out

    def keys_mask(self, keep):
        """The real views of map_whole's buffers (its padding is no view)."""
        pad = -keep.shape[1] % self.step
        return self.dev.replicated(np.pad(np.asarray(keep, bool), [(0, 0), (0, pad)]))

    def iterate(self, iteration, pred, iterations: int):
        outs = []
        for i in range(iterations):
            pred, pose = iteration(pred, np.bool_(i == 0))
            outs.append(pose)
        return outs


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _zeros(shape, dtype, sharding):
    return jax.lax.with_sharding_constraint(jnp.zeros(shape, dtype), sharding)


@functools.partial(jax.jit, donate_argnums=0)
def _write(buf, block, start):
    return jax.lax.dynamic_update_slice_in_dim(buf, block, start, axis=1)


def _padded(x, step: int):
    pad = step - x.shape[1]
    return x if pad == 0 else np.pad(x, [(0, 0), (0, pad)] + [(0, 0)] * (x.ndim - 2))
