"""`small` with a TTT layer in every global block (scaling benchmarks)."""

from configs.small import config as _small


def config():
    return _small(mixer="ttt")
