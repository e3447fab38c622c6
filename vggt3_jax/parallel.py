"""Device meshes, logical-axis sharding rules, and the view-sharded pieces of the forward.

The mesh has axes (data, views): batch elements (independent scenes) over `data`, the views of one
scene over `views`. Model code names logical axes ("batch", "views", ...); RULES maps them to mesh
axes. The forward is one jax.jit with input/output shardings over views (frame-local work is
partitioned by XLA); the TTT update runs under jax.shard_map with an explicit psum of the fast-weight
gradient over `views`, the only communication it needs, and the DPT heads run per device on its own
views. Softmax mixers run sharded too, but XLA then gathers K/V across devices (O(N²) stays O(N²)).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

# logical axis -> mesh axis (None = replicated). A config-level table: swap it to re-shard.
RULES = (("batch", "data"), ("views", "views"), ("tokens", None), ("embed", None), ("heads", None))


@dataclasses.dataclass(frozen=True)
class MeshContext:
    mesh: Mesh
    rules: tuple = RULES

    def spec(self, *names) -> P:
        table = dict(self.rules)
        return P(*(table.get(n) if n is not None else None for n in names))

    def sharding(self, *names) -> NamedSharding:
        return NamedSharding(self.mesh, self.spec(*names))

    @property
    def views(self) -> int:
        return self.mesh.shape["views"]

    @property
    def data(self) -> int:
        return self.mesh.shape["data"]


_CTX: contextvars.ContextVar[MeshContext | None] = contextvars.ContextVar("vggt3_jax_mesh", default=None)


def make_mesh(views: int | None = None, data: int = 1, devices=None) -> Mesh:
    """A (data, views) mesh over `devices` (default: all, across processes); views defaults to the rest."""
    devices = list(jax.devices() if devices is None else devices)
    views = views or len(devices) // data
    if data * views > len(devices) or data < 1 or views < 1:
        raise ValueError(f"a {data}×{views} (data×views) mesh needs {data * views} devices; {len(devices)} available")
    return jax.make_mesh((data, views), ("data", "views"), axis_types=(AxisType.Auto, AxisType.Auto),
                         devices=devices[: data * views])


def mesh_from_spec(spec: str, *, require_data: bool = False) -> Mesh:
    """The mesh a command-line `--mesh` names: 'DxV' (data×views) or, unless require_data, 'V'."""
    d, sep, v = spec.lower().partition("x")
    if not sep and not require_data:
        d, v = "1", d
    if not (d.isdigit() and v.isdigit()):
        form = "DATAxVIEWS, e.g. 2x4" if require_data else "V or DxV with integers, e.g. 8 or 2x4"
        raise ValueError(f"--mesh {spec!r}: expected {form}")
    return make_mesh(views=int(v), data=int(d))


def mesh_multiples(mesh: Mesh | None) -> tuple[int, int]:
    """(data, views) sizes a batch's (b, s) must be multiples of to shard over `mesh`."""
    return (1, 1) if mesh is None else (mesh.shape["data"], mesh.shape["views"])


@contextlib.contextmanager
def use_mesh(mesh: Mesh, rules=RULES):
    """Trace the model under `mesh` (inside jit): sharding constraints and shard_maps turn on."""
    token = _CTX.set(MeshContext(mesh, tuple(rules)))
    try:
        yield _CTX.get()
    finally:
        _CTX.reset(token)


def maybe_mesh(mesh: Mesh | None):
    """use_mesh(mesh), or nothing when mesh is None."""
    return use_mesh(mesh) if mesh is not None else contextlib.nullcontext()


def drop_padding(preds: dict, s: int) -> dict:
    """Per-view outputs [b, S_padded, ...] (and lists of them) cut back to the first s views."""
    return {k: [a[:, :s] for a in v] if isinstance(v, list) else v[:, :s] for k, v in preds.items()}


def current() -> MeshContext | None:
    return _CTX.get()


def constrain(x, *names):
    """with_sharding_constraint by logical axis names; a no-op without an active mesh."""
    ctx = current()
    return x if ctx is None else jax.lax.with_sharding_constraint(x, ctx.sharding(*names))


def shard_module_call(module: nnx.Module, fn: Callable, args: tuple, arg_names: tuple, out_names: tuple):
    """Run fn(module, *args) -> tuple of arrays per device: module state replicated, arrays sharded.

    arg_names / out_names hold one tuple of logical axis names per array (flat). Inside, collectives
    may use the mesh axes (e.g. lax.psum over "views").
    """
    ctx = current()
    graphdef, state = nnx.split(module)

    def local(st, *xs):
        return tuple(fn(nnx.merge(graphdef, st), *xs))

    return jax.shard_map(local, mesh=ctx.mesh, in_specs=(P(), *(ctx.spec(*n) for n in arg_names)),
                         out_specs=tuple(ctx.spec(*n) for n in out_names), check_vma=False)(state, *args)


def psum_views(tree):
    return jax.tree.map(lambda g: jax.lax.psum(g, "views"), tree)


def padded_views(num_views: int, mesh: Mesh | None) -> int:
    """The view count rounded up to a multiple of the mesh's views axis."""
    if mesh is None:
        return num_views
    k = mesh.shape["views"]
    return -(-num_views // k) * k


def pad_views(images, view_mask, total: int):
    """Append masked (all-zero) views up to `total`; the reference view stays view 0."""
    b, s = images.shape[:2]
    mask = jnp.ones((b, s), jnp.float32) if view_mask is None else jnp.asarray(view_mask, jnp.float32)
    if total == s:
        return images, mask
    pad = total - s
    images = jnp.concatenate([images, jnp.zeros((b, pad, *images.shape[2:]), images.dtype)], axis=1)
    return images, jnp.concatenate([mask, jnp.zeros((b, pad), jnp.float32)], axis=1)


def global_array(x: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A global array from a host array every process holds in full (multi-host safe)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def gather(tree):
    """Fetch (possibly multi-host) sharded outputs as numpy arrays on every process."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(lambda a: np.asarray(multihost_utils.process_allgather(a, tiled=True)), tree)


def replicate(tree, mesh: Mesh):
    """Place every leaf of `tree` fully replicated on `mesh` (multi-host safe)."""
    sharding = NamedSharding(mesh, P())
    return jax.tree.map(lambda a: global_array(np.asarray(a), sharding), tree)


def constrain_outputs(preds: dict) -> dict:
    """Per-view outputs sharded over (batch, views): the forward's output shardings."""
    def one(a):
        return constrain(a, "batch", "views", *([None] * (a.ndim - 2)))

    return {k: [one(a) for a in v] if isinstance(v, list) else one(v) for k, v in preds.items()}
