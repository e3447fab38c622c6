"""`reconstruct`: images in, a Reconstruction out, in memory or out of core through one path."""

from __future__ import annotations

import hashlib
import json
import os
import shutil

import jax
import numpy as np

from vggt3_jax import parallel, runtime
from vggt3_jax.config.options import ExecOptions
from vggt3_jax.data.images import Frame, list_inputs
from vggt3_jax.data.preprocess import load_images, load_images_to
from vggt3_jax.io import store
from vggt3_jax.io.atomic import resumable_dir
from vggt3_jax.io.sink import DiskSink, open_predictions, read_frames, write_frames
from vggt3_jax.ops.geometry import pose_encoding_to_extri_intri, unproject_depth_map_to_point_map
from vggt3_jax.reconstruction.core import Reconstruction, check_finite
from vggt3_jax.runtime.localization import Scene
from vggt3_jax.runtime.sinks import MemorySink


def _as_frames(images: np.ndarray) -> list:
    s, _, h, w = images.shape
    return [Frame(f"view_{i:04d}.png", "<array>", (h, w), (0.0, 0.0), (1.0, 1.0)) for i in range(s)]


def reconstruct(model, images, options: ExecOptions | None = None, *, mode: str = "crop", fps: float = 1.0,
                size: int | None = None, progress: bool = False, output_dir: str | None = None,
                overwrite: bool = False, restart: bool = False, stats: dict | None = None,
                **exec_kw) -> Reconstruction:
    """Reconstruct a folder, a list of paths (images or videos) or an array [S,3,H,W] in [0, 1].

    Paths are loaded and preprocessed as the official demos do, bit for bit (`vggt3_jax.load_images`:
    `mode` crop|pad|square at width/long side `size`, default the model's own image size: 518 for the
    official models); TTT models also return the fitted localization Scene (`rec.scene`), streamed or
    not. options / exec_kw: how to run (`vggt3_jax.ExecOptions`: ttt_steps, mesh, stream_chunk, ...).
    progress: bars while the images load and the views stream (as ExecOptions.progress; off by default).
    stats: a dict that receives the run's figures (`runtime.run`'s: stream_chunk, peak_device_bytes).

    output_dir (out of core): the images and every per-view output go to `output_dir/predictions/`
    as they are produced (layout: `vggt3_jax.io.sink`) and the returned Reconstruction reads them from
    there a view at a time; with stream_chunk, host memory no longer grows with the number of views.
    `rec.save(output_dir)` then adds the other exports to the same folder. A non-empty output_dir is
    refused unless overwrite (and replaced then only if it holds a previous run's outputs alone); the
    folder's contents appear only once the run is complete. The run is resumable: interrupted
    (Ctrl-C, SIGTERM, a kill, a full disk), the same call again continues where it stopped and gives
    the same outputs, bit for bit; restart=True discards an interrupted run's progress instead.
    """
    opts = ExecOptions.build(options, **exec_kw)
    opts, progress = (opts.replace(progress=True), True) if progress else (opts, opts.progress)
    size = size or model.config.dino.img_size
    if output_dir is None:
        arr, frames = load_inputs(images, mode=mode, fps=fps, size=size, progress=progress)
        sink = MemorySink()
        scene = _run_into(model, arr, opts, sink, stats)
        return Reconstruction({k: np.asarray(v)[0] for k, v in sink.arrays().items()}, frames, scene)
    images = list_inputs(images)[0] if _is_paths(images) else images  # folders listed once, here
    fp = fingerprint(model, images, opts, mode=mode, fps=fps, size=size)
    paths = images if _is_paths(images) else []
    with resumable_dir(output_dir, overwrite, fp, inputs=paths, restart=restart) as (tmp, journal):
        into_folder(model, images, opts, folder=tmp, journal=journal, mode=mode, fps=fps, size=size, progress=progress,
                    stats=stats)
    return _opened(os.path.abspath(output_dir))


def into_folder(model, images, opts: ExecOptions, *, folder: str, journal, mode: str, fps: float, size: int,
                progress: bool | None = None, stats: dict | None = None, pristine: bool = False) -> Reconstruction:
    """The out-of-core run into `folder` (a `resumable_dir` staging folder), each phase recorded in
    `journal` as it completes and skipped when an interrupted run already recorded it: the images,
    the passes and heads (`runtime.streaming`), the predictions. -> the Reconstruction in `folder`.
    pristine: the caller's exports that follow may transform predictions/ (its "exports" record says
    when they are done): until then a second call puts the run's own predictions back first."""
    pred = os.path.join(folder, "predictions")
    os.makedirs(pred, exist_ok=True)
    progress = opts.progress if progress is None else progress
    if journal.get("images") is None:
        disk, frames = load_inputs(images, mode=mode, fps=fps, size=size, progress=progress,
                                   to=os.path.join(pred, "images.npy"), patch=model.config.patch_size)
        write_frames(pred, frames)
        journal.record("images", len(frames), files=[disk.path, os.path.join(pred, "frames.json")])
    disk, frames = store.DiskArray(os.path.join(pred, "images.npy")), read_frames(pred)
    if journal.get("predictions") is None:
        if journal.get("chunk") is not None:  # the interrupted run's minibatches
            opts = opts.replace(stream_chunk=journal.get("chunk"))
        sink = DiskSink(pred, len(frames), journal)
        scene = _run_into(model, store.PaddedViews(disk, len(disk)), opts, sink, stats)
        sink.close()
        if scene is not None:
            scene.save(os.path.join(folder, "scene.npz"))
        written = [os.path.join(pred, n) for n in os.listdir(pred)]
        journal.record("predictions", files=written + ([os.path.join(folder, "scene.npz")] if scene else []))
    if pristine and journal.get("exports") is None:
        _pristine(pred)
    return _opened(folder)


PRISTINE = ".pristine"  # hard links to the predictions as the run made them


def _pristine(pred: str) -> None:
    """Keep the predictions as the run made them (hard links, beside predictions/), or, kept already,
    put them back: exports that transform predictions/ in place (--poses, --depth-size original) and
    were killed midway then start again from the run's own arrays, not half-transformed ones."""
    keep = os.path.join(os.path.dirname(pred), PRISTINE)
    if not os.path.isdir(keep):
        tmp = keep + ".tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        for name in os.listdir(pred):
            if os.path.isfile(os.path.join(pred, name)):
                os.link(os.path.join(pred, name), os.path.join(tmp, name))
        os.replace(tmp, keep)
        return
    names = set(os.listdir(keep))
    for name in os.listdir(pred):
        path = os.path.join(pred, name)
        if name not in names:  # something a killed export added (its .derived/ arrays included)
            shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
    for name in names:
        src, dst = os.path.join(keep, name), os.path.join(pred, name)
        if not (os.path.exists(dst) and os.path.samefile(src, dst)):  # (a rename onto a link of itself does nothing)
            os.link(src, dst + ".restore")
            os.replace(dst + ".restore", dst)


def _opened(folder: str) -> Reconstruction:
    pred, scene = os.path.join(folder, "predictions"), os.path.join(folder, "scene.npz")
    return Reconstruction(open_predictions(pred), read_frames(pred),
                          Scene.load(scene) if os.path.exists(scene) else None, folder=pred)


def fingerprint(model, images, opts: ExecOptions, **load) -> dict:
    """What makes two runs the same run (a resumed run must be): the model's config and a digest of its
    weights, the inputs (image/video files, as `list_inputs` lists them, with size and modification
    time; or an array's bytes), the options."""
    h = hashlib.blake2b(repr(model.config).encode(), digest_size=16)
    for leaf in jax.tree.leaves(model.state):
        flat = np.asarray(leaf).reshape(-1)
        h.update(f"{leaf.shape}{leaf.dtype}".encode())
        h.update(np.ascontiguousarray(flat[:: max(1, flat.size // 65536)]).tobytes())
    if _is_paths(images):
        inputs = [[os.path.realpath(f), st.st_size, st.st_mtime_ns] for f, st in ((f, os.stat(f)) for f in images)]
    else:
        inputs = hashlib.blake2b(np.ascontiguousarray(images, np.float32).tobytes(), digest_size=16).hexdigest()
    mesh = None if opts.mesh is None else dict(opts.mesh.shape)
    run = dict(ttt_steps=opts.ttt_steps, stream_chunk=opts.stream_chunk, mesh=mesh, host_offload=opts.host_offload,
               memory_budget=opts.memory_budget, frames_chunk=opts.frames_chunk)
    return json.loads(json.dumps({"model": h.hexdigest(), "inputs": inputs, "load": load, "run": run}, default=str))


def _run_into(model, images, opts: ExecOptions, sink, stats: dict | None = None):
    """One run (map for TTT models: predictions and the scene at once) with every per-view output, the
    images and the cameras' geometry in `sink`, each block checked finite -> the Scene or None."""
    mode = "map" if model.config.is_ttt else "predict"
    checked = _Finite(sink)
    preds, extras = runtime.run(model, mode, images, opts, sink=checked, stats=stats)
    pose = parallel.gather(preds["pose_enc"])
    check_finite({"pose_enc": pose})
    if not isinstance(images, runtime.ViewSource):  # on disk, the images are already there
        sink.put("images", 0, np.asarray(preds["images"]))
    _geometry(checked, pose, preds["images"].shape[-2:])  # cameras from a finite pose can still be infinite
    return Scene.from_run(model, preds, extras) if mode == "map" else None


def _geometry(sink, pose_enc, hw) -> None:
    """extrinsic, intrinsic and world_points_from_depth (as `with_geometry`), a block of views at a time."""
    ext, K = (np.asarray(a) for a in pose_encoding_to_extri_intri(pose_enc, hw))
    for k, v in (("pose_enc", pose_enc), ("extrinsic", ext), ("intrinsic", K)):
        sink.put(k, 0, v)
    depth = sink.arrays().get("depth")
    if depth is None:
        return
    depth = depth if store.is_lazy(depth) else depth[0]
    for a in range(0, len(depth), store.ROWS_PER_READ):
        block = store.views(depth, a, a + store.ROWS_PER_READ)
        e = a + len(block)
        sink.put("world_points_from_depth", a,
                 np.asarray(unproject_depth_map_to_point_map(block, ext[0, a:e], K[0, a:e]))[None])


class _Finite:
    """A sink that refuses blocks with NaN/Inf (a damaged checkpoint or input) before they are kept."""

    def __init__(self, sink):
        self.sink, self.scratch, self.journal = sink, sink.scratch, getattr(sink, "journal", None)

    def put(self, key: str, start: int, block) -> None:
        block = np.asarray(block)
        if np.issubdtype(block.dtype, np.floating) and not np.isfinite(block).all():
            raise ValueError(f"the model's predictions are not finite ({key}: {block.size - np.isfinite(block).sum()}"
                             f" NaN/Inf values in views {start}..{start + block.shape[1] - 1}); the checkpoint or "
                             "the input is broken, nothing was written")
        self.sink.put(key, start, block)

    def arrays(self) -> dict:
        return self.sink.arrays()


def load_inputs(images, *, mode: str, fps: float, size: int, progress: bool, to: str | None = None,
                patch: int = 14):
    """(images [S, 3, H, W], frames) from paths (loaded as the demos do) or an array ([1,] S, 3, H, W).

    to: a DiskArray file path; the images are written there (one at a time for paths, host memory
    then holds one image) and the DiskArray is returned in place of the array.
    """
    if _is_paths(images):
        if to is None:
            return load_images(images, mode=mode, size=size, fps=fps, progress=progress)
        return load_images_to(images, to, mode=mode, size=size, fps=fps, progress=progress)
    arr = np.asarray(images, np.float32)
    arr = arr[0] if arr.ndim == 5 else arr
    if to is None:
        return arr, _as_frames(arr)
    runtime.validate_images(arr, patch)  # before anything is written
    disk = store.DiskArray.create(to, arr.shape, np.float32)
    disk.write(0, arr)
    return disk, _as_frames(arr)


def _is_paths(images) -> bool:
    return isinstance(images, (str, os.PathLike)) or (isinstance(images, (list, tuple)) and bool(images)
                                                       and isinstance(images[0], (str, os.PathLike)))
