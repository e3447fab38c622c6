"""The DPT heads' 0.1·uv-sincos positional embedding (its factors precomputed per shape in numpy)."""

from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=64)
def uv_sincos_factors(h: int, w: int, c: int, aspect: float, omega_0: float = 100.0):
    """The embedding's two factors, float64: [sin u, cos u] per column [w, c/2] and [sin v, cos v] per row
    [h, c/2]; `uv_sincos_embed` broadcasts them over the grid (the DPT heads do so in the graph, so an
    exported program holds [w + h, c/2] numbers instead of [h, w, c]: 74 MiB at 294×518 for VGGT-1B)."""
    diag = (1 + aspect**2) ** 0.5
    sx, sy = aspect / diag, 1 / diag
    u = np.linspace(-sx * (w - 1) / w, sx * (w - 1) / w, w)
    v = np.linspace(-sy * (h - 1) / h, sy * (h - 1) / h, h)
    q = c // 4
    omega = 1.0 / omega_0 ** (np.arange(q, dtype=np.float64) / q)

    def sincos(t):
        a = t[:, None] * omega
        return np.concatenate([np.sin(a), np.cos(a)], axis=-1)

    return sincos(u), sincos(v)


@functools.lru_cache(maxsize=64)
def uv_sincos_embed(h: int, w: int, c: int, aspect: float, omega_0: float = 100.0) -> np.ndarray:
    """[h, w, c] float64 embedding of a normalised view-plane uv grid: [sin u, cos u, sin v, cos v].

    u spans ±(r/√(r²+1))·(w−1)/w and v spans ±(1/√(r²+1))·(h−1)/h with r = image W/H. Official VGGT
    rounds it to float32 before adding it; VGG-T³ keeps the token dtype (the caller decides).
    """
    eu, ev = uv_sincos_factors(h, w, c, aspect, omega_0)
    emb = np.concatenate([np.broadcast_to(eu[None], (h, w, c // 2)), np.broadcast_to(ev[:, None], (h, w, c // 2))],
                         axis=-1)
    return emb
