"""Read PyTorch zip-format `.pt` state dicts (torch ≥ 1.6 `torch.save`) with numpy only.

A restricted unpickler: it resolves only the handful of globals a tensor state dict needs, so
loading never runs arbitrary code (as `torch.load(weights_only=True)`), and it needs no torch.
Tensors stay lazy until `.numpy()`; each storage is read from the zip when first needed.
"""

from __future__ import annotations

import collections
import pickle
import zipfile

import numpy as np

_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "BFloat16Storage": "bfloat16", "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}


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
        if nbytes != numel * self.archive.itemsize(self.key):
            raise ValueError(f"{where}: storage {self.key} holds {nbytes} bytes, not the {numel} elements its record "
                             "declares")
        if 0 in self.shape:
            return
        last = self.offset + sum((n - 1) * st for n, st in zip(self.shape, self.stride))
        if last >= numel:
            raise ValueError(f"{where}: reaches element {last} of a storage of {numel} (offset {self.offset}, "
                             f"shape {self.shape}, stride {self.stride})")

    def numpy(self) -> np.ndarray:
        flat = self.archive.storage(self.key, self.dtype)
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
        self.archive.declare(str(key), numel, storage_type.itemsize)
        return (self.archive, str(key), storage_type.dtype)


class TorchZip:
    def __init__(self, path: str):
        self.path = path
        self.zip = zipfile.ZipFile(path)
        names = self.zip.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if not pkl:
            raise ValueError(f"{path}: not a PyTorch zip checkpoint (no data.pkl inside)")
        self.prefix = pkl[0][: -len("data.pkl")]
        order = self.zip.read(self.prefix + "byteorder").decode() if self.prefix + "byteorder" in names else "little"
        if order != "little":
            raise ValueError(f"{path}: big-endian checkpoints are not supported")
        self._cache: dict[str, np.ndarray] = {}
        self._declared: dict[str, tuple[int, int]] = {}  # key -> (numel, itemsize) from the records

    def declare(self, key: str, numel: int, itemsize: int):
        if self._declared.setdefault(key, (numel, itemsize)) != (numel, itemsize):
            raise ValueError(f"{self.path}: storage {key} is declared with two different sizes")

    def storage_numel(self, key: str) -> int:
        return self._declared[key][0]

    def itemsize(self, key: str) -> int:
        return self._declared[key][1]

    def storage_nbytes(self, key: str) -> int:
        try:
            return self.zip.getinfo(f"{self.prefix}data/{key}").file_size
        except KeyError:
            raise ValueError(f"{self.path}: storage {key} is missing from the archive") from None

    def storage(self, key: str, dtype) -> np.ndarray:
        if key not in self._cache:
            raw = self.zip.read(f"{self.prefix}data/{key}")
            if dtype == "bfloat16":  # widen to float32 exactly: bf16 is the top half of an fp32
                arr = (np.frombuffer(raw, np.uint16).astype(np.uint32) << 16).view(np.float32)
            else:
                arr = np.frombuffer(raw, dtype)
            self._cache = {key: arr}  # keep one storage: a state dict has one storage per tensor
        return self._cache[key]

    def load(self) -> dict:
        with self.zip.open(self.prefix + "data.pkl") as fh:
            try:
                return _Unpickler(fh, self).load()
            except (pickle.UnpicklingError, EOFError, TypeError, AttributeError, IndexError) as e:
                raise ValueError(f"{self.path}: not a readable PyTorch state dict ({e})") from None


def is_torch_zip(path: str) -> bool:
    return zipfile.is_zipfile(path)


def read_torch_zip(path: str) -> dict:
    """{key: TensorRef} of a zip-format .pt state dict (a top-level 'state_dict'/'model' wrapper is unwrapped)."""
    obj = TorchZip(path).load()
    for wrapper in ("state_dict", "model"):
        if isinstance(obj, dict) and wrapper in obj and isinstance(obj[wrapper], dict):
            obj = obj[wrapper]
    if not isinstance(obj, dict) or not all(isinstance(v, TensorRef) for v in obj.values()):
        raise ValueError(f"{path}: expected a dict of tensors (a state dict)")
    for name, ref in obj.items():
        ref.validate(name)
    return dict(obj)
