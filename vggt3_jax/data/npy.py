"""`.npy` reads that are safe from many threads of one process (grain's reader threads, any thread pool).

CPython 3.11 builds its AST through interpreter-wide state whose recursion counter another thread can
disturb mid-parse; numpy parses every `.npy` header with `ast.literal_eval`, so concurrent `np.load`s
fail at random with "SystemError: AST constructor recursion depth mismatch" (python/cpython#106905;
seen here once in a CI run of the training pipeline's workers). One lock per process serialises the loads;
they are small and rare next to image decoding.
"""

from __future__ import annotations

import threading

import numpy as np

_LOCK = threading.Lock()


def load_npy(path: str) -> np.ndarray:
    """np.load of one plain `.npy` (no pickles), read whole, one thread at a time."""
    with _LOCK:
        return np.load(path)
