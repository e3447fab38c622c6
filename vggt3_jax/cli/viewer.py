"""`infer.py view DIR`: a saved reconstruction in a viser web viewer (optional extra `view`).

The controls of the official VGGT viser demo: the confidence percentile, a frame filter, points from
depth or the point head, point size, the input images on the camera frustums, and — for a folder
written after bundle adjustment — the predicted or the refined cameras. Points are recomputed from
the saved predictions whenever a control changes (at most MAX_POINTS are sent to the browser); the
panel says how many are drawn. The first view is the first camera's, backed off a little along its
axis (`first_view`), so the scene fills the page instead of sitting as a speck in the middle.
`infer.py app` shows the same view of each run it finishes (vggt3_jax/cli/app.py).
"""

from __future__ import annotations

import dataclasses
import socket
import time

import numpy as np

MAX_POINTS = 2_000_000  # what a browser draws smoothly
THUMB = 160  # longest side of the images drawn on the frustums


def _wxyz(rot: np.ndarray) -> np.ndarray:
    from vggt3_jax.ops.geometry import mat_to_quat

    x, y, z, w = np.asarray(mat_to_quat(rot))
    return np.array([w, x, y, z])


def _thumb(chw: np.ndarray) -> np.ndarray:
    import cv2

    img = (np.moveaxis(np.asarray(chw), 0, -1) * 255).round().astype(np.uint8)
    s = THUMB / max(img.shape[:2])
    return cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                      interpolation=cv2.INTER_AREA) if s < 1 else img


class SceneView:
    """The reconstruction(s), the GUI controls and the scene they draw on one viser server."""

    def __init__(self, server, rec, predicted=None, percentile: float = 50.0):
        self.server, self.recs = server, {"bundle adjusted": rec, "predicted": predicted} if predicted else {"": rec}
        names = ["all", *rec.names]
        gui = server.gui
        self.percentile = gui.add_slider("confidence percentile", 0, 99, 1, min(99, round(percentile)))
        self.frames = gui.add_dropdown("points from frames", names, initial_value="all")
        self.source = gui.add_dropdown("points from", ["depth", "pointmap"], initial_value="depth")
        self.point_size = gui.add_slider("point size", 0.001, 0.05, 0.001, 0.005)
        self.show_cameras = gui.add_checkbox("show cameras", True)
        self.cameras = (gui.add_dropdown("cameras", list(self.recs), initial_value="bundle adjusted")
                        if predicted else None)
        self.drawn = gui.add_markdown("")  # the count, in the page (what a browser test reads)
        self.centre = None
        self.scale = 0.03 * first_view(rec, np.zeros(3))["distance"]  # frustums in proportion to the scene
        for control in (self.percentile, self.frames, self.source, self.cameras):
            if control is not None:
                control.on_update(lambda _: self.draw_points())
        self.point_size.on_update(lambda _: self.draw_points())
        self.show_cameras.on_update(lambda _: self.draw_cameras())
        if self.cameras is not None:
            self.cameras.on_update(lambda _: self.draw_cameras())
        self.draw_points()
        self.draw_cameras()

    @property
    def rec(self):
        return self.recs[self.cameras.value if self.cameras is not None else ""]

    def draw_points(self) -> int:
        views = None if self.frames.value == "all" else [self.rec.names.index(self.frames.value)]
        xyz, rgb = self.rec.points(float(self.percentile.value), self.source.value, max_points=MAX_POINTS,
                                   views=views)  # a filtered frame: only that view is read
        if self.centre is None:  # fixed at the first draw, so the view does not jump when filtering
            self.centre = xyz.mean(0) if len(xyz) else np.zeros(3)
        self.server.scene.add_point_cloud("/points", points=(xyz - self.centre).astype(np.float32), colors=rgb,
                                          point_size=float(self.point_size.value))
        self.drawn.content = f"**{len(xyz):,}** points drawn"
        return len(xyz)

    def draw_cameras(self) -> None:
        rec = self.rec
        c2w = np.linalg.inv(np.concatenate([rec.extrinsic, np.tile([[[0, 0, 0, 1]]], (len(rec.frames), 1, 1))], 1))
        h, w = rec.predictions["images"].shape[-2:]
        for i, name in enumerate(rec.names):
            K = rec.intrinsic[i]
            self.server.scene.add_camera_frustum(
                f"/cameras/{i:04d}", fov=float(2 * np.arctan(h / 2 / K[1, 1])), aspect=w / h, scale=self.scale,
                image=_thumb(rec.predictions["images"][i]), wxyz=_wxyz(c2w[i, :3, :3]),
                position=c2w[i, :3, 3] - self.centre, visible=bool(self.show_cameras.value))


def first_view(rec, centre: np.ndarray, back_off: float = 0.5) -> dict:
    """The initial camera: the first view's pose, moved back along its axis by `back_off` times the median
    depth of its points (so its own frustum and its neighbours show too), looking at that depth; OpenCV's
    camera y points down, so the camera's -y is up. Positions are relative to `centre`, as drawn."""
    w2c = np.asarray(rec.extrinsic[0], np.float64)
    rot, centre0 = w2c[:, :3], -w2c[:, :3].T @ w2c[:, 3]
    forward, up = rot[2], -rot[1]  # the camera's z and -y axes in world coordinates
    depth = np.asarray(rec.view_depth(0)).reshape(-1)
    depth = depth[np.isfinite(depth) & (depth > 0)]
    dist = float(np.median(depth)) if len(depth) else 1.0
    h = rec.predictions["images"].shape[-2]
    return dict(position=centre0 - back_off * dist * forward - centre, look_at=centre0 + dist * forward - centre,
                up=up, fov=float(2 * np.arctan(h / 2 / rec.intrinsic[0][1, 1])), distance=dist)


def frame_first_view(server, view: SceneView) -> None:
    """New browser tabs (and viser's Reset View) start from `first_view`, the scene's up being the camera's."""
    pose = first_view(view.rec, view.centre)
    server.scene.set_up_direction(pose["up"])
    server.initial_camera.fov = min(pose["fov"] * 1.2, np.radians(100))  # a little wider than the photo
    server.initial_camera.up = pose["up"]
    server.initial_camera.position = pose["position"]
    server.initial_camera.look_at = pose["look_at"]


def open_scene(folder: str):
    """(reconstruction, the same with the predicted cameras when bundle adjustment refined them, or None)."""
    from vggt3_jax.reconstruction import Reconstruction
    from vggt3_jax.reconstruction.ba.refine import with_cameras

    rec = Reconstruction.open(folder)
    if rec.cameras_before_ba is None:
        return rec, None
    return rec, dataclasses.replace(with_cameras(rec, *rec.cameras_before_ba), refine_report=None)


def addresses(host: str, port: int) -> list[str]:
    """The URLs a browser can open: the host itself, or this machine's names when bound to all interfaces."""
    if host not in ("0.0.0.0", "::", ""):
        return [f"http://{host}:{port}"]
    names = [f"http://localhost:{port}", f"http://{socket.gethostname()}:{port}"]
    try:
        names.append(f"http://{socket.gethostbyname(socket.gethostname())}:{port}")
    except OSError:
        pass
    return list(dict.fromkeys(names))


def serve(folder: str, port: int = 8080, host: str = "127.0.0.1", block: bool = True, percentile: float = 50.0):
    """Serve `folder` (a saved reconstruction); returns (server, SceneView) when not blocking. `percentile`:
    the confidence slider's first value (the app passes the run's)."""
    import viser

    rec, predicted = open_scene(folder)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    view = SceneView(server, rec, predicted, percentile)
    frame_first_view(server, view)
    port = server.get_port()  # the port bound (viser moves on when the one asked for is taken)
    print(f"viewer at {' or '.join(addresses(host, port))} ({len(rec.frames)} cameras); Ctrl-C stops it",
          flush=True)
    if not block:
        return server, view
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        server.stop()
