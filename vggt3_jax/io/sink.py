"""The output sink: per-view outputs written to a folder as they are produced, opened lazily.

With a sink, N is bounded by disk, not host memory: a streamed run hands each minibatch's dense
outputs to the sink the moment they leave the device, and keeps its own tokens between layers in
the sink's scratch folder (`store.Spill`). The folder's layout (one scene, batch axis dropped):

    predictions/
      images.npy                   [S, 3, H, W] float32, the model-input images in [0, 1]
      depth.npy                    [S, H, W, 1] float32
      depth_conf.npy               [S, H, W]    float32
      world_points.npy             [S, H, W, 3] float32 (point head)
      world_points_conf.npy        [S, H, W]    float32
      world_points_from_depth.npy  [S, H, W, 3] float32 (depth unprojected with the predicted cameras)
      pose_enc.npy [S, 9], extrinsic.npy [S, 3, 4], intrinsic.npy [S, 3, 3] (model-input pixels)
      frames.json                  each view's name, source file, original size, crop/pad offset, scale

Every `.npy` is a plain NumPy file (`np.load(path, mmap_mode="r")` reads any of them);
`Reconstruction.open(folder)` opens them as `store.DiskArray`s, reading a view only when asked.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import numpy as np

from vggt3_jax.io.store import DiskArray

SMALL_KEYS = ("pose_enc", "extrinsic", "intrinsic")  # a few floats per view: read into memory
SCRATCH = ".scratch"


class OutputSink:
    """Per-view outputs of one scene ([1, S, ...] blocks of views) into `folder` as `.npy` files."""

    def __init__(self, folder: str, num_views: int):
        self.folder, self.num_views, self._arrays = os.path.abspath(folder), num_views, {}
        os.makedirs(self.folder, exist_ok=True)

    @property
    def scratch(self) -> str:
        """Where a streamed run spills its tokens (removed by `close`)."""
        return os.path.join(self.folder, SCRATCH)

    def put(self, key: str, start: int, block) -> None:
        """Views [start, start + n) of output `key` from a [1, n, ...] block; views past S (padding) are dropped."""
        block = np.asarray(block)
        if block.ndim < 2 or block.shape[0] != 1:
            raise ValueError(f"an output sink holds one scene: expected [1, views, ...] blocks of {key!r}, got "
                             f"{block.shape}")
        block = block[0, :max(self.num_views - start, 0)]
        if np.issubdtype(block.dtype, np.floating) and not np.isfinite(block).all():
            raise ValueError(f"the model's predictions are not finite ({key}: {block.size - np.isfinite(block).sum()}"
                             f" NaN/Inf values in views {start}..{start + len(block) - 1}); the checkpoint or the "
                             "input is broken")
        if key not in self._arrays:
            self._arrays[key] = DiskArray.create(os.path.join(self.folder, key + ".npy"),
                                                 (self.num_views, *block.shape[1:]), block.dtype)
        if len(block):
            self._arrays[key].write(start, block)

    def put_all(self, preds: dict) -> None:
        """Whole [1, S, ...] outputs of an in-memory run."""
        for k, v in preds.items():
            if not isinstance(v, list):
                self.put(k, 0, v)

    def arrays(self) -> dict:
        return dict(self._arrays)

    def close(self) -> None:
        shutil.rmtree(self.scratch, ignore_errors=True)


def write_frames(folder: str, frames) -> None:
    from vggt3_jax.io.atomic import write_json

    write_json(os.path.join(folder, "frames.json"), {"frames": [dataclasses.asdict(f) for f in frames]})


def read_frames(folder: str) -> list:
    from vggt3_jax.data.images import Frame

    with open(os.path.join(folder, "frames.json")) as f:
        return [Frame(d["name"], d["source"], tuple(d["orig_hw"]), tuple(d["offset_xy"]), tuple(d["scale_xy"]))
                for d in json.load(f)["frames"]]


def open_predictions(folder: str) -> dict:
    """The `.npy` outputs of `folder`: per-view ones as DiskArrays, the small camera ones in memory."""
    out = {}
    for name in sorted(os.listdir(folder)):
        key, ext = os.path.splitext(name)
        if ext == ".npy":
            path = os.path.join(folder, name)
            out[key] = np.load(path) if key in SMALL_KEYS else DiskArray(path)
    return out


def reconstruct_to_disk(model, images, output_dir: str, *, overwrite: bool, mode: str, ttt_steps, mesh,
                        stream_chunk, fps: float, size: int, progress: bool):
    """`reconstruct(..., output_dir=)`: images, predictions and geometry into output_dir/predictions/."""
    from vggt3_jax import runtime
    from vggt3_jax.io import export
    from vggt3_jax.reconstruction import Reconstruction, load_inputs
    from vggt3_jax.runtime.localization import Scene

    export.check_writable(output_dir, overwrite)
    with export.replaced_dir(output_dir, overwrite=True) as tmp:
        folder = os.path.join(tmp, "predictions")
        os.makedirs(folder)
        disk, frames = load_inputs(images, mode=mode, fps=fps, size=size, progress=progress,
                                   to=os.path.join(folder, "images.npy"), patch=model.config.patch_size)
        sink = OutputSink(folder, len(frames))
        try:
            ttt = model.config.mixer.kind == "ttt"
            preds, extras = runtime.run(model, "map" if ttt else "predict", disk, ttt_steps=ttt_steps, mesh=mesh,
                                        stream_chunk=stream_chunk, sink=sink)
        finally:
            sink.close()
        scene = Scene.from_run(model, preds, extras) if ttt else None
        _geometry(sink, np.asarray(preds["pose_enc"]), disk.shape[-2:])
        write_frames(folder, frames)
        if scene is not None:
            scene.save(os.path.join(tmp, "scene.npz"))
    pred = os.path.join(os.path.abspath(output_dir), "predictions")
    return Reconstruction(open_predictions(pred), frames, scene, folder=pred)


def _geometry(sink: OutputSink, pose_enc, hw) -> None:
    """extrinsic, intrinsic and world_points_from_depth (as `with_geometry`), a block of views at a time."""
    from vggt3_jax.ops.geometry import pose_encoding_to_extri_intri, unproject_depth_map_to_point_map

    ext, K = (np.asarray(a) for a in pose_encoding_to_extri_intri(pose_enc, hw))
    for k, v in (("pose_enc", pose_enc), ("extrinsic", ext), ("intrinsic", K)):
        sink.put(k, 0, v)
    depth = sink.arrays().get("depth")
    for a, block in (depth.blocks() if depth is not None else ()):
        e = a + len(block)
        sink.put("world_points_from_depth", a,
                 np.asarray(unproject_depth_map_to_point_map(block, ext[0, a:e], K[0, a:e]))[None])
