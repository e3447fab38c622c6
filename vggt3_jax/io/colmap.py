"""pycolmap, imported once for the whole package (`from vggt3_jax.io.colmap import pycolmap`).

Importing pycolmap installs glog's failure-signal handlers, SIGTERM's among them (a stack dump, then
death by the signal), over whatever handled SIGTERM before: a command line interrupted by a
scheduler or a preemption then died mid-write instead of ending with its one line (exit 143) and its
staged outputs removed or its progress kept. The handlers of SIGTERM and SIGINT in place before the
import are put back.
"""

import signal
import threading

_KEPT = (signal.SIGTERM, signal.SIGINT)
_main = threading.current_thread() is threading.main_thread()  # (handlers can only be set there)
_before = {s: signal.getsignal(s) for s in _KEPT} if _main else {}

import pycolmap  # noqa: E402

for _sig, _handler in _before.items():
    if _handler is not None:
        signal.signal(_sig, _handler)

__all__ = ["pycolmap"]
