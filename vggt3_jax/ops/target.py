"""The platforms a program is traced for, which the ops' backend-specific lowerings read at trace time.

A jitted forward runs on the machine's backend, so by default the target is `jax.default_backend()`.
An exported program (runtime/export.py) is built for the platforms it names, possibly none of them
this machine's: `runtime.core.forward` sets them from `RunOptions.platforms`, a static field of the jit,
so a trace for one target is never reused for another.
"""

from __future__ import annotations

import contextlib
import contextvars

import jax

_TARGET: contextvars.ContextVar = contextvars.ContextVar("vggt3_target_platforms", default=None)


@contextlib.contextmanager
def targeting(platforms: tuple[str, ...] | None):
    """Trace for `platforms` inside the block (None: the running backend)."""
    token = _TARGET.set(None if platforms is None else tuple(platforms))
    try:
        yield
    finally:
        _TARGET.reset(token)


def platforms() -> tuple[str, ...]:
    return _TARGET.get() or (jax.default_backend(),)


def cpu_only() -> bool:
    """Every target is XLA:CPU: only then are the CPU-tuned lowerings taken. A program that also runs on
    an accelerator takes the accelerator's choice, which computes the same function on CPU too."""
    return all(p == "cpu" for p in platforms())
