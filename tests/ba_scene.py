"""A synthetic posed scene SIFT can match: `make_scene`'s geometry (room, spheres, boxes, a 216° ring of
cameras) with every surface point shaded by a non-repeating procedural texture of the WORLD point (a sum
of random 3-D sinusoids, 4-64 rad/m; gray, as SIFT sees it), so the views agree exactly."""

import dataclasses

import numpy as np

from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.reconstruction.ba.geometry import lift


def texture(p, seed: int = 0, waves: int = 32):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(waves, 3))
    k *= np.exp(rng.uniform(np.log(4), np.log(64), (waves, 1))) / np.linalg.norm(k, axis=-1, keepdims=True)
    v = np.sin(p.astype(np.float32) @ k.T.astype(np.float32) + rng.uniform(0, 2 * np.pi, waves).astype(np.float32))
    return 0.5 + 0.45 * np.tanh(1.5 * v.sum(-1) / np.sqrt(waves / 2))


def textured_scene(seed: int = 3, num_views: int = 24, hw=(256, 256)):
    sc = make_scene(seed, num_views, hw)
    h, w = hw
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    xy = np.stack([u.ravel(), v.ravel()], -1)
    gray = np.stack([texture(lift(d.astype(np.float64), k, e, xy)).reshape(h, w)
                     for d, k, e in zip(sc.depth, sc.K, sc.extrinsic)]).astype(np.float32)
    return dataclasses.replace(sc, images=np.repeat(gray[..., None], 3, -1))
