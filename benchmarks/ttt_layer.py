"""The TTT layer's core against its closed-form reference, and the token layout it runs in.

    python benchmarks/ttt_layer.py                          # small preset's layer at N = 128 views
    python benchmarks/ttt_layer.py --views 8 --heads 16 --head-dim 64 --tokens 1374   # VGG-T³-1B, 518 px

Rows, each a compiled program timed on the same arrays (median of --repeat interleaved runs after a
warm-up, fp32, seconds per call):
- `grad jax.grad`: the model's inner gradient (`ops.ttt.inner_grad`, head-major [b, h, n, d] tokens);
- `grad closed form`: the official manual gradients (`ops.ttt.closed_form_grad`), same layout;
- `grad closed form, token-major`: the same equations on [b, n, h, d] tokens, the layout the port used
  before (XLA:CPU copies every [h, f, n] hidden tensor to a transposed layout for the weight gradients);
- `fit+apply`: the whole layer core, `--steps` inner steps (gradient, Newton–Schulz, renormalisation)
  and the fitted weights applied to the queries.
The max relative difference of each gradient to the jax.grad one is printed beside it.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from vggt3_jax.ops import ttt


def token_major_closed_form(w: ttt.FastWeights, k_bnhd, v_bnhd, rates_bnh) -> ttt.FastWeights:
    """closed_form_grad's equations with tokens [b, n, h, d] and rates [b, n, h]: the layout baseline."""
    g = jnp.einsum("bnhd,bhdf->bnhf", k_bnhd, w.w0)
    u = jnp.einsum("bnhd,bhdf->bnhf", k_bnhd, w.w2)
    sg = jax.nn.sigmoid(g)
    s = g * sg
    delta = jnp.einsum("bnhd,bhfd->bnhf", v_bnhd, w.w1)
    dgate = delta * u * sg * (1 + g * (1 - sg))
    lr0, lr1, lr2 = (r[..., None] for r in rates_bnh)
    return ttt.FastWeights(jnp.einsum("bnhd,bnhf->bhdf", lr0 * k_bnhd, dgate),
                           jnp.einsum("bnhf,bnhd->bhfd", lr1 * s * u, v_bnhd),
                           jnp.einsum("bnhd,bnhf->bhdf", lr2 * k_bnhd, delta * s))


def _problem(n: int, h: int, d: int, f: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)  # noqa: E731  q, k are L2-normalised
    k, q = (jnp.asarray(unit(rng.standard_normal((1, h, n, d))), jnp.float32) for _ in range(2))
    v = jnp.asarray(rng.standard_normal((1, h, n, d)), jnp.float32)
    rates = ttt.Rates(*(jnp.asarray(rng.uniform(1e-3, 0.2, (1, h, n)), jnp.float32) for _ in range(3)))
    w = ttt.FastWeights(*(jnp.asarray(rng.standard_normal(s) * np.sqrt(2 / s[-2]), jnp.float32)
                          for s in ((1, h, d, f), (1, h, f, d), (1, h, d, f))))
    return w, q, k, v, rates


def _programs(w, q, k, v, rates, steps: int):
    tm = lambda t: jnp.swapaxes(t, 1, 2)  # noqa: E731
    core = lambda w, q, k, v, r: ttt.fast_apply(ttt.fit(w, lambda w: ttt.inner_grad(w, k, v, r), steps), q)  # noqa: E731
    rows = {"grad jax.grad": (ttt.inner_grad, (w, k, v, rates)),
            "grad closed form": (ttt.closed_form_grad, (w, k, v, rates)),
            "grad closed form, token-major": (token_major_closed_form, (w, tm(k), tm(v), ttt.Rates(*map(tm, rates)))),
            f"fit+apply, {steps} steps": (core, (w, q, k, v, rates))}
    return {name: (jax.jit(fn).lower(*args).compile(), args) for name, (fn, args) in rows.items()}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, default=128)
    p.add_argument("--tokens", type=int, default=261, help="tokens per view (small preset: 16×16 + 5)")
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--head-dim", type=int, default=32)
    p.add_argument("--mlp-ratio", type=int, default=4)
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--repeat", type=int, default=5)
    a = p.parse_args(argv)
    n, f = a.views * a.tokens, a.head_dim * a.mlp_ratio
    print(f"n = {n:,} tokens ({a.views} views × {a.tokens}), {a.heads} heads, {a.head_dim}→{f}→{a.head_dim}, "
          f"{jax.devices()[0].device_kind}")
    progs = _programs(*_problem(n, a.heads, a.head_dim, f), a.steps)
    ref = progs["grad jax.grad"][0](*progs["grad jax.grad"][1])
    times = {name: [] for name in progs}
    for name, (c, args) in progs.items():
        jax.block_until_ready(c(*args))  # warm-up
    for _ in range(a.repeat):
        for name, (c, args) in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(c(*args))
            times[name].append(time.perf_counter() - t)
    med = {name: float(np.median(t)) for name, t in times.items()}
    for name, (c, args) in progs.items():
        err = ""
        if name.startswith("grad"):
            got = c(*args)
            err = max(float(jnp.max(jnp.abs(x - y)) / jnp.max(jnp.abs(y))) for x, y in zip(got, ref))
            err = f"  max rel. diff {err:.1e}"
        print(f"{name:32s} {med[name]:8.4f} s  {med[name] / med['grad jax.grad']:5.2f}×{err}")
    return med


if __name__ == "__main__":
    main()
