"""Training batches from scenes in the vggt3 scene format: co-visible collections, jitter, prefetch.

Every batch is a pure function of (seed, step), so a resumed run sees exactly the batches an
uninterrupted run would have seen. Co-visibility between views (the share of view i's valid pixels
whose depth, warped into view j, agrees with j's depth within 5 %) is computed once per scene and
cached next to it (`covis.npy`).
"""

from __future__ import annotations

import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..atomic import atomic_file
from ..data.scenes import SceneData, load_scene
from ..eval.protocols import unproject
from .augment import check_shape_args, crop_box, crop_resize, sample_shape


def covisibility(scene: SceneData, stride: int = 2, tol: float = 0.05) -> np.ndarray:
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


def load_covis(folder: str, scene: SceneData) -> np.ndarray:
    path = os.path.join(folder, "covis.npy")
    if os.path.isfile(path):
        c = np.load(path)
        if c.shape == (len(scene.names),) * 2:
            return c
    c = covisibility(scene)
    with atomic_file(path, "wb") as f:
        np.save(f, c)
    return c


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
    return np.clip((img - mean) * contrast + mean, 0, 1) * gain.clip(0, None)


class Batches:
    """batch(step) -> {"images" [b,s,3,h,w], "depth", "valid", "intrinsic", "extrinsic", "view_mask"}.

    views: views per collection, or the least of them when `max_views` is set (then drawn per step).
    images_per_step: the adaptive batch (the official recipe's ~48 images per device): b = images // s.
    long_side: resize to this long side with a per-step aspect ratio from `aspect_range` (w/h) and a
    random crop per view; None keeps the scenes' own size (they must then share it).
    multiples: (b, s) are rounded down to multiples of these, the mesh's (data, views) sizes.
    """

    def __init__(self, folders: list[str], views: int, batch: int = 1, seed: int = 0, jitter: float = 0.1, *,
                 max_views: int | None = None, images_per_step: int | None = None, long_side: int | None = None,
                 aspect_range: tuple[float, float] = (0.5, 2.0), patch: int = 14, multiples: tuple[int, int] = (1, 1)):
        if not folders:
            raise ValueError("no training scenes")
        if views < 1 or (max_views is not None and max_views < views):
            raise ValueError(f"views: need 1 <= views <= max_views, got {views}, {max_views}")
        self.scenes = [load_scene(f) for f in folders]
        self.covis = [load_covis(f, s) for f, s in zip(folders, self.scenes)]
        self.views, self.batch, self.seed, self.jitter = views, batch, seed, jitter
        self.max_views, self.images_per_step, self.long_side = max_views, images_per_step, long_side
        self.aspect_range, self.patch, self.multiples = tuple(aspect_range), patch, tuple(multiples)
        if long_side is None and len({sc.images.shape[1:3] for sc in self.scenes}) > 1:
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
        rng = np.random.default_rng([self.seed, step])
        b, s, hw = self.plan(rng)
        items = [self._collection(rng, s, hw) for _ in range(b)]
        return {k: np.stack([it[k] for it in items]) for k in items[0]}

    def _collection(self, rng, s: int, hw) -> dict:
        k = int(rng.integers(len(self.scenes)))
        sc = self.scenes[k]
        idx = pick_views(self.covis[k], s, rng)
        mask = np.zeros(s, np.float32)
        mask[: len(idx)] = 1
        idx = idx + [idx[0]] * (s - len(idx))  # pad short scenes (masked)
        views = [self._view(sc, i, rng, hw) for i in idx]
        out = {key: np.stack([v[j] for v in views]) for j, key in enumerate(("images", "depth", "valid", "intrinsic"))}
        out["images"] = np.moveaxis(out["images"], -1, 1)
        return dict(out, extrinsic=sc.extrinsic[idx].astype(np.float32), view_mask=mask)

    def _view(self, sc, i: int, rng, hw):
        img, depth, valid, K = sc.images[i], sc.depth[i], sc.valid[i], sc.K[i]
        if hw is not None:
            img, depth, valid, K = crop_resize(img, depth, valid, K, hw, crop_box(img.shape[:2], hw, rng))
        img = color_jitter(img, rng, self.jitter).astype(np.float32)
        return img, depth.astype(np.float32), valid, np.asarray(K, np.float32)


def prefetch(make, start: int, stop: int, depth: int = 2):
    """Yield (step, make(step)) for steps start..stop−1, produced `depth` ahead on a background thread.

    Futures carry a producer's exception to the consumer, which raises it (a producer dying silently
    once left the training loop waiting forever); a consumer that stops early cancels what is queued.
    """
    with ThreadPoolExecutor(1, thread_name_prefix="prefetch") as pool:
        pending = deque(pool.submit(make, s) for s in range(start, min(start + depth, stop)))
        try:
            for step in range(start, stop):
                item = pending.popleft().result()
                if step + depth < stop:
                    pending.append(pool.submit(make, step + depth))
                yield step, item
        finally:
            for f in pending:
                f.cancel()
