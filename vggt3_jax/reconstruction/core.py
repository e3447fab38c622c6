"""The notebook API: `rec = vggt3_jax.reconstruct(model, images)` and the Reconstruction it returns."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from vggt3_jax.data.images import Frame, InputError
from vggt3_jax.data.preprocess import intrinsics_to_model, intrinsics_to_original
from vggt3_jax.io import export, store
from vggt3_jax.io.npy import load_npz
from vggt3_jax.io.sink import open_predictions, read_frames, write_frames
from vggt3_jax.reconstruction import blocks, resample
from vggt3_jax.reconstruction.ba.refine import refine
from vggt3_jax.reconstruction.ba.tracks import model_tracker
from vggt3_jax.reconstruction.frame import PoseAlignment, in_frame
from vggt3_jax.reconstruction.intrinsics import check_intrinsics, shared_intrinsics
from vggt3_jax.runtime.localization import Scene

LAZY_MAX_POINTS = 10_000_000  # points.ply / scene.glb of an on-disk reconstruction (save's max_points)
PERCENTILE_VALUES = 2**25  # confidences an exact percentile reads at most; beyond, evenly spaced views

NPZ_KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "images", "extrinsic",
            "intrinsic", "world_points_from_depth")


@dataclasses.dataclass
class Reconstruction:
    """Predictions for S views (batch axis dropped), the frames they came from, and the fitted Scene."""

    predictions: dict  # numpy arrays: pose_enc [S,9], depth [S,H,W,1], extrinsic [S,3,4], intrinsic [S,3,3], ...
    frames: list
    scene: object = None  # a localization Scene for TTT models
    refine_report: object = None  # the RefineReport of bundle adjustment, when `refine` made this one
    folder: str | None = None  # the predictions/ folder of an on-disk (out-of-core) reconstruction
    cameras_before_ba: tuple | None = None  # (extrinsic, intrinsic) the model predicted, after `refine`
    alignment: PoseAlignment | None = None  # how `in_frame` put it into the frame of given poses
    model_input: tuple | None = None  # (frames, (H, W)) of the model input, once `at_original_size` resampled

    @classmethod
    def open(cls, folder: str) -> Reconstruction:
        """A reconstruction written by `reconstruct(..., output_dir=)` or `infer.py --out-of-core` (its
        predictions/ folder, read a view at a time) or by `save` (predictions.npz, read whole)."""

        pred = os.path.join(folder, "predictions")
        scene_path, before = os.path.join(folder, "scene.npz"), os.path.join(folder, "cameras_before_ba.npz")
        kw = dict(scene=Scene.load(scene_path) if os.path.isfile(scene_path) else None)
        if os.path.isfile(before):
            z = load_npz(before)
            kw["cameras_before_ba"] = (z["extrinsic"], z["intrinsic"])
        if os.path.isfile(os.path.join(folder, "pose_alignment.json")):
            with open(os.path.join(folder, "pose_alignment.json")) as f:
                kw["alignment"] = PoseAlignment(**json.load(f))
        if os.path.isfile(os.path.join(pred, "frames.json")):
            return cls(open_predictions(pred), read_frames(pred), folder=os.path.abspath(pred),
                       model_input=_model_input(pred), **kw)
        if os.path.isfile(pred + ".npz") and os.path.isfile(os.path.join(folder, "frames.json")):
            return cls(load_npz(pred + ".npz"), read_frames(folder), model_input=_model_input(folder), **kw)
        raise InputError(f"{folder}: no predictions/ (with frames.json) or predictions.npz and frames.json; "
                         "expected a folder written by `infer.py reconstruct` or `Reconstruction.save`")

    def refine(self, model=None, **kw) -> Reconstruction:
        """Bundle-adjusted cameras (pycolmap; `vggt3_jax.reconstruction.ba.refine.refine` has the options, e.g. known
        `intrinsics=` at the original size); the report is `.refine_report` and is saved with it.
        model: the model that made `self`; if it has a track head (VGGT-1B), its tracks are the
        correspondences (it runs again once per query view), else SIFT matches are. progress=True: bars
        over the matched pairs or the tracked query views."""

        if model is not None and model.config.track_head is not None and "tracker" not in kw:

            kw["tracker"] = model_tracker(model, self.predictions["images"])
        out, report = refine(self, **kw)
        before = self.cameras_before_ba or (self.extrinsic, self.intrinsic)
        return dataclasses.replace(out, refine_report=report, cameras_before_ba=before)

    def with_intrinsics(self, K_orig) -> Reconstruction:
        """Known intrinsics ([3, 3] or [S, 3, 3], original image size) in place of the predicted ones (the
        points from depth follow; an on-disk reconstruction a block of views at a time)."""
        K_orig = check_intrinsics(K_orig, len(self.frames))
        K = np.stack([intrinsics_to_model(k, f) for k, f in zip(K_orig, self.frames)])
        return blocks.with_cameras(self, self.extrinsic, K)

    def with_shared_camera(self) -> Reconstruction:
        """One camera for every view (e.g. a video): the per-view intrinsics' median, at the original size
        (every original image must have the same size); `refine(shared_camera=True)` fits one instead."""
        return self.with_intrinsics(shared_intrinsics(self.intrinsic_original, self.frames))

    def in_frame(self, poses, seed: int = 0) -> Reconstruction:
        """This reconstruction in the frame and scale of known camera-from-world poses: a COLMAP model or
        images.txt, a nerfstudio transforms.json, JSON {image name: 3×4 / 4×4}, or that dict itself, for
        any subset of the views (at least 2). A robust Sim(3) from the predicted to the given camera
        centres maps every camera, depth (× its scale) and point; the views with given poses take them
        exactly. `.alignment` reports the fit (`vggt3_jax.reconstruction.frame`)."""
        return in_frame(self, poses, seed)

    def at_original_size(self) -> Reconstruction:
        """Depth, confidences and points in each original image's pixel frame (crop / pad undone; removed
        regions NaN depth, zero confidence; `vggt3_jax.reconstruction.resample`), intrinsics with them.
        Apply it last: bundle adjustment and `in_frame` work at the model's size."""
        return resample.at_original_size(self)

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

    def points(self, conf_percentile: float = 50.0, source: str = "depth", with_index: bool = False,
               max_points: int | None = None, seed: int = 0, views=None):
        """Confidence-filtered coloured points: (xyz [M,3], rgb uint8 [M,3]) (+ (view, v, u) indices).

        source "depth": depth unprojected with the predicted cameras (usually the more accurate);
        "pointmap": the point head. Keeps conf ≥ the given percentile of all views' confidences and drops
        pixels that lie in padding (outside the original image). max_points: at most this many, drawn
        uniformly (seeded) from all kept points. Views are read a block at a time, so an on-disk
        reconstruction holds only the points returned (its percentile is estimated from evenly spaced
        views when the confidences exceed PERCENTILE_VALUES). views: only these view indices (the
        percentile is still of all views' confidences), and only they are read.
        """
        if source not in ("depth", "pointmap"):
            raise ValueError(f"source must be 'depth' or 'pointmap', got {source!r}")
        xyz_key, conf_key = ("world_points_from_depth", "depth_conf") if source == "depth" else \
            ("world_points", "world_points_conf")
        thresh = _percentile(self.predictions[conf_key], conf_percentile)
        blocks = _runs(range(len(self.frames)) if views is None else self._view_indices(views))
        pick = None
        if max_points is not None:  # a counting pass first, only when the points may have to be drawn
            total = sum(int(keep.sum()) for _, keep, _ in self._kept(xyz_key, conf_key, thresh, blocks, False))
            if total > max_points:
                pick = np.sort(np.random.default_rng(seed).choice(total, max_points, replace=False))
        xyz, rgb, idx, seen = [], [], [], 0
        for a, keep, (pts, img) in self._kept(xyz_key, conf_key, thresh, blocks, True):
            where, n = np.nonzero(keep), int(keep.sum())
            if pick is not None:
                sel = pick[(pick >= seen) & (pick < seen + n)] - seen
                where = tuple(w[sel] for w in where)
            seen += n
            xyz.append(pts[where].astype(np.float32))
            rgb.append((np.moveaxis(img, 1, -1)[where] * 255).round().astype(np.uint8))
            idx.append(np.stack([where[0] + a, where[1], where[2]], -1))
        out = (np.concatenate(xyz) if xyz else np.zeros((0, 3), np.float32),
               np.concatenate(rgb) if rgb else np.zeros((0, 3), np.uint8))
        return (*out, np.concatenate(idx) if idx else np.zeros((0, 3), np.int64)) if with_index else out

    def _kept(self, xyz_key, conf_key, thresh, blocks, read_rgb: bool):
        """(first view, keep mask, (xyz, images) or None) per block [a, e) of views."""
        p = self.predictions
        for a, e in blocks:
            xyz, conf = store.views(p[xyz_key], a, e), store.views(p[conf_key], a, e)
            keep = (conf >= thresh) & (conf > 1e-5) & self._inside_original(a, e) & np.isfinite(xyz).all(-1)
            yield a, keep, ((xyz, store.views(p["images"], a, e)) if read_rgb else None)

    def _view_indices(self, views) -> list[int]:
        idx = sorted({int(v) for v in np.atleast_1d(views)})
        if idx and not 0 <= idx[0] <= idx[-1] < len(self.frames):
            raise ValueError(f"views must be indices in [0, {len(self.frames)}), got {list(np.atleast_1d(views))}")
        return idx

    def _inside_original(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        s, _, h, w = self.predictions["images"].shape
        v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        masks = []
        for f in self.frames[start:stop]:
            x = (u + 0.5 - f.offset_xy[0]) * f.scale_xy[0]
            y = (v + 0.5 - f.offset_xy[1]) * f.scale_xy[1]
            masks.append((x >= 0) & (x < f.orig_hw[1]) & (y >= 0) & (y < f.orig_hw[0]))
        return np.stack(masks)

    def view_depth(self, i: int) -> np.ndarray:
        """Depth [H, W] of view i (read alone from an on-disk reconstruction)."""
        return store.views(self.predictions["depth"], i, i + 1)[0, ..., 0]

    def to_colmap(self, out_dir: str, conf_percentile: float = 50.0, source: str = "depth",
                  max_points: int = 100_000, seed: int = 0, camera_model: str = "PINHOLE",
                  shared_camera: bool = False):
        """A COLMAP sparse model (for Gaussian splatting) with intrinsics at the original image sizes:
        camera_model PINHOLE, SIMPLE_RADIAL or OPENCV (distortion as bundle adjustment fitted it, else 0),
        one camera per view or, shared_camera, one for all (`export.write_colmap`)."""
        with export.staged_output(out_dir) as tmp:
            rec = self._colmap(tmp, conf_percentile, source, max_points, seed, camera_model, shared_camera)
        return rec

    def _colmap(self, folder, conf_percentile, source, max_points, seed, camera_model="PINHOLE", shared=False):
        xyz, rgb, idx = self.points(conf_percentile, source, with_index=True, max_points=max_points, seed=seed)
        f = [self.frames[i] for i in idx[:, 0]]
        uv = np.stack([[(u - fr.offset_xy[0]) * fr.scale_xy[0], (v - fr.offset_xy[1]) * fr.scale_xy[1]]
                       for (_, v, u), fr in zip(idx, f)]) if len(idx) else np.zeros((0, 2))
        return export.write_colmap(folder, self.names, [fr.orig_hw for fr in self.frames], self.intrinsic_original,
                                   self.extrinsic, xyz, rgb, uv, idx[:, 0], camera_model, shared,
                                   _fitted(self.refine_report, self.names, camera_model))

    def save(self, out_dir: str, conf_percentile: float = 50.0, source: str = "depth", overwrite: bool = False,
             max_points: int | None = None, camera_model: str = "PINHOLE", shared_camera: bool = False) -> dict:
        """All outputs into `out_dir`, written atomically: predictions.npz (predictions/ for an on-disk
        reconstruction), frames.json, points.ply, scene.glb, sparse/0/ (COLMAP) beside images/ (the
        original images), transforms.json (nerfstudio), depth/ (16-bit PNG + preview), cameras.json,
        scene.npz (TTT models), bundle_adjustment.json and cameras_before_ba.npz (after `refine`),
        pose_alignment.json (after `in_frame`). camera_model, shared_camera: the COLMAP model's cameras
        (`to_colmap`).

        A non-empty `out_dir` is refused unless overwrite, which replaces it whole (never a mix of two
        runs' files; the old folder stays until the new one is complete). The folder an on-disk
        reconstruction lives in is completed in place. max_points caps points.ply and scene.glb (default:
        all points; LAZY_MAX_POINTS for an on-disk reconstruction)."""
        if self.folder is not None and max_points is None:
            max_points = LAZY_MAX_POINTS
        cams = (camera_model, shared_camera)
        if self.folder is not None and os.path.abspath(out_dir) == os.path.dirname(self.folder):
            with export.staged_output(out_dir) as tmp:
                out = self._write(tmp, out_dir, conf_percentile, source, max_points, cams)
            self._adopt_derived()
            return out
        export.check_writable(out_dir, overwrite)
        with export.replaced_dir(out_dir, overwrite=True) as tmp:
            return self._write(tmp, out_dir, conf_percentile, source, max_points, cams)

    def _write(self, tmp, out_dir, conf_percentile, source, max_points, cams=("PINHOLE", False)) -> dict:
        p = self.predictions
        if self.folder is None:
            np.savez(os.path.join(tmp, "predictions.npz"), **{k: p[k] for k in NPZ_KEYS if k in p})
            self._write_frames(tmp)
        else:
            self._write_predictions(os.path.join(tmp, "predictions"), out_dir)
        xyz, rgb = self.points(conf_percentile, source, max_points=max_points)
        export.write_ply(os.path.join(tmp, "points.ply"), xyz, rgb)
        export.write_glb(os.path.join(tmp, "scene.glb"), xyz, rgb, self.extrinsic, self.intrinsic,
                         p["images"].shape[-2:])
        self._colmap(os.path.join(tmp, "sparse", "0"), conf_percentile, source, 100_000, 0, *cams)
        export.write_original_images(os.path.join(tmp, "images"), self.frames, p["images"])
        export.write_json(os.path.join(tmp, "transforms.json"),
                          export.transforms_json(self.names, [f.orig_hw for f in self.frames],
                                                 self.intrinsic_original, self.extrinsic,
                                                 _coeffs(self.refine_report, self.names)))
        depths = (self.view_depth(i) for i in range(len(self.frames)))
        scales = export.write_depth_pngs(os.path.join(tmp, "depth"), depths, self.names)
        export.write_json(os.path.join(tmp, "cameras.json"), self._cameras_json(scales))
        if self.scene is not None:
            self.scene.save(os.path.join(tmp, "scene.npz"))
        if self.refine_report is not None:
            export.write_json(os.path.join(tmp, "bundle_adjustment.json"), self.refine_report.to_json())
        if self.alignment is not None:
            export.write_json(os.path.join(tmp, "pose_alignment.json"), self.alignment.to_json())
        if self.cameras_before_ba is not None:  # the viewer's predicted / refined toggle
            ext, K = self.cameras_before_ba
            np.savez(os.path.join(tmp, "cameras_before_ba.npz"), extrinsic=ext, intrinsic=K)
        return {"points": len(xyz), "views": len(self.frames), "out_dir": os.path.abspath(out_dir)}

    def _write_predictions(self, folder, out_dir):
        """predictions/ of an on-disk reconstruction: its files linked (or copied) unless they are
        already there, arrays changed since (known intrinsics, BA, `in_frame`, `at_original_size`:
        in predictions/.derived/, or in memory) written anew."""
        import shutil

        os.makedirs(folder, exist_ok=True)
        own = os.path.abspath(out_dir) == os.path.dirname(self.folder)
        for k, v in self.predictions.items():
            dst = os.path.join(folder, k + ".npy")
            if store.is_lazy(v) and not (own and v.path == os.path.join(self.folder, k + ".npy")):
                try:
                    os.link(v.path, dst)
                except OSError:
                    shutil.copyfile(v.path, dst)
            elif not store.is_lazy(v) and k in NPZ_KEYS:
                np.save(dst, np.asarray(v))
        self._write_frames(folder)

    def _adopt_derived(self):
        """After a save into its own folder: the arrays read from predictions/.derived/ are now in
        predictions/ (linked there), so read them there and drop .derived/."""
        import shutil

        derived = blocks.derived_dir(self)
        for k, v in self.predictions.items():
            if store.is_lazy(v) and os.path.dirname(v.path) == derived:
                self.predictions[k] = store.DiskArray(os.path.join(self.folder, k + ".npy"))
        shutil.rmtree(derived, ignore_errors=True)

    def _write_frames(self, folder):
        write_frames(folder, self.frames)
        if self.model_input is not None:  # the model's own frames beside the original-size ones
            frames, hw = self.model_input
            path = os.path.join(folder, "frames.json")
            with open(path) as f:
                d = json.load(f)
            d.update(model_frames=[dataclasses.asdict(f) for f in frames], model_size_hw=list(hw))
            export.write_json(path, d)

    def _cameras_json(self, depth_scales) -> dict:
        c2w = np.linalg.inv(np.concatenate([self.extrinsic, np.tile([[[0, 0, 0, 1]]], (len(self.frames), 1, 1))], 1))
        frames, hw = self.model_input or (self.frames, self.predictions["images"].shape[-2:])
        K_orig = self.intrinsic_original
        views = []
        for i, f in enumerate(self.frames):
            views.append(dict(name=f.name, source=f.source, original_size_hw=list(f.orig_hw),
                              model_size_hw=list(hw), depth_size_hw=list(self.predictions["images"].shape[-2:]),
                              intrinsic=K_orig[i].tolist(),
                              intrinsic_model=intrinsics_to_model(K_orig[i], frames[i]).tolist(),
                              cam_from_world=self.extrinsic[i].tolist(), world_from_cam=c2w[i].tolist(),
                              depth_png_scale=depth_scales[i]))
        world = ("world = first camera's frame, scene scale normalised (not metric)" if self.alignment is None else
                 f"world = the frame and units of the given poses ({self.alignment.source})")
        size = ("depth maps at the model's input size" if self.model_input is None else
                "depth maps at the original image size (top-left h×w of each)")
        return {"convention": "OpenCV camera axes; cam_from_world maps world points to camera coordinates; "
                              f"{world}; {size}; depth = png value × depth_png_scale", "views": views}


def _model_input(folder: str):
    """(model frames, model size) from frames.json where `at_original_size` wrote them, else None."""
    with open(os.path.join(folder, "frames.json")) as f:
        d = json.load(f)
    if "model_frames" not in d:
        return None
    return [Frame(**{k: tuple(v) if isinstance(v, list) else v for k, v in m.items()}) for m in d["model_frames"]], \
        tuple(d["model_size_hw"])


def _fitted(report, names, camera_model: str) -> dict | None:
    """{view index: COLMAP parameters} that bundle adjustment fitted in `camera_model` (its report's
    `cameras`: name -> {"model", "params"}, original pixels), distortion included."""
    cams = getattr(report, "cameras", None) or {}
    out = {i: list(cams[n]["params"]) for i, n in enumerate(names)
           if isinstance(cams.get(n), dict) and cams[n].get("model") == camera_model}
    return out or None


def _coeffs(report, names) -> dict | None:
    """{view index: nerfstudio distortion coefficients} of the cameras bundle adjustment fitted."""
    cams = getattr(report, "cameras", None) or {}
    return {i: export.distortion_coeffs(cams[n].get("model"), cams[n].get("params", ())) for i, n in enumerate(names)
            if isinstance(cams.get(n), dict)} or None


def check_finite(preds: dict):
    """Refuse predictions with NaN/Inf (a damaged checkpoint or input) before anything is written."""
    bad = {k: int(np.size(v) - np.isfinite(v).sum()) for k, v in preds.items()
           if np.issubdtype(np.asarray(v).dtype, np.floating) and not np.isfinite(v).all()}
    if bad:
        raise ValueError("the model's predictions are not finite (" + ", ".join(f"{k}: {n} NaN/Inf values"
                         for k, n in bad.items()) + "); the checkpoint or the input is broken, nothing was written")


def _runs(idx, most: int = store.ROWS_PER_READ) -> list[tuple[int, int]]:
    """Sorted view indices as [a, e) blocks of consecutive views, at most `most` long."""
    out = []
    for i in idx:
        if out and out[-1][1] == i and i - out[-1][0] < most:
            out[-1] = (out[-1][0], i + 1)
        else:
            out.append((i, i + 1))
    return out


def _percentile(conf, q: float) -> float:
    """The q-th percentile of all views' confidences: exact in memory or up to PERCENTILE_VALUES values,
    else over evenly spaced views that hold about that many."""
    if not store.is_lazy(conf) or conf.size <= PERCENTILE_VALUES:
        return float(np.percentile(np.asarray(conf), q))
    per_view = conf.size // len(conf)
    picks = np.linspace(0, len(conf) - 1, max(PERCENTILE_VALUES // per_view, 1)).round().astype(int)
    return float(np.percentile(np.stack([conf[int(i)] for i in np.unique(picks)]), q))
