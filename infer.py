"""VGGT / VGG-T³ reconstruction from a folder of photos: `python infer.py photos/ --checkpoint CKPT`.

Subcommands: reconstruct (default), localize, convert, view; `python infer.py -h` lists the options.
"""

import signal
import sys

_interrupted = []


def _on_sigint(signum, frame):  # Ctrl-C while JAX imports: remembered even if an import swallows it
    _interrupted.append(signum)
    raise KeyboardInterrupt


signal.signal(signal.SIGINT, _on_sigint)
sys.unraisablehook = lambda info, hook=sys.unraisablehook: (  # a swallowed interrupt is reported once, below
    None if issubclass(info.exc_type, KeyboardInterrupt) else hook(info))
try:
    from vggt3_jax.cli import main
except KeyboardInterrupt:
    _interrupted.append(signal.SIGINT)
if _interrupted:
    print("interrupted: nothing was written", file=sys.stderr)
    sys.exit(130)

if __name__ == "__main__":
    sys.exit(main())
