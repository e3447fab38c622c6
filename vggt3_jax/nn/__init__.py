"""Flax NNX modules that hold parameters; names mirror the official PyTorch module tree."""
