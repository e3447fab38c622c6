"""The one runtime: every way the network runs (predict, map, query; in memory, sharded, streamed)."""

from vggt3_jax.runtime.core import (
    MODES,
    Inputs,
    Prepared,
    forward,
    lower,
    mesh_scope,
    place,
    prepare,
    run,
    validate_images,
    validate_query_points,
)

__all__ = ["MODES", "Inputs", "Prepared", "forward", "lower", "mesh_scope", "place", "prepare", "run",
           "validate_images", "validate_query_points"]
