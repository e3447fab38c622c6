"""Training batches from scenes in the vggt3 scene format: co-visible collections and jitter
(read ahead by the grain input pipeline, `pipeline.py`).

Every batch is a pure function of (seed, step), so a resumed run sees exactly the batches an
uninterrupted run would have seen. Co-visibility between views (the share of view i's valid pixels
whose depth, warped into view j, agrees with j's depth within 5 %) is computed once per scene and
cached next to it (`covis.npy`). Scenes without depth (cameras only, or cameras + masks) train the
camera loss alone: their depth is zero (so no depth or point term sees them) and their co-visibility
comes from the cameras (`camera_covisibility`).

A scene that would train nothing is refused when the batches are made, before any step is compiled
(`check_scene`): an image with non-finite pixels, or depth maps none of which holds enough valid
depth for the losses to count it (all NaN, all 0) — unless asked to train such scenes on their cameras
alone (`camera_only`), as scenes without depth maps are.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from vggt3_jax.data.images import InputError
from vggt3_jax.data.scenes import SceneData, SceneIndex, open_scene
from vggt3_jax.eval.protocols import unproject
from vggt3_jax.io.atomic import atomic_file
from vggt3_jax.io.npy import load_npy
from vggt3_jax.train.augment import check_shape_args, crop_box, crop_resize, sample_shape
from vggt3_jax.train.losses import MIN_ANCHOR_PIXELS


def covisibility(scene: SceneData, stride: int = 2, tol: float = 0.05) -> np.ndarray:
    """[S, S]: share of view i's depth that view j sees at the same depth (cameras alone without depth)."""
    if scene.depth is None:
        return camera_covisibility(scene)
    s = len(scene.names)
    d = scene.depth[:, ::stride, ::stride]
    K = scene.K.copy()
    K[:, :2] /= stride
    pts = unproject(d, K, scene.extrinsic)
    out = np.eye(s)
    for i in range(s):
        m = d[i] > 0
        p = pts[i][m]
        for j in range(s):
            if i == j or not len(p):
                continue
            cam = p @ scene.extrinsic[j, :, :3].T + scene.extrinsic[j, :, 3]
            z = cam[:, 2]
            uv = cam[:, :2] / np.maximum(z[:, None], 1e-9) * K[j, [0, 1], [0, 1]] + K[j, :2, 2]
            u, v = np.round(uv).astype(int).T
            ok = (z > 0) & (u >= 0) & (v >= 0) & (u < d.shape[2]) & (v < d.shape[1])
            dj = np.zeros_like(z)
            dj[ok] = d[j][v[ok], u[ok]]
            out[i, j] = np.mean(ok & (dj > 0) & (np.abs(dj - z) < tol * z))
    return out


def camera_covisibility(scene: SceneData, grid: int = 16) -> np.ndarray:
    """[S, S] from the cameras alone: the share of view i's (masked) pixels, placed at the scene's
    typical depth along their rays, that land inside view j in front of it, times the cosine between
    the two viewing directions (0 past 90°: a surface is seldom seen from both sides). The typical depth is the
    distance from the cameras' centres to the point nearest all their optical axes (where the cameras
    look), or the median distance between centres when the axes are near parallel."""
    s, (h, w) = len(scene.names), scene.images.shape[1:3]
    R, t = scene.extrinsic[:, :, :3], scene.extrinsic[:, :, 3]
    centres, axes = -np.einsum("sji,sj->si", R, t), R[:, 2]  # world-frame centres and viewing directions
    depth = _typical_depth(centres, axes)
    v, u = np.meshgrid((np.arange(grid) + 0.5) * h / grid, (np.arange(grid) + 0.5) * w / grid, indexing="ij")
    out = np.eye(s)
    for i in range(s):
        keep = np.ones(u.shape, bool) if scene.masks is None else scene.masks[i][v.astype(int), u.astype(int)]
        rays = np.linalg.inv(scene.K[i]) @ np.stack([u[keep], v[keep], np.ones(keep.sum())])
        pts = (R[i].T @ (rays / np.linalg.norm(rays, axis=0) * depth[i] - t[i][:, None])).T
        for j in range(s):
            if i != j and len(pts):
                cam = pts @ R[j].T + t[j]
                uv = cam[:, :2] / np.maximum(cam[:, 2:], 1e-9) * scene.K[j, [0, 1], [0, 1]] + scene.K[j, :2, 2]
                inside = np.mean((cam[:, 2] > 0) & (uv >= 0).all(1) & (uv[:, 0] < w) & (uv[:, 1] < h))
                out[i, j] = inside * max(float(axes[i] @ axes[j]), 0.0)
    return out


def _typical_depth(centres: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Per camera, the depth along its axis of the least-squares point nearest all optical axes (for a
    camera that point is behind, and for parallel axes: the median distance between centres, or 1)."""
    proj = np.eye(3) - axes[:, :, None] * axes[:, None, :]  # onto each axis's normal plane
    A, b = proj.sum(0), np.einsum("sij,sj->i", proj, centres)
    spread = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    fallback = float(np.median(spread[spread > 0])) if (spread > 0).any() else 1.0
    if len(centres) > 1 and np.linalg.cond(A) < 1e6:
        d = np.einsum("si,si->s", np.linalg.solve(A, b) - centres, axes)
        return np.where(d > 1e-6 * max(fallback, 1e-12), d, fallback)  # cameras facing away: the fallback
    return np.full(len(centres), fallback)


def load_covis(folder: str, scene, depth: bool = True) -> np.ndarray:
    """The scene's cached covis.npy, else computed (reading every view once: a SceneIndex is loaded),
    from its cameras alone unless `depth`."""
    path = os.path.join(folder, "covis.npy")
    if os.path.isfile(path):
        c = load_npy(path)
        if c.shape == (len(scene.names),) * 2:
            return c
    if isinstance(scene, SceneData):
        c = covisibility(scene if depth else dataclasses.replace(scene, depth=None))
    else:
        c = covisibility(scene.load(depth))
    with atomic_file(path, "wb") as f:
        np.save(f, c)
    return c


def check_scene(folder: str, scene: SceneIndex, camera_only: bool = False) -> bool:
    """Whether the scene trains its depth (False: the camera loss alone), or InputError naming it when
    it would teach nothing: an image with non-finite pixels, or depth maps none of which has more than
    MIN_ANCHOR_PIXELS valid (finite, > 0) pixels — refused unless `camera_only`. Its cameras were checked
    when it was opened. Reads the images' headers (float images whole) and the depth maps one at a
    time up to the first sound one, so a sound scene costs one depth file."""
    for i in scene.float_images():
        scene.view(i, depth=False)  # names the file if it holds NaN or inf
    if not scene.has_depth:
        return False
    if scene.first_with_depth(MIN_ANCHOR_PIXELS) is not None:
        return True
    if camera_only:
        return False
    raise InputError(f"{folder}: none of its {len(scene)} depth maps has more than {MIN_ANCHOR_PIXELS} valid "
                     "pixels (finite, > 0), so every loss would be 0 and training would learn nothing from it; "
                     "fix its depth maps, leave the scene out, or train it on its cameras alone "
                     "(train.py --camera-only)")


def check_scenes(folders: list[str], camera_only: bool = False) -> list[bool]:
    """`check_scene` of every folder: per scene, whether it trains its depth."""
    return [check_scene(f, open_scene(f), camera_only) for f in folders]


def pick_views(covis: np.ndarray, n: int, rng, threshold: float = 0.3) -> list[int]:
    """Greedy co-visible collection: a random anchor, then random views seen (> threshold) by one picked."""
    s = len(covis)
    picked = [int(rng.integers(s))]
    while len(picked) < min(n, s):
        cand = [j for j in range(s) if j not in picked and max(covis[i, j] for i in picked) > threshold]
        if not cand:
            cand = [j for j in range(s) if j not in picked]
        picked.append(int(rng.choice(cand)))
    return picked


def color_jitter(img: np.ndarray, rng, strength: float = 0.1) -> np.ndarray:
    gain = 1 + rng.uniform(-strength, strength, 3)
    mean = img.mean()
    contrast = 1 + rng.uniform(-strength, strength)
    return np.clip(((img - mean) * contrast + mean) * gain, 0, 1)  # clipped last: images stay in [0, 1]


class Batches:
    """batch(step) -> {"images" [b,s,3,h,w], "depth", "valid", "intrinsic", "extrinsic", "view_mask"}.

    views: views per collection, or the least of them when `max_views` is set (then drawn per step).
    images_per_step: the adaptive batch (the official recipe's ~48 images per device): b = images // s.
    long_side: resize to this long side with a per-step aspect ratio from `aspect_range` (w/h) and a
    random crop per view; None keeps the scenes' own size (they must then share it).
    multiples: (b, s) are rounded down to multiples of these, the mesh's (data, views) sizes.
    camera_only: scenes whose depth maps hold no valid depth train the camera loss alone (else they are
    refused: `check_scene`); depth: per scene whether it trains its depth, when `check_scenes` ran already.
    """

    def __init__(self, folders: list[str], views: int, batch: int = 1, seed: int = 0, jitter: float = 0.1, *,
                 max_views: int | None = None, images_per_step: int | None = None, long_side: int | None = None,
                 aspect_range: tuple[float, float] = (0.5, 2.0), patch: int = 14, multiples: tuple[int, int] = (1, 1),
                 camera_only: bool = False, depth: list[bool] | None = None):
        if not folders:
            raise ValueError("no training scenes")
        if views < 1 or (max_views is not None and max_views < views):
            raise ValueError(f"views: need 1 <= views <= max_views, got {views}, {max_views}")
        self.scenes = [open_scene(f) for f in folders]  # views are read when a batch draws them
        self.depth = list(depth) if depth is not None else [check_scene(f, sc, camera_only)
                                                              for f, sc in zip(folders, self.scenes)]
        self.covis = [load_covis(f, s, d) for f, s, d in zip(folders, self.scenes, self.depth)]
        self.camera_only = [f for f, d in zip(folders, self.depth) if not d]  # the camera loss alone
        self.views, self.batch, self.seed, self.jitter = views, batch, seed, jitter
        self.max_views, self.images_per_step, self.long_side = max_views, images_per_step, long_side
        self.aspect_range, self.patch, self.multiples = tuple(aspect_range), patch, tuple(multiples)
        if long_side is None and len({tuple(sc.hw) for sc in self.scenes}) > 1:
            raise ValueError("the scenes differ in image size: set long_side to resize them to one")
        if long_side is not None:
            check_shape_args(long_side, self.aspect_range, patch)

    @property
    def nominal_images(self) -> int:
        """Images per step the learning rate is scaled for."""
        return self.images_per_step or self.batch * (self.max_views or self.views)

    def plan(self, rng) -> tuple[int, int, tuple[int, int] | None]:
        """(b, s, (h, w) or None) of one step."""
        mb, ms = self.multiples
        s = self.views if self.max_views is None else int(rng.integers(self.views, self.max_views + 1))
        s = max(ms, s // ms * ms)
        b = self.batch if self.images_per_step is None else max(1, self.images_per_step // s)
        b = max(mb, b // mb * mb)
        hw = None if self.long_side is None else sample_shape(rng, self.long_side, self.aspect_range, self.patch)
        return b, s, hw

    def __call__(self, step: int) -> dict:
        return self.block(step)

    def block(self, step: int, rows: slice = slice(None), cols: slice = slice(None)) -> dict:
        """The collections `rows` × views `cols` of step's batch, reading only those views' files.

        Every collection draws from its own (seed, step, c) stream and every view from (seed, step, c, v),
        so a block is exactly that slice of the whole batch: a process builds only its devices' share.
        """
        b, s, hw = self.plan(np.random.default_rng([self.seed, step]))
        items = [self._collection(step, c, s, hw, cols) for c in range(b)[rows]]
        return {k: np.stack([it[k] for it in items]) for k in items[0]}

    def _collection(self, step: int, c: int, s: int, hw, cols: slice) -> dict:
        rng = np.random.default_rng([self.seed, step, c])
        k = int(rng.integers(len(self.scenes)))
        sc = self.scenes[k]
        idx = pick_views(self.covis[k], s, rng)
        mask = np.zeros(s, np.float32)
        mask[: len(idx)] = 1
        idx = idx + [idx[0]] * (s - len(idx))  # pad short scenes (masked)
        picked = list(range(s))[cols]
        views = [self._view(sc, idx[v], np.random.default_rng([self.seed, step, c, v]), hw, self.depth[k])
                 for v in picked]
        out = {key: np.stack([v[j] for v in views]) for j, key in enumerate(("images", "depth", "valid", "intrinsic"))}
        out["images"] = np.moveaxis(out["images"], -1, 1)
        ext = sc.extrinsic[[idx[v] for v in picked]].astype(np.float32)
        return dict(out, extrinsic=ext, view_mask=mask[cols])

    def _view(self, sc, i: int, rng, hw, with_depth: bool):
        img, depth, valid = sc.view(i, with_depth)
        valid = (np.ones(img.shape[:2], bool) if depth is None else depth > 0) & (True if valid is None else valid)
        depth = np.zeros(img.shape[:2], np.float32) if depth is None else depth  # camera loss only
        K = sc.K[i]
        if hw is not None:
            img, depth, valid, K = crop_resize(img, depth, valid, K, hw, crop_box(img.shape[:2], hw, rng))
        img = color_jitter(img, rng, self.jitter).astype(np.float32)
        return img, depth.astype(np.float32), valid, np.asarray(K, np.float32)
