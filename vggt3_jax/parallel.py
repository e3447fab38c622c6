"""Device meshes, the logical-axis sharding rules, padding, and host <-> global array helpers.

The mesh has axes (data, views): batch elements (independent scenes) over `data`, the views of one
scene over `views`. Model code names logical axes only ("batch", "views", "tokens", ...) through a
`Layout`, which the runtime passes down in the call options when it runs on a mesh; the mesh itself
is JAX's (`jax.set_mesh`), never a module-level global. The TTT fit runs per device under
`jax.shard_map` with an explicit psum of the fast-weight gradient over `views`; frame-local work is
partitioned by XLA from the sharding constraints.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

# logical axis -> mesh axis (None = replicated): the one rules table; every rule is used by some annotation
RULES = (("batch", "data"), ("views", "views"), ("tokens", None), ("embed", None), ("heads", None))
TOKENS = ("batch", "views", "tokens", "embed")  # [b, s, P, C] token tensors
VIEW_TOKENS = ("batch", "views", "embed")  # [b, s, C] one token per view (camera tokens)
FAST_WEIGHTS = ("batch", "heads", None, None)  # [b, h, d, f] fitted fast weights (replicated over views)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Logical axis names -> mesh axes under the active `jax.set_mesh` mesh (hashable: a jit static)."""

    rules: tuple = RULES

    def spec(self, *names) -> P:
        table = dict(self.rules)
        for n in names:
            if n is not None and n not in table:
                raise KeyError(f"logical axis {n!r} has no rule in {self.rules}")
        return P(*(None if n is None else table[n] for n in names))

    def constrain(self, x, *names):
        return jax.lax.with_sharding_constraint(x, self.spec(*names, *([None] * (x.ndim - len(names)))))

    def per_device(self, fn: Callable, args: tuple, arg_names: tuple, out_names: tuple):
        """fn(*local args) on each device's block (shard_map over the active mesh); collectives inside
        may name the mesh axes (lax.psum over "views")."""
        return jax.shard_map(fn, in_specs=tuple(self.spec(*n) for n in arg_names),
                             out_specs=tuple(self.spec(*n) for n in out_names), check_vma=False)(*args)


def constrain(layout: Layout | None, x, *names):
    """layout.constrain, or x unchanged when running on one device (layout None)."""
    return x if layout is None else layout.constrain(x, *names)


def psum_views(tree):
    return jax.tree.map(lambda g: jax.lax.psum(g, "views"), tree)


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


def round_up(n: int, k: int) -> int:
    return -(-n // k) * k


def pad_views(images, view_mask, total: int):
    """Append masked (all-zero) views up to `total`; the reference view stays view 0 (numpy stays numpy)."""
    b, s = images.shape[:2]
    mask = np.ones((b, s), np.float32) if view_mask is None else np.asarray(jax.device_get(view_mask), np.float32)
    if total == s:
        return images, mask
    if isinstance(images, jax.ShapeDtypeStruct):  # shapes only (budget.footprint lowers without data)
        images = jax.ShapeDtypeStruct((b, total, *images.shape[2:]), images.dtype)
        return images, np.concatenate([mask, np.zeros((b, total - s), np.float32)], axis=1)
    pad = np.zeros((b, total - s, *images.shape[2:]), images.dtype)
    if isinstance(images, jax.Array):  # stays on the device; the zeros go up explicitly
        images = jnp.concatenate([images, jax.device_put(pad, images.sharding)], axis=1)
    else:
        images = np.concatenate([images, pad], axis=1)
    return images, np.concatenate([mask, np.zeros((b, total - s), np.float32)], axis=1)


def pad_mask(view_mask, total: int) -> np.ndarray:
    """A [b, s] view mask (host or device) with masked views appended up to `total`, on the host."""
    m = np.asarray(jax.device_get(view_mask), np.float32)
    return np.concatenate([m, np.zeros((m.shape[0], total - m.shape[1]), np.float32)], axis=1)


def drop_padding(preds: dict, s: int) -> dict:
    """Per-view outputs [b, S_padded, ...] (and lists of them) cut back to the first s views."""
    return {k: [a[:, :s] for a in v] if isinstance(v, list) else v[:, :s] for k, v in preds.items()}


def global_array(x, sharding: NamedSharding) -> jax.Array:
    """A global array from a host array every process holds in full (multi-host safe)."""
    if jax.process_count() == 1:  # one explicit transfer (allowed under transfer_guard("disallow"))
        return jax.device_put(x, sharding)
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def replicate(tree, mesh: Mesh):
    """Every leaf of `tree` fully replicated on `mesh` (multi-host safe)."""
    sharding = NamedSharding(mesh, P())
    return jax.tree.map(lambda a: global_array(a, sharding), tree)


def gather(tree):
    """Fetch (possibly multi-host) sharded outputs as numpy arrays on every process."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    def one(a):  # process-local arrays (and host ones) are already whole
        if not isinstance(a, jax.Array) or a.is_fully_addressable:
            return np.asarray(jax.device_get(a))
        return np.asarray(multihost_utils.process_allgather(a, tiled=True))

    return jax.tree.map(one, tree)


def barrier(name: str, timeout_s: int = 3600) -> None:
    """Every process waits here for the others (the distributed runtime's coordination-service barrier,
    not a collective, so it waits as long as `timeout_s`); nothing to wait for with one process."""
    if jax.process_count() == 1:
        return
    from jax._src import distributed  # the client jax.distributed.initialize() started (no public handle)

    distributed.global_state.client.wait_at_barrier(f"vggt3:{name}", timeout_in_ms=timeout_s * 1000)
