"""The command lines' entry point: Ctrl-C handling is installed before JAX is imported.

`infer.py`, `eval.py`, `train.py` and the console scripts (vggt3-infer, vggt3-eval, vggt3-train) all
start here. This module imports nothing heavy, so an interrupt during the first seconds of imports
also ends with one line and exit code 130 (a KeyboardInterrupt that an import swallows is remembered).
"""

import importlib
import signal
import sys

COMMANDS = {"infer": "vggt3_jax.cli", "eval": "vggt3_jax.eval.cli", "train": "vggt3_jax.train.cli"}


def run(command: str) -> int:
    interrupted = []

    def on_sigint(signum, frame):
        interrupted.append(signum)
        raise KeyboardInterrupt

    default_hook = sys.unraisablehook
    signal.signal(signal.SIGINT, on_sigint)
    sys.unraisablehook = lambda info: None if issubclass(info.exc_type, KeyboardInterrupt) else default_hook(info)
    try:
        main = importlib.import_module(COMMANDS[command]).main
    except KeyboardInterrupt:
        interrupted.append(signal.SIGINT)
    if interrupted:
        print("interrupted: nothing was written", file=sys.stderr)
        return 130
    return main()  # its run_command takes over SIGINT from here


def infer():
    sys.exit(run("infer"))


def evaluate():
    sys.exit(run("eval"))


def train():
    sys.exit(run("train"))
