"""Programs for other machines: the network lowered with `jax.export` for named platforms (cpu, cuda,
tpu, rocm; several at once), optionally sharded over a (data, views) mesh. Exporting lowers only:
nothing is compiled or run, so a laptop builds a TPU pod's program.

The program is `program(weights, inputs) -> (predictions, extras)`:
    weights  {parameter path: array}, every leaf of the model's state (`weight_names` order is the
             state's): ARGUMENTS, never constants, so the program stays small and serves any checkpoint
             of the same config
    inputs   images [b, s, 3, H, W] float32 in [0, 1] and view_mask [b, s] (s: the views padded to the
             mesh's views axis); a query also takes the scene: fast_weights (one (w0, w1, w2) per global
             layer) and map_cam_tokens [b, s_map, 2C]
    outputs  the predictions as a call returns them before the padding is cut; extras: map ->
             fast_weights and cam_tokens, query -> cam_tokens

Backend-specific lowerings follow the TARGET platforms (ops/target.py, through RunOptions.platforms),
never the exporting machine: a cpu-only program takes the CPU-tuned ones (the per-head attention loop,
depthwise convolutions as multiply-adds); any program with an accelerator among its platforms takes the
library ones (`jax.nn.dot_product_attention`, grouped convolutions), which compute the same function on
CPU as well.
"""

from __future__ import annotations

import os
import types

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from vggt3_jax import parallel
from vggt3_jax.config import resolve_config
from vggt3_jax.config.options import FRAMES_CHUNK, INFER_TTT_STEPS, ExecOptions, RunOptions, resolve_steps
from vggt3_jax.io.atomic import replaced_dir, write_json
from vggt3_jax.nn.vggt import VGGT
from vggt3_jax.ops.ttt import FastWeights
from vggt3_jax.runtime.core import Inputs, _apply, check_call, mesh_scope

PLATFORMS = ("cpu", "cuda", "rocm", "tpu")
PROGRAM = "program.jax_exported"  # Exported.serialize() bytes
META = "program.json"  # what the program takes and returns (`describe`)
WEIGHTS = "weights"  # a saved model (Model.save): the weights the program takes
FORMAT = "vggt3-jax-exported"
FORMAT_VERSION = 1


def abstract_model(config, dtype: str | None = None):
    """(graphdef, state of ShapeDtypeStructs, config) of a model that is never materialised: exporting
    reads shapes only, so a 1B-parameter program is built without 4 GB of weights."""
    cfg = resolve_config(config)
    cfg = cfg.replace(dtype=dtype) if dtype else cfg
    graphdef, state = nnx.split(nnx.eval_shape(lambda: VGGT(cfg)))
    return graphdef, state, cfg


def check_platforms(platforms) -> tuple[str, ...]:
    ps = (platforms,) if isinstance(platforms, str) else tuple(platforms)
    if not ps or len(set(ps)) != len(ps) or any(p not in PLATFORMS for p in ps):
        raise ValueError(f"platforms must be distinct names among {PLATFORMS}; got {platforms!r}")
    return ps


def check_shape(shape, patch_size: int) -> tuple[int, int, int, int]:
    """(S, H, W) or (B, S, H, W) -> (B, S, H, W), H and W multiples of the patch size."""
    dims = tuple(shape)
    if len(dims) == 3:
        dims = (1, *dims)
    if len(dims) != 4 or not all(isinstance(d, (int, np.integer)) and d >= 1 for d in dims):
        raise ValueError(f"shape must be (views, height, width) or (batch, views, height, width); got {shape!r}")
    if dims[2] % patch_size or dims[3] % patch_size:
        raise ValueError(f"image height and width must be multiples of {patch_size}; got {dims[2]}×{dims[3]}")
    return tuple(int(d) for d in dims)


def weight_names(state) -> list[str]:
    """Each state leaf's parameter path ('aggregator/frame_blocks/0/attn/qkv/kernel'), in leaf order."""
    paths = jax.tree_util.tree_flatten_with_path(state)[0]
    return [jax.tree_util.keystr(p, simple=True, separator="/") for p, _ in paths]


def weights_dict(state) -> dict:
    """The program's weights argument: {parameter path: leaf}."""
    return dict(zip(weight_names(state), jax.tree.leaves(state), strict=True))


def _spec(a, sharding=None):
    return jax.ShapeDtypeStruct(np.shape(a), a.dtype, sharding=sharding)


def _shardings(mesh):
    """(views-sharded, replicated) shardings over `mesh`, or (None, None) for one device."""
    if mesh is None:
        return None, None
    return NamedSharding(mesh, P("data", "views")), NamedSharding(mesh, P())


def scene_specs(graphdef, state, batch: int, map_views: int, hw, opts: RunOptions):
    """Shapes of a scene mapped from `map_views` views, as a map run would fit it (traced, not run):
    (fast weights, one (w0, w1, w2) per global layer; mapping camera tokens [b, map_views, 2C])."""
    images = jax.ShapeDtypeStruct((batch, map_views, 3, *hw), jnp.float32)
    inp = Inputs(images, jax.ShapeDtypeStruct((batch, map_views), jnp.float32))
    _, extras = jax.eval_shape(lambda st, i: _apply(graphdef, st, i, "map", opts.replace(layout=None)),
                               jax.tree.map(_spec, state), inp)
    return [tuple(w) for w in extras["fast_weights"]], extras["cam_tokens"]


def input_specs(graphdef, state, mode: str, shape, mesh, opts: RunOptions, map_views: int | None) -> dict:
    """The program's inputs argument as ShapeDtypeStructs (sharded as `core.place` puts the inputs)."""
    b, s, h, w = shape
    views, rep = _shardings(mesh)
    inputs = {"images": jax.ShapeDtypeStruct((b, s, 3, h, w), jnp.float32, sharding=views),
              "view_mask": jax.ShapeDtypeStruct((b, s), jnp.float32, sharding=views)}
    if mode == "query":
        fast, cam = scene_specs(graphdef, state, b, map_views, (h, w), opts)
        inputs["fast_weights"] = jax.tree.map(lambda a: _spec(a, rep), fast)
        inputs["map_cam_tokens"] = _spec(cam, rep)
    return inputs


def _program(graphdef, state_def, names: tuple, mode: str, opts: RunOptions):
    """program(weights, inputs) -> (predictions, extras), plain containers only (serializable trees)."""

    def program(weights: dict, inputs: dict):
        state = jax.tree.unflatten(state_def, [weights[n] for n in names])
        fast = inputs.get("fast_weights")
        inp = Inputs(inputs["images"], inputs["view_mask"], None if fast is None else [FastWeights(*w) for w in fast],
                     inputs.get("map_cam_tokens"))
        preds, extras = _apply(graphdef, state, inp, mode, opts)
        if "fast_weights" in extras:
            extras["fast_weights"] = [tuple(w) for w in extras["fast_weights"]]
        return preds, extras

    return program


def _check(config, mode: str, mesh, ttt_steps, frames_chunk, map_views, batch: int) -> None:
    # check_call reads the model's config only; ExecOptions checks the mesh, steps and chunk
    check_call(types.SimpleNamespace(config=config), mode, ExecOptions(ttt_steps=ttt_steps, frames_chunk=frames_chunk,
                                                                        mesh=mesh))
    if mode == "query" and not (isinstance(map_views, int) and map_views >= 1):
        raise ValueError(f"a query program needs map_views, the number of views of the mapped scene; got {map_views!r}")
    if batch % parallel.mesh_multiples(mesh)[0]:
        raise ValueError(f"batch {batch} does not split over the mesh's data axis ({mesh.shape['data']})")


def export_program(graphdef, state, config, shape, *, platforms=("cpu",), mesh=None, mode: str = "predict",
                   map_views: int | None = None, ttt_steps=INFER_TTT_STEPS,
                   frames_chunk: int = FRAMES_CHUNK) -> jax.export.Exported:
    """The network for `mode` at `shape` ((S, H, W) or (B, S, H, W)) lowered for `platforms`, sharded over
    `mesh` when given (the views padded to its views axis). `state` may be abstract (ShapeDtypeStructs:
    only shapes are read). ttt_steps as for a call ("auto" resolves with S)."""
    platforms = check_platforms(platforms)
    b, s, h, w = check_shape(shape, config.patch_size)
    _check(config, mode, mesh, ttt_steps, frames_chunk, map_views, b)
    padded = (b, parallel.round_up(s, parallel.mesh_multiples(mesh)[1]), h, w)
    opts = RunOptions(ttt_steps=resolve_steps(ttt_steps, s), frames_chunk=frames_chunk, platforms=platforms,
                      layout=parallel.Layout() if mesh is not None else None)
    rep = _shardings(mesh)[1]
    weights = {n: _spec(a, rep) for n, a in weights_dict(state).items()}
    inputs = input_specs(graphdef, state, mode, padded, mesh, opts, map_views)
    fn = jax.jit(_program(graphdef, jax.tree.structure(state), tuple(weight_names(state)), mode, opts))
    with mesh_scope(mesh):
        return jax.export.export(fn, platforms=platforms)(weights, inputs)


def _named(tree_def, avals) -> list[tuple[str, object]]:
    """(path, aval) of every flat argument or result of an Exported ('inputs/images', ...)."""
    tree = jax.tree.unflatten(tree_def, list(range(len(avals))))
    paths = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [(jax.tree_util.keystr(p, simple=True, separator="/"), avals[i]) for p, i in paths]


def _entry(name: str, aval) -> dict:
    return {"name": name, "shape": list(aval.shape), "dtype": str(aval.dtype)}


def describe(exported: jax.export.Exported, config, *, mode: str, views: int, mesh=None, map_views=None,
             ttt_steps=INFER_TTT_STEPS) -> dict:
    """The JSON record of a program: platforms, mesh, mode, config, its inputs and outputs, the weights."""
    args = _named(exported.in_tree, exported.in_avals)
    weights = [(n.removeprefix("0/0/"), a) for n, a in args if n.startswith("0/0/")]
    inputs = [(n.removeprefix("0/1/"), a) for n, a in args if n.startswith("0/1/")]
    top = {"0": "predictions", "1": "extras"}  # the results are (predictions, extras)
    outputs = [(f"{top[n.partition('/')[0]]}/{n.partition('/')[2]}", a)
               for n, a in _named(exported.out_tree, exported.out_avals)]
    images = dict(inputs)["images"]
    return {"format": FORMAT, "version": FORMAT_VERSION, "model": config.name, "config": config.to_dict(),
            "patch_size": config.patch_size,
            "mode": mode, "platforms": list(exported.platforms),
            "mesh": None if mesh is None else {"data": mesh.shape["data"], "views": mesh.shape["views"]},
            "devices": exported.nr_devices, "batch": images.shape[0], "views": views,
            "program_views": images.shape[1], "map_views": map_views, "image_size": list(images.shape[-2:]),
            "ttt_steps": resolve_steps(ttt_steps, views),
            # ops/target.py: the per-head attention loop and depthwise multiply-adds only in cpu-only programs
            "lowerings": "cpu-tuned" if set(exported.platforms) == {"cpu"} else "library",
            "inputs": [_entry(n, a) for n, a in inputs], "outputs": [_entry(n, a) for n, a in outputs],
            "weights": {"count": len(weights), "bytes": sum(a.size * a.dtype.itemsize for _, a in weights),
                        "arguments": [_entry(n, a) for n, a in weights]}}


def write_exported(path: str, exported: jax.export.Exported, model, meta: dict, overwrite: bool = False) -> str:
    """Folder `path` (atomically): the serialized program, its weights (`model.save`) and the JSON record."""
    with replaced_dir(path, overwrite) as tmp:
        with open(os.path.join(tmp, PROGRAM), "wb") as f:
            f.write(exported.serialize())
        model.save(os.path.join(tmp, WEIGHTS))
        write_json(os.path.join(tmp, META), meta | {"program_bytes": os.path.getsize(os.path.join(tmp, PROGRAM))})
    return os.path.abspath(path)


def save_exported(model, path: str, shape, *, platforms=("cpu",), mesh=None, mode: str = "predict",
                  map_views: int | None = None, ttt_steps=INFER_TTT_STEPS, overwrite: bool = False) -> str:
    """`model.export(shape, platforms, mesh, mode, ...)` written to folder `path` with its weights and JSON
    record (`write_exported`); `vggt3_jax.load_exported(path)` runs it on any of its platforms."""
    exported = model.export(shape, platforms, mesh, mode, map_views=map_views, ttt_steps=ttt_steps)
    views = check_shape(shape, model.config.patch_size)[1]
    meta = describe(exported, model.config, mode=mode, views=views, mesh=mesh, map_views=map_views,
                    ttt_steps=ttt_steps)
    return write_exported(path, exported, model, meta, overwrite)
