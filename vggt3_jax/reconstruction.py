"""The notebook API: `rec = vggt3_jax.reconstruct(model, images)` and the Reconstruction it returns."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from . import export
from .data.images import Frame
from .data.preprocess import intrinsics_to_original, load_images
from .options import INFER_TTT_STEPS

NPZ_KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "images", "extrinsic",
            "intrinsic", "world_points_from_depth")


@dataclasses.dataclass
class Reconstruction:
    """Predictions for S views (batch axis dropped), the frames they came from, and the fitted Scene."""

    predictions: dict  # numpy arrays: pose_enc [S,9], depth [S,H,W,1], extrinsic [S,3,4], intrinsic [S,3,3], ...
    frames: list
    scene: object = None  # a localization Scene for TTT models
    refine_report: object = None  # the RefineReport of bundle adjustment, when `refine` made this one

    def refine(self, **kw) -> Reconstruction:
        """Bundle-adjusted cameras (pycolmap; `vggt3_jax.refine.refine` has the options, e.g. known
        `intrinsics=` at the original size); the report is `.refine_report` and is saved with it."""
        from .refine import refine

        out, report = refine(self, **kw)
        return dataclasses.replace(out, refine_report=report)

    def with_intrinsics(self, K_orig) -> Reconstruction:
        """Known intrinsics ([3, 3] or [S, 3, 3], original image size) in place of the predicted ones."""
        from .refine import with_intrinsics

        return with_intrinsics(self, K_orig)

    @property
    def extrinsic(self) -> np.ndarray:
        """Camera-from-world [S, 3, 4] (OpenCV axes), in the first camera's frame."""
        return self.predictions["extrinsic"]

    @property
    def intrinsic(self) -> np.ndarray:
        """[S, 3, 3] at the model-input resolution."""
        return self.predictions["intrinsic"]

    @property
    def intrinsic_original(self) -> np.ndarray:
        """[S, 3, 3] at each image's original resolution."""
        return np.stack([intrinsics_to_original(K, f) for K, f in zip(self.intrinsic, self.frames)])

    @property
    def depth(self) -> np.ndarray:
        return self.predictions["depth"][..., 0]

    @property
    def depth_conf(self) -> np.ndarray:
        return self.predictions["depth_conf"]

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.frames]

    def points(self, conf_percentile: float = 50.0, source: str = "depth", with_index: bool = False):
        """Confidence-filtered coloured points: (xyz [M,3], rgb uint8 [M,3]) (+ (view, v, u) indices).

        source "depth": depth unprojected with the predicted cameras (usually the more accurate);
        "pointmap": the point head. Keeps conf ≥ the given percentile of all views' confidences and drops
        pixels that lie in padding (outside the original image).
        """
        if source not in ("depth", "pointmap"):
            raise ValueError(f"source must be 'depth' or 'pointmap', got {source!r}")
        xyz = self.predictions["world_points_from_depth" if source == "depth" else "world_points"]
        conf = self.predictions["depth_conf" if source == "depth" else "world_points_conf"]
        keep = (conf >= np.percentile(conf, conf_percentile)) & (conf > 1e-5) & self._inside_original()
        keep &= np.isfinite(xyz).all(-1)
        idx = np.nonzero(keep)
        rgb = (np.moveaxis(self.predictions["images"], 1, -1)[idx] * 255).round().astype(np.uint8)
        out = (xyz[idx].astype(np.float32), rgb)
        return (*out, np.stack(idx, -1)) if with_index else out

    def _inside_original(self) -> np.ndarray:
        s, _, h, w = self.predictions["images"].shape
        v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        masks = []
        for f in self.frames:
            x = (u + 0.5 - f.offset_xy[0]) * f.scale_xy[0]
            y = (v + 0.5 - f.offset_xy[1]) * f.scale_xy[1]
            masks.append((x >= 0) & (x < f.orig_hw[1]) & (y >= 0) & (y < f.orig_hw[0]))
        return np.stack(masks)

    def to_colmap(self, out_dir: str, conf_percentile: float = 50.0, source: str = "depth",
                  max_points: int = 100_000, seed: int = 0):
        """A COLMAP sparse model (for Gaussian splatting) with intrinsics at the original image sizes."""
        with export.staged_output(out_dir) as tmp:
            rec = self._colmap(tmp, conf_percentile, source, max_points, seed)
        return rec

    def _colmap(self, folder, conf_percentile, source, max_points, seed):
        xyz, rgb, idx = self.points(conf_percentile, source, with_index=True)
        if len(xyz) > max_points:
            pick = np.sort(np.random.default_rng(seed).choice(len(xyz), max_points, replace=False))
            xyz, rgb, idx = xyz[pick], rgb[pick], idx[pick]
        f = [self.frames[i] for i in idx[:, 0]]
        uv = np.stack([[(u - fr.offset_xy[0]) * fr.scale_xy[0], (v - fr.offset_xy[1]) * fr.scale_xy[1]]
                       for (_, v, u), fr in zip(idx, f)]) if len(idx) else np.zeros((0, 2))
        return export.write_colmap(folder, self.names, [fr.orig_hw for fr in self.frames], self.intrinsic_original,
                                   self.extrinsic, xyz, rgb, uv, idx[:, 0])

    def save(self, out_dir: str, conf_percentile: float = 50.0, source: str = "depth",
             overwrite: bool = False) -> dict:
        """All outputs into `out_dir`, written atomically: predictions.npz, points.ply, scene.glb,
        sparse/0/ (COLMAP) beside images/ (the original images), transforms.json (nerfstudio),
        depth/ (16-bit PNG + preview), cameras.json, scene.npz (TTT models) and bundle_adjustment.json
        (after `refine`).

        A non-empty `out_dir` is refused unless overwrite, which replaces it whole (never a mix of two
        runs' files; the old folder stays until the new one is complete)."""
        export.check_writable(out_dir, overwrite)
        with export.replaced_dir(out_dir, overwrite=True) as tmp:
            p = self.predictions
            np.savez(os.path.join(tmp, "predictions.npz"), **{k: p[k] for k in NPZ_KEYS if k in p})
            xyz, rgb = self.points(conf_percentile, source)
            export.write_ply(os.path.join(tmp, "points.ply"), xyz, rgb)
            export.write_glb(os.path.join(tmp, "scene.glb"), xyz, rgb, self.extrinsic, self.intrinsic,
                             p["images"].shape[-2:])
            self._colmap(os.path.join(tmp, "sparse", "0"), conf_percentile, source, 100_000, 0)
            export.write_original_images(os.path.join(tmp, "images"), self.frames, p["images"])
            export.write_json(os.path.join(tmp, "transforms.json"),
                              export.transforms_json(self.names, [f.orig_hw for f in self.frames],
                                                     self.intrinsic_original, self.extrinsic))
            scales = export.write_depth_pngs(os.path.join(tmp, "depth"), self.depth, self.names)
            export.write_json(os.path.join(tmp, "cameras.json"), self._cameras_json(scales))
            if self.scene is not None:
                self.scene.save(os.path.join(tmp, "scene.npz"))
            if self.refine_report is not None:
                export.write_json(os.path.join(tmp, "bundle_adjustment.json"), self.refine_report.to_json())
        return {"points": len(xyz), "views": len(self.frames), "out_dir": os.path.abspath(out_dir)}

    def _cameras_json(self, depth_scales) -> dict:
        c2w = np.linalg.inv(np.concatenate([self.extrinsic, np.tile([[[0, 0, 0, 1]]], (len(self.frames), 1, 1))], 1))
        views = []
        for i, f in enumerate(self.frames):
            views.append(dict(name=f.name, source=f.source, original_size_hw=list(f.orig_hw),
                              model_size_hw=list(self.predictions["images"].shape[-2:]),
                              intrinsic=self.intrinsic_original[i].tolist(), intrinsic_model=self.intrinsic[i].tolist(),
                              cam_from_world=self.extrinsic[i].tolist(), world_from_cam=c2w[i].tolist(),
                              depth_png_scale=depth_scales[i]))
        return {"convention": "OpenCV camera axes; cam_from_world maps world points to camera coordinates; "
                              "world = first camera's frame, scene scale normalised (not metric); "
                              "depth = png value × depth_png_scale", "views": views}


def _as_frames(images: np.ndarray) -> list:
    s, _, h, w = images.shape
    return [Frame(f"view_{i:04d}.png", "<array>", (h, w), (0.0, 0.0), (1.0, 1.0)) for i in range(s)]


def reconstruct(model, images, *, mode: str = "crop", ttt_steps=INFER_TTT_STEPS, mesh=None, stream_chunk=None,
                fps: float = 1.0, size: int | None = None, progress: bool = False) -> Reconstruction:
    """Reconstruct a folder, a list of paths (images or videos) or an array [S,3,H,W] in [0, 1].

    Paths are loaded and preprocessed as the official demos do (`mode` crop|pad at width/long side
    `size`, default the model's own image size: 518 for the official models); TTT models also return
    the fitted localization Scene (`rec.scene`), streamed or not.
    """
    import vggt3_jax

    size = size or model.config.dino.img_size
    if isinstance(images, (str, os.PathLike)) or (isinstance(images, (list, tuple)) and images
                                                   and isinstance(images[0], (str, os.PathLike))):
        arr, frames = load_images(images, mode=mode, fps=fps, target=size, progress=progress)
    else:
        arr = np.asarray(images, np.float32)
        arr = arr[0] if arr.ndim == 5 else arr
        frames = _as_frames(arr)
    scene = None
    if model.config.mixer.kind == "ttt":  # map: predictions and the fitted scene in one run (streamed too)
        scene, preds = model.map(arr, ttt_steps=ttt_steps, mesh=mesh, stream_chunk=stream_chunk,
                                 return_predictions=True)
    else:
        preds = model(arr, ttt_steps=ttt_steps, mesh=mesh, stream_chunk=stream_chunk)
    preds = vggt3_jax.with_geometry(dict(preds))
    preds = vggt3_jax.gather({k: v for k, v in preds.items() if k != "pose_enc_list"})
    check_finite(preds)
    return Reconstruction({k: np.asarray(v)[0] for k, v in preds.items()}, frames, scene)


def check_finite(preds: dict):
    """Refuse predictions with NaN/Inf (a damaged checkpoint or input) before anything is written."""
    bad = {k: int(np.size(v) - np.isfinite(v).sum()) for k, v in preds.items()
           if np.issubdtype(np.asarray(v).dtype, np.floating) and not np.isfinite(v).all()}
    if bad:
        raise ValueError("the model's predictions are not finite (" + ", ".join(f"{k}: {n} NaN/Inf values"
                         for k, n in bad.items()) + "); the checkpoint or the input is broken, nothing was written")
