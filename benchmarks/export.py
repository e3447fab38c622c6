"""Exported programs of VGG-T³-1B (bfloat16) for accelerators, built on this machine.

    python benchmarks/export.py                           # 1,000 views of 294×518 for cuda and tpu
    python benchmarks/export.py --views 100 --compile-views 2 --size 294 518

Exporting LOWERS only: the model is built abstractly (shapes, no weights: `runtime.export.abstract_model`),
`jax.export` traces it for the named platforms and serializes StableHLO; nothing is compiled for or run
on an accelerator here. Printed: the export time and the serialized program's size for each platform set
(the weights are the program's arguments, so the size does not grow with them). XLA's FLOPs and argument
bytes need a compile: at 1,000 views that is out of reach of a CPU here, so the same program (accelerator
lowerings: it is exported for cpu as well as the accelerators) is compiled for XLA:CPU at --compile-views
views and its `cost_analysis()` / `memory_analysis()` are printed.
"""

from __future__ import annotations

import argparse
import math
import time

import jax

from vggt3_jax.runtime.export import abstract_model, export_program


def _export(graphdef, state, cfg, shape, platforms):
    t = time.perf_counter()
    exported = export_program(graphdef, state, cfg, shape, platforms=platforms)
    return exported, time.perf_counter() - t


def _compiled_figures(exported) -> tuple[float, int, float]:
    """(FLOPs, argument bytes, compile seconds) of `exported` compiled for XLA:CPU (no weights needed)."""
    args = jax.tree.unflatten(exported.in_tree, exported.in_avals)[0]
    t = time.perf_counter()
    compiled = jax.jit(exported.call).lower(*args).compile()
    seconds = time.perf_counter() - t
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan"))), int(compiled.memory_analysis().argument_size_in_bytes), seconds


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="vggt3_1b")
    p.add_argument("--views", type=int, default=1000)
    p.add_argument("--size", type=int, nargs=2, default=(294, 518), metavar=("H", "W"))
    p.add_argument("--platforms", nargs="+", default=["cuda", "tpu", "cuda,tpu"], help="platform sets to export")
    p.add_argument("--compile-views", type=int, default=2, help="views of the XLA:CPU compile (0: none)")
    args = p.parse_args(argv)
    graphdef, state, cfg = abstract_model(args.config, "bfloat16")
    weight_bytes = sum(math.prod(a.shape) * a.dtype.itemsize for a in jax.tree.leaves(state))
    h, w = args.size
    print(f"{cfg.name}, bfloat16 compute, {weight_bytes / 2**30:.2f} GiB of weights (arguments, not in the "
          f"program); {args.views} views of {h}×{w}; exporting lowers only, nothing runs on an accelerator")
    for names in args.platforms:
        platforms = tuple(names.split(","))
        exported, seconds = _export(graphdef, state, cfg, (args.views, h, w), platforms)
        print(f"  {'+'.join(platforms):9s} export {seconds:6.1f} s, serialized program "
              f"{len(exported.serialize()) / 2**20:6.2f} MiB, {len(exported.in_avals)} arguments")
    if args.compile_views:
        platforms = ("cpu", "cuda", "tpu")  # the accelerator lowerings, compilable here
        exported, seconds = _export(graphdef, state, cfg, (args.compile_views, h, w), platforms)
        flops, arg_bytes, compile_s = _compiled_figures(exported)
        print(f"  XLA:CPU compile of the {'+'.join(platforms)} program at {args.compile_views} views (not "
              f"{args.views}: too large to compile here): {flops / 1e12:.2f} TFLOP, arguments "
              f"{arg_bytes / 2**30:.2f} GiB, export {seconds:.1f} s + compile {compile_s:.1f} s")


if __name__ == "__main__":
    main()
