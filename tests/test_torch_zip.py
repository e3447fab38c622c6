"""The zip `.pt` reader on crafted files: every record that would read outside its storage is refused
with one ValueError naming the tensor (built here with pickle + zipfile, no torch needed)."""

import collections
import pickle
import sys
import types
import zipfile

import numpy as np
import pytest

from vggt3_jax.checkpoints.readers import read_state_dict


class _StorageRef:
    pass


def _craft(path, monkeypatch, *, offset=0, shape=(2, 3), stride=(3, 1), numel=6, nbytes=None):
    """A torch-zip state dict {"w": float32 tensor} whose record says offset/shape/stride/numel."""
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*a):  # only referenced by name in the pickle
        raise AssertionError

    _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = "torch._utils", "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    torch.FloatStorage = type("FloatStorage", (), {"__module__": "torch"})
    torch._utils = utils
    monkeypatch.setitem(sys.modules, "torch", torch)
    monkeypatch.setitem(sys.modules, "torch._utils", utils)

    class Tensor:
        def __reduce__(self):
            return _rebuild_tensor_v2, (_StorageRef(), offset, shape, stride, False, collections.OrderedDict())

    class Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            return ("storage", torch.FloatStorage, "0", "cpu", numel) if isinstance(obj, _StorageRef) else None

    import io

    buf = io.BytesIO()
    Pickler(buf, protocol=2).dump(collections.OrderedDict(w=Tensor()))
    data = np.arange(numel, dtype=np.float32).tobytes() if nbytes is None else b"\0" * nbytes
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", buf.getvalue())
        z.writestr("archive/byteorder", "little")
        z.writestr("archive/data/0", data)
    monkeypatch.delitem(sys.modules, "torch")
    monkeypatch.delitem(sys.modules, "torch._utils")
    return str(path)


def test_a_well_formed_crafted_file_reads_back(tmp_path, monkeypatch):
    sd = read_state_dict(_craft(tmp_path / "ok.pt", monkeypatch, offset=1, shape=(2, 2), stride=(1, 2)))
    np.testing.assert_array_equal(sd.get("w"), np.array([[1, 3], [2, 4]], np.float32))


@pytest.mark.parametrize("record,match", [
    (dict(offset=-1_000_000), "negative offset"),
    (dict(offset=10**10), "reaches element"),
    (dict(offset=6, shape=(1,), stride=(1,)), "reaches element 6 of a storage of 6"),  # the storage's end
    (dict(shape=(2, 3), stride=(10**12, 1)), "reaches element"),  # would segfault as_strided
    (dict(stride=(-3, 1)), "negative"),
    (dict(shape=(-2, 3)), "negative"),
    (dict(numel=6, nbytes=20), "holds 20 bytes, not the 6 elements"),
    (dict(shape=(2, 3), stride=(3,)), "malformed record"),
])
def test_crafted_records_are_refused_naming_the_tensor(tmp_path, monkeypatch, record, match):
    path = _craft(tmp_path / "bad.pt", monkeypatch, **record)
    with pytest.raises(ValueError, match=rf"bad\.pt: tensor 'w': .*{match}"):
        read_state_dict(path)
