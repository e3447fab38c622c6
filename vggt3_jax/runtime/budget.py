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


def footprint(model, mode: str, images, views: int, *, mesh=None, **kw) -> int:
    """Compiled device bytes of one in-memory call on `views` views per device (images' b, h, w)."""
    from vggt3_jax.parallel import mesh_multiples
    from vggt3_jax.runtime import lower
    from vggt3_jax.runtime.streaming import compiled_bytes

    b, _, c, h, w = np.shape(images)
    probe = jax.ShapeDtypeStruct((b, views * mesh_multiples(mesh)[1], c, h, w), np.float32)
    return compiled_bytes(lower(model, mode, probe, mesh=mesh, **kw).compile())


def choose_chunk(model, mode: str, images, *, mesh=None, budget: int | None = None, **kw) -> int | None:
    """Views per device per streamed step (None: the whole call fits in memory).

    budget: device bytes allowed (default FRACTION × free_device_bytes()). The first guess is affine
    in the views from the footprints at 1 and 2 views; it shrinks until its compiled footprint fits.
    Raises MemoryError when even one view per step does not fit.
    """
    from vggt3_jax.parallel import mesh_multiples

    kw.pop("view_mask", None)  # the probes have their own view counts; every probe view is real
    if model.config.mixer.kind != "ttt":  # softmax attends over all views at once: it cannot stream
        return None
    if budget is None:
        budget = int(FRACTION * free_device_bytes())
    per_device = -(-np.shape(images)[1] // mesh_multiples(mesh)[1])
    fits = lambda v: footprint(model, mode, images, v, mesh=mesh, **kw) <= budget  # noqa: E731
    if fits(per_device):
        log.info("stream_chunk='auto': all %d views per device fit %.0f MiB: in memory", per_device,
                 budget / 2**20)
        return None
    one = footprint(model, mode, images, 1, mesh=mesh, **kw)
    if one > budget:
        raise MemoryError(f"one view per device per step needs {one / 2**20:,.0f} MiB; the budget is "
                          f"{budget / 2**20:,.0f} MiB")
    slope = max(footprint(model, mode, images, 2, mesh=mesh, **kw) - one, 1)
    chunk = int(min(per_device - 1, 1 + (budget - one) // slope))
    while chunk > 1 and not fits(chunk):
        chunk = min(chunk - 1, chunk * 3 // 4)
    log.info("stream_chunk='auto': %d of %d views per device per step fit %.0f MiB", chunk, per_device,
             budget / 2**20)
    return chunk
