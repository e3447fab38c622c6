"""Per-view arrays on disk, for N beyond host memory: `.npy` files written and read by ranges of views.

Reads and writes are plain file I/O (`os.pwrite`, `np.fromfile` at an offset), never memory maps: a
mapped page stays in the process's resident memory once touched, so a mapped N-view output would
grow the process with N after all. A `DiskArray` is what the outputs of an out-of-core run are: it
has `shape`, `dtype` and `len`, indexes like an array (an integer or a slice of views reads only
those views), iterates view by view, and `np.asarray` reads it whole. `Spill` holds the tokens a
streamed forward keeps between layers in files instead of host memory.
"""

from __future__ import annotations

import os

import numpy as np

from vggt3_jax.io.npy import npy_header

ROWS_PER_READ = 64  # views read at once when iterating


def _header(path: str):
    return npy_header(path)  # a truncated or damaged file: one ValueError naming it


class DiskArray:
    """An [S, ...] array in a `.npy` file, read by views on demand (see the module docstring)."""

    def __init__(self, path: str):
        self.path = os.path.abspath(path)
        self.shape, self.dtype, fortran, self.offset = _header(self.path)
        if fortran or not self.shape:
            raise ValueError(f"{path}: expected a C-ordered array with a views axis")
        self.row_shape = self.shape[1:]
        self.row_bytes = int(np.prod(self.row_shape, dtype=np.int64)) * self.dtype.itemsize

    @classmethod
    def create(cls, path: str, shape, dtype) -> DiskArray:
        """A new zero-filled (sparse) file of `shape`; fill it with `write`."""
        dtype = np.dtype(dtype)
        with open(path, "wb") as f:
            np.lib.format.write_array_header_1_0(f, {"descr": np.lib.format.dtype_to_descr(dtype),
                                                     "fortran_order": False, "shape": tuple(int(d) for d in shape)})
            f.truncate(f.tell() + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize)
        return cls(path)

    ndim = property(lambda self: len(self.shape))
    size = property(lambda self: int(np.prod(self.shape, dtype=np.int64)))
    nbytes = property(lambda self: self.size * self.dtype.itemsize)

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"DiskArray({self.path!r}, shape={self.shape}, dtype={self.dtype})"

    def write(self, start: int, rows) -> None:
        """Views [start, start + len(rows)) from `rows` (cast to the file's dtype)."""
        rows = np.ascontiguousarray(rows, self.dtype)
        if rows.shape[1:] != self.row_shape or not 0 <= start <= start + len(rows) <= len(self):
            raise ValueError(f"{self.path}: cannot write rows of shape {rows.shape} at view {start} into "
                             f"{self.shape}")
        fd = os.open(self.path, os.O_WRONLY)
        try:
            view, pos = memoryview(rows).cast("B"), self.offset + start * self.row_bytes
            while view:  # pwrite may write less than asked
                n = os.pwrite(fd, view, pos)
                view, pos = view[n:], pos + n
        finally:
            os.close(fd)

    def read(self, start: int, stop: int) -> np.ndarray:
        """Views [start, stop) as a new in-memory array."""
        start, stop = max(start, 0), min(stop, len(self))
        n = max(stop - start, 0)
        count = n * self.row_bytes // self.dtype.itemsize
        out = np.fromfile(self.path, self.dtype, count, offset=self.offset + start * self.row_bytes)
        if out.size != count:
            raise OSError(f"{self.path}: truncated (views {start}..{stop} of {len(self)} could not be read)")
        return out.reshape((n, *self.row_shape))

    def __getitem__(self, key):
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) and key else (key, ())
        if first is Ellipsis or first is None or not isinstance(first, (int, np.integer, slice)):
            return np.asarray(self)[key]  # fancy or leading-axis-free indexing: read whole
        if isinstance(first, slice):
            idx = range(*first.indices(len(self)))
            lo, hi = (min(idx[0], idx[-1]), max(idx[0], idx[-1]) + 1) if idx else (0, 0)
            block = self.read(lo, hi)
            if idx.step != 1:
                block = block[[i - lo for i in idx]]
            return block[(slice(None), *rest)]
        i = int(first) + (len(self) if first < 0 else 0)
        if not 0 <= i < len(self):
            raise IndexError(f"view {first} out of range for {len(self)} views")
        return self.read(i, i + 1)[0][rest]

    def __iter__(self):
        for start, block in self.blocks():
            yield from block

    def blocks(self, rows: int = ROWS_PER_READ):
        """(start, views [start, start + rows)) over the whole array."""
        for start in range(0, len(self), rows):
            yield start, self.read(start, start + rows)

    def __array__(self, dtype=None, copy=None):
        out = self.read(0, len(self))
        return out if dtype is None else out.astype(dtype)


def is_lazy(a) -> bool:
    return isinstance(a, DiskArray)


def views(a, start: int, stop: int) -> np.ndarray:
    """Views [start, stop) of an in-memory or on-disk array, in memory."""
    return a.read(start, stop) if isinstance(a, DiskArray) else np.asarray(a[start:stop])


class Spill:
    """Named host arrays kept in files under `folder` (None: kept in memory, the default): `put` stores
    and returns a handle, `get` reads it back. A name put again replaces its file, so a streamed
    forward that rewrites every layer's tokens uses the disk of one layer. `ref(name)` is a handle to
    a file an earlier (interrupted) run put, read only when asked."""

    def __init__(self, folder: str | None):
        self.folder = folder
        if folder is not None:
            os.makedirs(folder, exist_ok=True)

    def put(self, name: str, a):
        if self.folder is None:
            return a
        path = os.path.join(self.folder, name + ".npy")
        a = np.asarray(a)
        out = DiskArray.create(path, a.shape, a.dtype)
        out.write(0, a)
        return out

    def ref(self, name: str) -> str:
        return os.path.join(self.folder, name + ".npy")

    @staticmethod
    def get(handle) -> np.ndarray:
        return np.asarray(DiskArray(handle) if isinstance(handle, str) else handle)

    @staticmethod
    def path(handle) -> str:
        return handle if isinstance(handle, str) else handle.path


class PaddedViews:
    """On-disk images [S, 3, H, W] seen as one batch [1, total, 3, H, W] whose views past S are zero
    (masked padding): a `runtime.ViewSource`, which streaming reads a span at a time."""

    def __init__(self, disk: DiskArray, total: int):
        if disk.ndim != 4 or total < len(disk):
            raise ValueError(f"{disk.path}: expected images [S, 3, H, W] and total ≥ S, got {disk.shape}, {total}")
        self.disk, self.shape, self.dtype, self.ndim = disk, (1, total, *disk.row_shape), disk.dtype, 5

    def padded(self, total: int) -> PaddedViews:
        return PaddedViews(self.disk, total)

    def span(self, start: int, stop: int) -> np.ndarray:
        block = self.disk.read(start, stop)
        pad = np.zeros((stop - start - len(block), *self.disk.row_shape), self.dtype)
        return np.concatenate([block, pad])[None] if len(pad) else block[None]

    def __getitem__(self, key):
        if not (isinstance(key, tuple) and len(key) == 2 and key[0] == slice(None) and isinstance(key[1], slice)
                and key[1].step in (None, 1)):
            return np.asarray(self)[key]
        start, stop, _ = key[1].indices(self.shape[1])
        return self.span(start, stop)

    def __array__(self, dtype=None, copy=None):
        out = self.span(0, self.shape[1])
        return out if dtype is None else out.astype(dtype)
