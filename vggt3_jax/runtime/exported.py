"""`load_exported(folder)`: an exported program (runtime/export.py) and its weights, read back and run on
this machine's backend. The folder holds program.jax_exported (`Exported.serialize()`), weights/ (a
saved model) and program.json (`describe`)."""

from __future__ import annotations

import json
import os

import jax
import numpy as np

from vggt3_jax import parallel
from vggt3_jax.checkpoints.load import load_model
from vggt3_jax.ops.ttt import FastWeights
from vggt3_jax.runtime.core import Inputs, mesh_scope, place, validate_images
from vggt3_jax.runtime.export import FORMAT, FORMAT_VERSION, META, PROGRAM, WEIGHTS, weights_dict
from vggt3_jax.runtime.localization import Scene


def read_meta(path: str) -> dict:
    file = os.path.join(os.fspath(path), META)
    if not os.path.isfile(file):
        raise FileNotFoundError(f"{path}: no {META}; expected a folder written by `infer.py export`")
    with open(file) as f:
        meta = json.load(f)
    if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported exported-program format {meta.get('format')!r} v{meta.get('version')}")
    return meta


def _backend_names() -> set[str]:
    """The export platform names of this machine's backend (jax calls CUDA and ROCm both 'gpu')."""
    backend = jax.default_backend()
    return {"cuda", "rocm"} if backend == "gpu" else {backend}


class ExportedProgram:
    """f(images, view_mask=None, scene=None) -> predictions (map: (scene, predictions)), as the model's
    own call returns them; the images must have the program's batch and image size and at most its
    views (fewer are padded with masked views)."""

    def __init__(self, exported: jax.export.Exported, meta: dict, weights: dict, mesh=None):
        self.exported, self.meta, self.mesh = exported, meta, mesh
        self.weights = weights if mesh is None else parallel.replicate(weights, mesh)
        self._call = jax.jit(exported.call)

    def __call__(self, images, view_mask=None, scene: Scene | None = None):
        meta = self.meta
        images = validate_images(images, meta["patch_size"])
        b, s = images.shape[:2]
        if b != meta["batch"] or s > meta["program_views"] or list(images.shape[-2:]) != meta["image_size"]:
            raise ValueError(f"images {tuple(images.shape)} do not fit the program: batch {meta['batch']}, at most "
                             f"{meta['program_views']} views of {meta['image_size'][0]}×{meta['image_size'][1]}")
        if (meta["mode"] == "query") != (scene is not None):
            raise ValueError(f"a {meta['mode']} program " + ("needs a scene" if scene is None else "takes no scene"))
        if scene is not None and scene.num_views != meta["map_views"]:
            raise ValueError(f"the program queries a scene of {meta['map_views']} mapping views; got {scene.num_views}")
        with mesh_scope(self.mesh):
            preds, extras = self._call(self.weights, self._inputs(images, view_mask, scene))
        preds = parallel.drop_padding(preds, s) | {"images": images}
        if meta["mode"] != "map":
            return preds
        weights, cam, pose = parallel.gather((extras["fast_weights"], extras["cam_tokens"][:, :s], preds["pose_enc"]))
        return Scene([FastWeights(*w) for w in weights], cam, pose, meta["config"], tuple(meta["image_size"]),
                     meta["ttt_steps"]), preds

    def _inputs(self, images, view_mask, scene) -> dict:
        """The program's inputs argument: the views padded with masked ones, in its dtypes, placed."""
        imgs, mask = parallel.pad_views(np.asarray(images), view_mask, self.meta["program_views"])
        inputs = {"images": imgs, "view_mask": mask}
        if scene is not None:
            inputs |= {"fast_weights": [tuple(w) for w in scene.fast_weights], "map_cam_tokens": scene.cam_tokens}
        specs = jax.tree.unflatten(self.exported.in_tree, self.exported.in_avals)[0][1]
        inputs = jax.tree.map(lambda a, spec: np.asarray(a).astype(spec.dtype), inputs, specs)
        inp = place(Inputs(inputs["images"], inputs["view_mask"], inputs.get("fast_weights"),
                           inputs.get("map_cam_tokens")), self.mesh)
        placed = {"images": inp.images, "view_mask": inp.view_mask}
        return placed if scene is None else placed | {"fast_weights": inp.fast_weights,
                                                      "map_cam_tokens": inp.map_cam_tokens}


def load_exported(path: str) -> ExportedProgram:
    """The program exported to folder `path` (`infer.py export`, `write_exported`) with its weights, on this
    machine's backend (one of the program's platforms) and, for a sharded program, on a mesh of the
    same (data, views) shape over this machine's devices."""
    meta = read_meta(path)
    if not _backend_names() & set(meta["platforms"]):
        raise ValueError(f"{path}: the program was exported for {', '.join(meta['platforms'])}; this machine runs "
                         f"{jax.default_backend()}")
    with open(os.path.join(path, PROGRAM), "rb") as f:
        exported = jax.export.deserialize(bytearray(f.read()))
    weights = weights_dict(load_model(os.path.join(path, WEIGHTS), progress=False).state)
    expected = {w["name"]: (tuple(w["shape"]), w["dtype"]) for w in meta["weights"]["arguments"]}
    got = {n: (tuple(a.shape), str(a.dtype)) for n, a in weights.items()}
    if got != expected:
        raise ValueError(f"{path}: the weights in {WEIGHTS}/ do not match the program's weight arguments")
    mesh = None if meta["mesh"] is None else parallel.make_mesh(views=meta["mesh"]["views"], data=meta["mesh"]["data"])
    return ExportedProgram(exported, meta, weights, mesh)
