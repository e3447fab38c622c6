"""stream_chunk="auto": the minibatch whose device footprint fits the memory the device has free.

Footprints are read from XLA (the compiled program's memory analysis, lowered from shapes alone, so any
N can be asked about), never computed from shapes. The whole in-memory forward on c views per device
bounds every streamed step on a minibatch of c (each step is a part of that forward on the same views)
except the camera head, which sees all N camera tokens — N × 2C floats, small beside the views' tokens.
Streaming then records the compiled memory of every step it really runs (`stats["peak_device_bytes"]`).
"""

import logging
import os

import jax
import numpy as np

from vggt3_jax.config.options import ExecOptions
from vggt3_jax.parallel import mesh_multiples
from vggt3_jax.runtime.core import compiled_bytes, lower

log = logging.getLogger("vggt3_jax")

FRACTION = 0.8  # of the free memory: headroom for the allocator and the host<->device copies


def host_available_bytes() -> int:
    """MemAvailable of /proc/meminfo (Linux), else the free physical pages."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def free_device_bytes(device=None) -> int:
    """Free memory of `device` (default: the first); on CPU, where the device is the host, host memory."""
    stats = (device or jax.devices()[0]).memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    return host_available_bytes()


def footprint(model, mode: str, images, views: int, opts: ExecOptions, **call) -> int:
    """Compiled device bytes of one in-memory call on `views` views per device (images' b, h, w)."""
    b, _, c, h, w = np.shape(images)
    probe = jax.ShapeDtypeStruct((b, views * mesh_multiples(opts.mesh)[1], c, h, w), np.float32)
    return compiled_bytes(lower(model, mode, probe, opts.replace(stream_chunk=None), **call).compile())


def choose_chunk(model, mode: str, images, opts: ExecOptions, **call) -> int | None:
    """Views per device per streamed step (None: the whole call fits in memory).

    The budget is opts.memory_budget device bytes (default FRACTION × free_device_bytes()). The first
    guess is affine in the views from the footprints at 1 and 2 views; it shrinks until its compiled
    footprint fits. Raises MemoryError when even one view per step does not fit. call: the call's
    scene / internals (view_mask and query_points are the probes' own).
    """
    call = {k: v for k, v in call.items() if k in ("scene", "internals")}
    budget = opts.memory_budget if opts.memory_budget is not None else int(FRACTION * free_device_bytes())
    per_device = -(-np.shape(images)[1] // mesh_multiples(opts.mesh)[1])
    size = lambda v: footprint(model, mode, images, v, opts, **call)  # noqa: E731
    if size(per_device) <= budget:
        log.info("stream_chunk='auto': all %d views per device fit %.0f MiB: in memory", per_device,
                 budget / 2**20)
        return None
    one = size(1)
    if one > budget:
        raise MemoryError(f"one view per device per step needs {one / 2**20:,.0f} MiB; the budget is "
                          f"{budget / 2**20:,.0f} MiB")
    slope = max(size(2) - one, 1)
    chunk = int(min(per_device - 1, 1 + (budget - one) // slope))
    while chunk > 1 and size(chunk) > budget:
        chunk = min(chunk - 1, chunk * 3 // 4)
    log.info("stream_chunk='auto': %d of %d views per device per step fit %.0f MiB", chunk, per_device,
             budget / 2**20)
    return chunk
