"""The command lines' entry point: Ctrl-C handling is installed before JAX is imported.

`infer.py`, `eval.py`, `train.py` and the console scripts (vggt3-infer, vggt3-eval, vggt3-train, vggt3-app) all
start here. This module imports nothing heavy, so an interrupt during the first seconds of imports
also ends with one line and exit code 130 (143 for SIGTERM).
"""

import importlib
import os
import signal
import sys

COMMANDS = {"infer": "vggt3_jax.cli.infer", "eval": "vggt3_jax.cli.evaluate", "train": "vggt3_jax.cli.train"}


def _exit_interrupted(signum=signal.SIGINT, frame=None):
    print("interrupted: nothing was written", file=sys.stderr)
    sys.stderr.flush()
    os._exit(128 + int(signum))  # 130 for SIGINT (Ctrl-C), 143 for SIGTERM (schedulers, preemption)


def run(command: str) -> int:
    # While the imports run nothing is written, so Ctrl-C ends the process at once, from the handler:
    # a KeyboardInterrupt raised inside an extension's import (jaxlib's nanobind code) can escape as a
    # C++ exception and abort the process (SIGABRT) instead.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _exit_interrupted)
    try:
        main = importlib.import_module(COMMANDS[command]).main
    except KeyboardInterrupt:  # a SIGINT raised before the handler was installed
        _exit_interrupted()
    code = main()  # its run_command takes over SIGINT meanwhile
    # the command has ended (outputs complete, or nothing written): a Ctrl-C while the interpreter
    # shuts down would only turn its exit code into a signal death
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    return code


def infer():
    sys.exit(run("infer"))


def evaluate():
    sys.exit(run("eval"))


def train():
    sys.exit(run("train"))


def app():
    sys.argv.insert(1, "app")  # vggt3-app ARGS is infer.py app ARGS
    sys.exit(run("infer"))
