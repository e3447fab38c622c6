"""Training batches from scenes in the vggt3 scene format: co-visible collections, jitter, prefetch.

Every batch is a pure function of (seed, step), so a resumed run sees exactly the batches an
uninterrupted run would have seen. Co-visibility between views (the share of view i's valid pixels
whose depth, warped into view j, agrees with j's depth within 5 %) is computed once per scene and
cached next to it (`covis.npy`).
"""

from __future__ import annotations

import os
import queue
import threading

import numpy as np

from ..data.scenes import SceneData, load_scene
from ..eval.protocols import unproject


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
    tmp = path + ".tmp.npy"
    np.save(tmp, c)
    os.replace(tmp, path)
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
    """batch(step) -> {"images" [b,s,3,h,w], "depth", "valid", "intrinsic", "extrinsic", "view_mask"}."""

    def __init__(self, folders: list[str], views: int, batch: int, seed: int = 0, jitter: float = 0.1):
        if not folders:
            raise ValueError("no training scenes")
        self.scenes = [load_scene(f) for f in folders]
        self.covis = [load_covis(f, s) for f, s in zip(folders, self.scenes)]
        self.views, self.batch, self.seed, self.jitter = views, batch, seed, jitter

    def __call__(self, step: int) -> dict:
        rng = np.random.default_rng([self.seed, step])
        items = []
        for _ in range(self.batch):
            k = int(rng.integers(len(self.scenes)))
            sc = self.scenes[k]
            idx = pick_views(self.covis[k], self.views, rng)
            mask = np.zeros(self.views, np.float32)
            mask[: len(idx)] = 1
            idx = idx + [idx[0]] * (self.views - len(idx))  # pad short scenes (masked)
            images = np.stack([color_jitter(sc.images[i], rng, self.jitter) for i in idx]).astype(np.float32)
            items.append(dict(images=np.moveaxis(images, -1, 1), depth=sc.depth[idx], valid=sc.valid[idx],
                              intrinsic=sc.K[idx].astype(np.float32), extrinsic=sc.extrinsic[idx].astype(np.float32),
                              view_mask=mask))
        return {k: np.stack([it[k] for it in items]) for k in items[0]}


def prefetch(make, start: int, stop: int, depth: int = 2):
    """Yield make(step) for steps start..stop−1, produced `depth` ahead in a background thread."""
    q: queue.Queue = queue.Queue(maxsize=depth)

    def work():
        for step in range(start, stop):
            q.put((step, make(step)))
        q.put(None)

    threading.Thread(target=work, daemon=True).start()
    while (item := q.get()) is not None:
        yield item
