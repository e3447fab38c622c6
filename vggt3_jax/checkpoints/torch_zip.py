"""Read PyTorch zip-format `.pt` state dicts (torch ≥ 1.6 `torch.save`) with numpy only.

A restricted unpickler: it resolves only the handful of globals a tensor state dict needs, so
loading never runs arbitrary code (as `torch.load(weights_only=True)`), and it needs no torch.
Tensors stay lazy until `.numpy()`; each storage is read from the zip when first needed.

Nothing in the file is trusted: every record is checked against its storage (dtype, size, the elements
it reaches), a tensor record cannot be rewritten after it is built (pickle BUILD is refused), and a
storage is read, and decompressed, only as far as its tensors reach, with the bytes actually read
checked against that length. A damaged archive is a ValueError naming the file.
"""

from __future__ import annotations

import collections
import pickle
import zipfile
import zlib

import numpy as np

_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "BFloat16Storage": "bfloat16", "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}


MAX_PICKLE = 64 * 2**20  # VGGT-1B's state dict pickle (1,797 tensor records) is well under 1 MiB


class _StorageType:
    def __init__(self, name: str):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]
        self.itemsize = 2 if self.dtype == "bfloat16" else np.dtype(self.dtype).itemsize


class TensorRef:
    """A tensor in the archive: storage key, dtype, offset, shape and strides (in elements)."""

    def __init__(self, archive: TorchZip, key: str, dtype, offset: int, shape, stride):
        self.archive, self.key, self.dtype = archive, key, dtype
        self.offset, self.shape, self.stride = offset, tuple(shape), tuple(stride)

    def __setstate__(self, state):  # pickle's BUILD: a crafted file could rewrite a checked record
        raise pickle.UnpicklingError("a tensor record carries extra state (pickle BUILD); a plain tensor "
                                     "state dict has none")

    def extent(self) -> int:
        """Elements of the storage this tensor reaches (its last element + 1; 0 when empty)."""
        if 0 in self.shape:
            return 0
        return self.offset + sum((n - 1) * st for n, st in zip(self.shape, self.stride)) + 1

    def validate(self, name: str):
        """Refuse records that would read outside their storage (or a storage of the wrong size)."""
        where = f"{self.archive.path}: tensor {name!r}"
        nums = (self.offset, *self.shape, *self.stride)
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in nums) or len(self.shape) != len(self.stride):
            raise ValueError(f"{where}: malformed record (offset {self.offset}, shape {self.shape}, "
                             f"stride {self.stride})")
        if min(nums) < 0:
            raise ValueError(f"{where}: negative offset, shape or stride (offset {self.offset}, shape {self.shape}, "
                             f"stride {self.stride})")
        numel, nbytes = self.archive.storage_numel(self.key), self.archive.storage_nbytes(self.key)
        if self.dtype != self.archive.storage_dtype(self.key):
            raise ValueError(f"{where}: its dtype {self.dtype} is not its storage {self.key}'s "
                             f"{self.archive.storage_dtype(self.key)}")
        if nbytes != numel * self.archive.itemsize(self.key):
            raise ValueError(f"{where}: storage {self.key} holds {nbytes} bytes, not the {numel} elements its record "
                             "declares")
        if self.extent() > numel:
            raise ValueError(f"{where}: reaches element {self.extent() - 1} of a storage of {numel} (offset "
                             f"{self.offset}, shape {self.shape}, stride {self.stride})")

    def numpy(self) -> np.ndarray:
        flat = self.archive.storage(self.key)
        if len(flat) < self.extent():  # the reads are bounded and checked; this guards the strides below
            raise ValueError(f"{self.archive.path}: storage {self.key} is shorter than its tensors")
        item = flat.dtype.itemsize
        view = np.lib.stride_tricks.as_strided(flat[self.offset:], self.shape, [s * item for s in self.stride])
        return np.array(view)  # a contiguous copy, independent of the storage buffer


def _rebuild_tensor(storage, offset, size, stride, *_):
    if not (isinstance(storage, tuple) and len(storage) == 3 and isinstance(size, (tuple, list))
            and isinstance(stride, (tuple, list))):
        raise pickle.UnpicklingError("malformed tensor record")
    archive, key, dtype = storage
    return TensorRef(archive, key, dtype, offset, size, stride)


def _rebuild_parameter(data, *_):
    return data


class _Unpickler(pickle.Unpickler):
    def __init__(self, fh, archive: TorchZip):
        super().__init__(fh)
        self.archive = archive

    def find_class(self, module, name):
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor
        if module == "torch._utils" and name in ("_rebuild_parameter", "_rebuild_parameter_with_state"):
            return _rebuild_parameter
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise pickle.UnpicklingError(f"{self.archive.path}: refusing to load {module}.{name} (a .pt file "
                                     "with a plain tensor state dict was expected)")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType) and isinstance(pid[4], int) and pid[4] >= 0):
            raise pickle.UnpicklingError(f"{self.archive.path}: unsupported persistent id {pid!r}")
        _, storage_type, key, _, numel = pid
        if not isinstance(key, (str, int)) or isinstance(key, bool):
            raise pickle.UnpicklingError(f"{self.archive.path}: storage key {key!r} is not a name")
        self.archive.declare(str(key), numel, storage_type)
        return (self.archive, str(key), storage_type.dtype)


class TorchZip:
    def __init__(self, path: str):
        self.path = path
        try:
            self.zip = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, OSError, ValueError) as e:
            raise ValueError(f"{path}: not a readable zip archive ({e})") from None
        names = self.zip.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if not pkl:
            raise ValueError(f"{path}: not a PyTorch zip checkpoint (no data.pkl inside)")
        self.prefix = pkl[0][: -len("data.pkl")]
        order = self._read(self.prefix + "byteorder", 16) if self.prefix + "byteorder" in names else b"little"
        if order != b"little":
            raise ValueError(f"{path}: big-endian checkpoints are not supported")
        self._cache: dict[str, np.ndarray] = {}
        self._declared: dict[str, tuple[int, str]] = {}  # key -> (numel, storage type) from the records
        self._used: dict[str, int] = {}  # key -> elements its tensors reach (set by read_torch_zip)

    def declare(self, key: str, numel: int, storage_type: _StorageType):
        if self._declared.setdefault(key, (numel, storage_type.name)) != (numel, storage_type.name):
            raise ValueError(f"{self.path}: storage {key} is declared twice, with different sizes or types")

    def storage_numel(self, key: str) -> int:
        return self._declared[key][0]

    def storage_dtype(self, key: str):
        return _STORAGE_DTYPES[self._declared[key][1]]

    def itemsize(self, key: str) -> int:
        return _StorageType(self._declared[key][1]).itemsize

    def use(self, key: str, elements: int):
        """Tensors reach `elements` of storage `key`: reads stop there."""
        self._used[key] = max(self._used.get(key, 0), elements)

    def _read(self, name: str, nbytes: int) -> bytes:
        """At most nbytes of a member, decompressed only that far; a damaged member is a ValueError."""
        try:
            with self.zip.open(name) as fh:
                return fh.read(nbytes)
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, NotImplementedError) as e:
            raise ValueError(f"{self.path}: {name} cannot be read ({e})") from None

    def storage_nbytes(self, key: str) -> int:
        try:
            return self.zip.getinfo(f"{self.prefix}data/{key}").file_size
        except KeyError:
            raise ValueError(f"{self.path}: storage {key} is missing from the archive") from None

    def storage(self, key: str) -> np.ndarray:
        """The first `use`d elements of a storage (bf16 widened to float32 exactly)."""
        if key not in self._cache:
            dtype, need = self.storage_dtype(key), self._used.get(key, 0) * self.itemsize(key)
            raw = self._read(f"{self.prefix}data/{key}", need)  # read whole (the usual case): CRC-checked
            if len(raw) != need:
                raise ValueError(f"{self.path}: storage {key} is truncated: {len(raw)} of the {need} bytes its "
                                 "tensors reach")
            if dtype == "bfloat16":  # widen to float32 exactly: bf16 is the top half of an fp32
                arr = (np.frombuffer(raw, np.uint16).astype(np.uint32) << 16).view(np.float32)
            else:
                arr = np.frombuffer(raw, dtype)
            self._cache = {key: arr}  # keep one storage: a state dict has one storage per tensor
        return self._cache[key]

    def load(self) -> dict:
        try:
            size = self.zip.getinfo(self.prefix + "data.pkl").file_size
            if size > MAX_PICKLE:  # the pickle is unpickled whole: it could inflate to anything
                raise ValueError(f"its data.pkl is {size} bytes; a state dict's is far below {MAX_PICKLE}")
            with self.zip.open(self.prefix + "data.pkl") as fh:
                obj = _Unpickler(fh, self).load()
                if fh.read(1 << 16):  # past the end, where zipfile checks its CRC-32 (a flipped key name loads)
                    raise ValueError("data after the pickle's end")
                return obj
        except (pickle.UnpicklingError, EOFError, TypeError, AttributeError, IndexError, KeyError, ValueError,
                OSError, zipfile.BadZipFile, zlib.error, RecursionError, MemoryError) as e:
            raise ValueError(f"{self.path}: not a readable PyTorch state dict ({e})") from None


def is_torch_zip(path: str) -> bool:
    return zipfile.is_zipfile(path)


def read_torch_zip(path: str) -> dict:
    """{key: TensorRef} of a zip-format .pt state dict (a top-level 'state_dict'/'model' wrapper is unwrapped)."""
    archive = TorchZip(path)
    obj = archive.load()
    for wrapper in ("state_dict", "model"):
        if isinstance(obj, dict) and wrapper in obj and isinstance(obj[wrapper], dict):
            obj = obj[wrapper]
    if not isinstance(obj, dict) or not all(isinstance(v, TensorRef) for v in obj.values()):
        raise ValueError(f"{path}: expected a dict of tensors (a state dict)")
    bad = [k for k in obj if not isinstance(k, str)]
    if bad:
        raise ValueError(f"{path}: tensor names must be strings, got {bad[0]!r} ({type(bad[0]).__name__})")
    for name, ref in obj.items():
        if ref.archive is not archive:
            raise ValueError(f"{path}: tensor {name!r} refers to another archive")
        ref.validate(name)
        archive.use(ref.key, ref.extent())
    return dict(obj)
