"""`.npy` reads that are safe from many threads of one process, and that say which file is damaged.

CPython 3.11 builds its AST through interpreter-wide state whose recursion counter another thread can
disturb mid-parse; numpy parses every `.npy` header with `ast.literal_eval`, so concurrent `np.load`s
fail at random with "SystemError: AST constructor recursion depth mismatch" (python/cpython#106905;
seen here once in a CI run of the training pipeline's workers). One lock per process serialises the loads;
they are small and rare next to image decoding.

A `.npy` that is cut short, or whose header is damaged, is one ValueError naming it (numpy's own errors
name no file, and a short read of a truncated file is only found when the missing rows are reached);
so is a damaged `.npz`.
"""

from __future__ import annotations

import os
import threading
import zipfile
import zlib

import numpy as np

_LOCK = threading.Lock()


def npy_header(path: str) -> tuple[tuple, np.dtype, bool, int]:
    """(shape, dtype, fortran order, data offset) of a plain `.npy`, checked against the file's size."""
    try:
        with _LOCK, open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read(f)
            offset = f.tell()
    except (ValueError, EOFError, SyntaxError, TypeError, OverflowError) as e:  # numpy's header errors
        raise ValueError(f"{path}: not a readable .npy file ({e})") from None
    if dtype.hasobject:
        raise ValueError(f"{path}: holds Python objects (a pickle); expected a plain numeric .npy array")
    need = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    size = os.path.getsize(path)
    if size < need:
        raise ValueError(f"{path}: truncated: {size} bytes, its header ({shape} {dtype}) needs {need}")
    return tuple(shape), np.dtype(dtype), fortran, offset


def load_npy(path: str) -> np.ndarray:
    """np.load of one plain `.npy` (no pickles), read whole, one thread at a time; a damaged or truncated
    file is a ValueError naming it."""
    npy_header(path)
    with _LOCK:
        return np.load(path)


def load_npz(path: str) -> dict:
    """Every array of a plain `.npz` (no pickles), read now; a cut or damaged archive (a member's CRC, a
    header) is one ValueError naming it, not zipfile's or numpy's unnamed error at first use."""
    try:
        with _LOCK, np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, zlib.error, ValueError, EOFError, OSError, KeyError) as e:
        raise ValueError(f"{path}: not a readable .npz archive ({e}); expected the file a reconstruction "
                         "writes") from None
