"""The one runtime: every way the network runs (predict, map, query; in memory, sharded, streamed).

    core       inputs, checks, padding, placement, the traceable `forward`, lowering
    streaming  the aggregator's stages scheduled over host minibatches
    budget     stream_chunk="auto" from compiled footprints
    sinks      where per-view outputs go (MemorySink by default)
    run        `run`: one call, whichever way it runs
"""

from vggt3_jax.runtime.core import (
    MODES,
    Inputs,
    Prepared,
    ViewSource,
    check_call,
    compiled_bytes,
    forward,
    lower,
    mesh_scope,
    place,
    prepare,
    validate_images,
    validate_query_points,
)
from vggt3_jax.runtime.run import run
from vggt3_jax.runtime.sinks import MemorySink, Sink

__all__ = ["MODES", "Inputs", "MemorySink", "Prepared", "Sink", "ViewSource", "check_call", "compiled_bytes",
           "forward", "lower", "mesh_scope", "place", "prepare", "run", "validate_images", "validate_query_points"]
