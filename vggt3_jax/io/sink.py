"""The output sink: per-view outputs written to a folder as they are produced, opened lazily.

With a disk sink, N is bounded by disk, not host memory: a streamed run hands each minibatch's dense
outputs to the sink the moment they leave the device (`runtime.sinks`), and keeps its own tokens
between layers in the sink's scratch folder (`store.Spill`). The folder's layout (one scene, batch axis dropped):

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

from vggt3_jax.data.images import Frame
from vggt3_jax.io.atomic import write_json
from vggt3_jax.io.npy import load_npy
from vggt3_jax.io.store import DiskArray

SMALL_KEYS = ("pose_enc", "extrinsic", "intrinsic")  # a few floats per view: read into memory
SCRATCH = ".scratch"


class DiskSink:
    """Per-view outputs of one scene ([1, n, ...] blocks of views) into `folder` as `.npy` files: I/O only
    (what the values are, and whether they are good, is the caller's business)."""

    def __init__(self, folder: str, num_views: int, journal=None):
        """journal: a resumable run's record (`io.journal`); outputs an interrupted run wrote are
        opened, not recreated, and the streamed run records its progress in it."""
        self.folder, self.num_views, self._arrays = os.path.abspath(folder), num_views, {}
        self.journal = journal
        os.makedirs(self.folder, exist_ok=True)

    @property
    def scratch(self) -> str:
        """Where a streamed run spills its tokens (removed by `close`)."""
        return os.path.join(self.folder, SCRATCH)

    def put(self, key: str, start: int, block) -> None:
        """Views [start, start + n) of output `key` from a [1, n, ...] block."""
        block = np.asarray(block)
        if block.ndim < 2 or block.shape[0] != 1 or start + block.shape[1] > self.num_views:
            raise ValueError(f"a disk sink holds one scene of {self.num_views} views: expected [1, views, ...] "
                             f"blocks of {key!r} within them, got {block.shape} at view {start}")
        if key not in self._arrays:
            path, shape = os.path.join(self.folder, key + ".npy"), (self.num_views, *block.shape[2:])
            old = self._written(path) if self.journal is not None and self.journal.resumed else None
            fits = old is not None and old.shape == shape and old.dtype == block.dtype
            self._arrays[key] = old if fits else DiskArray.create(path, shape, block.dtype)
        self._arrays[key].write(start, block[0])

    @staticmethod
    def _written(path: str):
        """The output an interrupted run began (its recorded views are intact), or None."""
        try:
            return DiskArray(path)
        except (OSError, ValueError):
            return None

    def arrays(self) -> dict:
        return dict(self._arrays)

    def close(self) -> None:
        shutil.rmtree(self.scratch, ignore_errors=True)


def write_frames(folder: str, frames) -> None:
    write_json(os.path.join(folder, "frames.json"), {"frames": [dataclasses.asdict(f) for f in frames]})


def read_frames(folder: str) -> list:
    """The frames of `write_frames`; a damaged frames.json is one ValueError naming it."""
    path = os.path.join(folder, "frames.json")
    try:
        with open(path, encoding="utf-8") as f:
            frames = json.load(f)["frames"]
        out = [Frame(str(d["name"]), str(d["source"]), tuple(int(v) for v in d["orig_hw"]),
                     tuple(float(v) for v in d["offset_xy"]), tuple(float(v) for v in d["scale_xy"])) for d in frames]
    except (ValueError, KeyError, TypeError, IndexError) as e:  # bad JSON or UTF-8 are ValueErrors
        why = f"no {e.args[0]!r}" if isinstance(e, KeyError) else str(e)
        raise ValueError(f"{path}: not a frames file ({why}); expected the frames.json a reconstruction "
                         "writes") from None
    if any(len(f.orig_hw) != 2 or len(f.offset_xy) != 2 or len(f.scale_xy) != 2 for f in out):
        raise ValueError(f"{path}: a frame without two sizes, offsets or scales; expected the frames.json a "
                         "reconstruction writes")
    return out


def open_predictions(folder: str) -> dict:
    """The `.npy` outputs of `folder`: per-view ones as DiskArrays, the small camera ones in memory."""
    out = {}
    for name in sorted(os.listdir(folder)):
        key, ext = os.path.splitext(name)
        if ext == ".npy":
            path = os.path.join(folder, name)
            out[key] = load_npy(path) if key in SMALL_KEYS else DiskArray(path)  # damaged: one line naming it
    return out
