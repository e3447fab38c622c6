"""`small` with a TTT layer in every global block (scaling benchmarks)."""

from vggt3_jax.config import preset


def config():
    return preset("small", mixer="ttt")
