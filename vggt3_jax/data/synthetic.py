"""Procedural posed scenes with exact depth: a textured room with spheres and boxes, ray-cast in numpy.

`make_scene(seed)` returns a SceneData (images, z-depth, K, camera-from-world) in metres; cameras sit on
a jittered ring inside the room looking at its centre, so views overlap. Textures mix a per-surface
colour, a world-space checkerboard and smooth noise, so photometric matching has something to match.
A 24-view 70×70 scene takes well under a second.
"""

from __future__ import annotations

import numpy as np

from vggt3_jax.data.scenes import SceneData


def _ray_box(o, d, lo, hi, inside: bool):
    """Hit distance and normal of rays (o [n,3], d [n,3]) with an axis-aligned box (from inside or outside)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    near, far = tmin.max(-1), tmax.min(-1)
    t = far if inside else np.where((near <= far) & (near > 1e-6), near, np.inf)
    p = o + d * t[:, None]
    face = np.argmin(np.minimum(np.abs(p - lo), np.abs(p - hi)), axis=-1)
    normal = np.zeros_like(o)
    normal[np.arange(len(o)), face] = np.where(np.abs(p - lo)[np.arange(len(o)), face] <
                                               np.abs(p - hi)[np.arange(len(o)), face], -1.0, 1.0)
    return np.where(np.isfinite(t), t, np.inf), (-normal if inside else normal)


def _ray_sphere(o, d, c, r):
    oc = o - c
    b = np.sum(oc * d, -1)
    disc = b * b - (np.sum(oc * oc, -1) - r * r)
    t = -b - np.sqrt(np.maximum(disc, 0))
    t = np.where((disc > 0) & (t > 1e-6), t, np.inf)
    return t, (o + d * t[:, None] - c) / r


def _texture(p, normal, base, rng_phase):
    checker = (np.floor(p * 4).sum(-1) % 2)[:, None] * 0.25
    noise = 0.15 * np.sin(p @ rng_phase[:3] * 6 + rng_phase[3]) * np.cos(p @ rng_phase[4:7] * 9)
    shade = 0.55 + 0.45 * np.abs(normal @ np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5]))
    return np.clip((base[None] * (0.75 + checker) + noise[:, None]) * shade[:, None], 0, 1)


def look_at(position, target, up=(0.0, -1.0, 0.0)):
    """Camera-from-world [3, 4] of a camera at `position` looking at `target` (OpenCV axes, y down)."""
    z = np.asarray(target, float) - position
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    return np.concatenate([rot, -(rot @ position)[:, None]], axis=1)


def make_scene(seed: int = 0, num_views: int = 24, hw: tuple = (70, 70), fov_deg: float = 60.0) -> SceneData:
    rng = np.random.default_rng(seed)
    h, w = hw
    half = rng.uniform([2.0, 1.2, 2.0], [3.5, 2.0, 3.5])  # room half-extents (m)
    objects = []
    for _ in range(rng.integers(3, 6)):
        c = rng.uniform(-0.4, 0.4, 3) * half  # objects near the centre: cameras on the ring see past them
        if rng.random() < 0.5:
            objects.append(("sphere", c, rng.uniform(0.2, 0.5)))
        else:
            e = rng.uniform(0.15, 0.45, 3)
            objects.append(("box", c - e, c + e))
    colors = rng.uniform(0.15, 0.95, (len(objects) + 6, 3))  # 6 walls, then the objects
    phase = rng.normal(size=7)
    f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays_cam = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1).reshape(-1, 3)
    images, depths, exts = [], [], []
    radius = 0.75 * min(half[0], half[2])
    for i in range(num_views):
        ang = 2 * np.pi * 0.6 * i / max(num_views - 1, 1) + rng.normal(0, 0.05)  # a 216° arc
        pos = np.array([radius * np.sin(ang), rng.uniform(-0.3, 0.3) * half[1], -radius * np.cos(ang)])
        ext = look_at(pos, rng.normal(0, 0.15, 3))
        rot = ext[:, :3]
        d_world = rays_cam @ rot  # = (Rᵀ rays)ᵀ
        d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
        o = np.broadcast_to(pos, d_world.shape)
        t, n = _ray_box(o, d_world, -half, half, inside=True)
        ids = np.argmax(np.abs(n), -1) * 2 + (n.sum(-1) > 0)  # which wall
        for j, obj in enumerate(objects, start=6):
            tj, nj = _ray_sphere(o, d_world, obj[1], obj[2]) if obj[0] == "sphere" else \
                _ray_box(o, d_world, obj[1], obj[2], inside=False)
            closer = tj < t
            t, ids = np.where(closer, tj, t), np.where(closer, j, ids)
            n = np.where(closer[:, None], nj, n)
        p = o + d_world * t[:, None]
        rgb = _texture(p, n, colors[ids], phase)
        depth = (p - pos) @ rot[2]  # z in the camera frame
        images.append(rgb.reshape(h, w, 3).astype(np.float32))
        depths.append(depth.reshape(h, w).astype(np.float32))
        exts.append(ext)
    return SceneData([f"{i:03d}.png" for i in range(num_views)], np.stack(images), np.stack(depths),
                     np.tile(K, (num_views, 1, 1)), np.stack(exts), "m")
