"""The tiny VGG-T³ of the test fixtures: `tiny` with a TTT layer in every global block."""

from vggt3_jax.config import preset


def config():
    return preset("tiny", mixer="ttt")
