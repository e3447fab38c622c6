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


class TensorRef:
    """A tensor in the archive: storage key, dtype, offset, shape and strides (in elements)."""

    def __init__(self, archive: "TorchZip", key: str, dtype, offset: int, shape, stride):
        self.archive, self.key, self.dtype = archive, key, dtype
        self.offset, self.shape, self.stride = offset, tuple(shape), tuple(stride)

    def numpy(self) -> np.ndarray:
        flat = self.archive.storage(self.key, self.dtype)
        item = flat.dtype.itemsize
        view = np.lib.stride_tricks.as_strided(flat[self.offset:], self.shape, [s * item for s in self.stride])
        return np.array(view)  # a contiguous copy, independent of the storage buffer


def _rebuild_tensor(storage, offset, size, stride, *_):
    archive, key, dtype = storage
    return TensorRef(archive, key, dtype, offset, size, stride)


def _rebuild_parameter(data, *_):
    return data


class _Unpickler(pickle.Unpickler):
    def __init__(self, fh, archive: "TorchZip"):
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
        kind, storage_type, key = pid[0], pid[1], pid[2]
        if kind != "storage":
            raise pickle.UnpicklingError(f"{self.archive.path}: unsupported persistent id {kind!r}")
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
            obj = _Unpickler(fh, self).load()
        return obj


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
    return dict(obj)
