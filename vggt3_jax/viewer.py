"""`infer.py view DIR`: a saved reconstruction in a viser web viewer on localhost (optional extra)."""

from __future__ import annotations

import json
import os
import time

import numpy as np


def _wxyz(rot: np.ndarray) -> np.ndarray:
    from .ops.geometry import mat_to_quat

    x, y, z, w = np.asarray(mat_to_quat(rot))
    return np.array([w, x, y, z])


def serve(folder: str, port: int = 8080):
    import trimesh
    import viser

    from .data.images import InputError

    for name in ("points.ply", "cameras.json"):
        if not os.path.isfile(os.path.join(folder, name)):
            raise InputError(f"{folder}: no {name}; expected a folder written by `infer.py reconstruct`")
    cloud = trimesh.load(os.path.join(folder, "points.ply"))
    with open(os.path.join(folder, "cameras.json")) as f:
        views = json.load(f)["views"]
    server = viser.ViserServer(host="127.0.0.1", port=port)
    pts = np.asarray(cloud.vertices, np.float32)
    server.scene.add_point_cloud("/points", points=pts - pts.mean(0), colors=np.asarray(cloud.colors)[:, :3],
                                 point_size=0.003)
    for i, v in enumerate(views):
        c2w, K = np.asarray(v["world_from_cam"]), np.asarray(v["intrinsic"])
        h, w = v["original_size_hw"]
        server.scene.add_camera_frustum(f"/cameras/{i:04d}", fov=2 * np.arctan(h / 2 / K[1, 1]), aspect=w / h,
                                        scale=0.05, wxyz=_wxyz(c2w[:3, :3]), position=c2w[:3, 3] - pts.mean(0))
    print(f"viewer at http://127.0.0.1:{port} ({len(pts):,} points, {len(views)} cameras); Ctrl-C stops it")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        server.stop()
