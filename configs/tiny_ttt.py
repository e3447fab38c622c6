"""The tiny VGG-T³ of the test fixtures: `tiny` with a TTT layer in every global block."""

from configs.tiny import config as _tiny


def config():
    return _tiny(mixer="ttt")
