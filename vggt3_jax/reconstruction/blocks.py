"""New per-view arrays of a reconstruction, made a block of views at a time: in memory for an in-memory
reconstruction, as `store.DiskArray`s for an on-disk one (so a transform of N views never holds them all).

An on-disk reconstruction's new arrays go to PREDICTIONS/.derived/ (unique names, so the arrays they are
made from stay readable); `Reconstruction.save` into its own folder moves them into place.
"""

from __future__ import annotations

import dataclasses
import os
import uuid

import numpy as np

from vggt3_jax.io import store
from vggt3_jax.ops.geometry import extri_intri_to_pose_encoding, unproject_depth_map_to_point_map

DERIVED = ".derived"


def derived_dir(rec) -> str | None:
    return None if rec.folder is None else os.path.join(rec.folder, DERIVED)


BLOCK_BYTES = 2**26  # new arrays made at most this many bytes of views at a time (at least one view)


def map_views(rec, fn, out_specs: dict, reads: tuple) -> dict:
    """{key: array} of the new arrays: fn(start, {key: block of `reads`}) -> {key: block} per block of
    views (at most store.ROWS_PER_READ, and about BLOCK_BYTES of new arrays: 64 MiB, which keeps an on-disk
    transform's peak memory flat in the number of views, benchmarks/frame_memory.py); out_specs {key: (per-view
    shape, dtype)}."""
    s = len(rec.frames)
    folder = derived_dir(rec)
    if folder is not None:
        os.makedirs(folder, exist_ok=True)
        token = uuid.uuid4().hex[:8]
        out = {k: store.DiskArray.create(os.path.join(folder, f"{k}-{token}.npy"), (s, *shape), dtype)
               for k, (shape, dtype) in out_specs.items()}
    else:
        out = {k: np.empty((s, *shape), dtype) for k, (shape, dtype) in out_specs.items()}
    per_view = sum(int(np.prod(shape)) * np.dtype(dt).itemsize for shape, dt in out_specs.values())
    rows = max(1, min(store.ROWS_PER_READ, BLOCK_BYTES // max(per_view, 1)))
    for a in range(0, s, rows):
        e = min(a + rows, s)
        blocks = fn(a, {k: store.views(rec.predictions[k], a, e) for k in reads if k in rec.predictions})
        for k, v in blocks.items():
            if folder is not None:
                out[k].write(a, v)
            else:
                out[k][a:e] = v
    return out


def unproject(depth, extrinsic, intrinsic) -> np.ndarray:
    """World points [n, H, W, 3] float32 from depth [n, H, W(, 1)] (the official unprojection)."""
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731  (the official unprojection is float32)
    return f32(unproject_depth_map_to_point_map(f32(depth), f32(extrinsic), f32(intrinsic)))


def with_cameras(rec, extrinsic, intrinsic, depth_scale: float = 1.0, points=None):
    """`rec` with these cameras ([S, 3, 4] camera-from-world, [S, 3, 3] at the arrays' size), its depth
    times depth_scale, the point head's points mapped by `points` (a function of [.., 3] arrays; None:
    unchanged) and what depends on them (pose encoding, points from depth) made anew, block by block."""
    p = dict(rec.predictions)
    ext, K = np.asarray(extrinsic, np.float32), np.asarray(intrinsic, np.float32)
    p["extrinsic"], p["intrinsic"] = ext, K
    hw = p["images"].shape[-2:]
    p["pose_enc"] = np.asarray(extri_intri_to_pose_encoding(ext, K, hw), np.float32)
    if "depth" not in p:
        return dataclasses.replace(rec, predictions=p)
    specs = {"world_points_from_depth": ((*hw, 3), np.float32)}
    if depth_scale != 1.0:
        specs["depth"] = ((*hw, 1), np.float32)
    if points is not None and "world_points" in p:
        specs["world_points"] = ((*hw, 3), np.float32)

    def block(a, got):
        depth = got["depth"] * np.float32(depth_scale) if depth_scale != 1.0 else got["depth"]
        out = {"world_points_from_depth": unproject(depth, ext[a:a + len(depth)], K[a:a + len(depth)])}
        if "depth" in specs:
            out["depth"] = depth
        if "world_points" in specs:
            out["world_points"] = np.asarray(points(got["world_points"]), np.float32)
        return out

    p.update(map_views(rec, block, specs, ("depth", "world_points")))
    return dataclasses.replace(rec, predictions=p)
